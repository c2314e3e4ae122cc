"""Robot descriptions (cbr.robot): shipped files load, bad files are rejected with the field path."""

import copy
import math
import tomllib
from pathlib import Path

import pytest

from cbr.robot import RobotFileError, load_robot, parse_robot

ROBOTS = Path(__file__).resolve().parent.parent / "robots"
FILES = sorted(ROBOTS.glob("*.toml"))


def test_three_robots_are_shipped():
    assert {f.name for f in FILES} >= {"xu_simaan_7p5mm.toml", "simaan_4p2mm.toml", "two_segment_4p2mm.toml"}


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_every_shipped_robot_loads_and_builds(path):
    d = load_robot(path)
    rob = d.build()
    assert rob.n_segments == len(d.segments) >= 1
    assert d.illustrative  # every shipped file marks its chosen values
    assert d.summary().startswith(d.name)


def test_paper_robot_has_table1_values():
    d = load_robot(ROBOTS / "xu_simaan_7p5mm.toml")
    s = d.segments[0]
    assert s.geometry.subsegment_lengths_m == pytest.approx((30e-3,))
    assert s.geometry.pitch_radius_m == pytest.approx(3e-3)
    t = s.geometry.tubes[0]
    assert (t.outer_diameter_m, t.inner_diameter_m, t.youngs_modulus_pa) == pytest.approx((0.889e-3, 0.762e-3, 62e9))
    assert (s.calibration.kappa, math.degrees(s.calibration.theta_lc_rad)) == pytest.approx((1.169, 15.21))


def _base():
    with open(ROBOTS / "two_segment_4p2mm.toml", "rb") as fh:
        return tomllib.load(fh)


def _problems(data):
    with pytest.raises(RobotFileError) as e:
        parse_robot(data, "test.toml")
    return {p.path: p for p in e.value.problems}


BAD = [
    # (mutation, expected path)
    (lambda d: d["segments"][1].__setitem__("pitch_radius_mm", -1.0), "segments[1].pitch_radius_mm"),
    (lambda d: d["segments"][1].__setitem__("pitch_radius_mm", "2"), "segments[1].pitch_radius_mm"),
    (lambda d: d["segments"][0].__setitem__("pitch_radus_mm", 1.0), "segments[0].pitch_radus_mm"),
    (lambda d: d.__setitem__("colour", "red"), "colour"),
    (lambda d: d["segments"][0].pop("limits"), "segments[0].limits"),
    (lambda d: d["segments"][0]["limits"].__setitem__("max_bending_deg", 200.0), "segments[0].limits.max_bending_deg"),
    (lambda d: d["segments"][0]["limits"].__setitem__("push_stroke_mm", True), "segments[0].limits.push_stroke_mm"),
    (lambda d: d["segments"][1]["backbones"].__setitem__("outer_diameter_mm", [0.5, 0.5, 0.5]),
     "segments[1].backbones.outer_diameter_mm"),
    (lambda d: d["segments"][1]["backbones"]["inner_diameter_mm"].__setitem__(2, 0.6),
     "segments[1].backbones.inner_diameter_mm[2]"),
    (lambda d: d["segments"][0]["subsegment_lengths_mm"].__setitem__(1, 0.0), "segments[0].subsegment_lengths_mm[1]"),
    (lambda d: d["segments"][0]["calibration"].__setitem__("theta_lc_deg", 15.21), "segments[0].calibration.theta_lc_deg"),
    (lambda d: d["segments"][0]["calibration"].__setitem__("kappa", 0.0), "segments[0].calibration.kappa"),
    (lambda d: d["segments"][0]["plant"].__setitem__("kapa", 1.0), "segments[0].plant.kapa"),
    (lambda d: d["segments"][1].__setitem__("angular_positions_deg", [0.0, 120.0, 240.0]),
     "segments[1].angular_positions_deg[0]"),  # collides with the proximal segment's backbones
    (lambda d: d["segments"][0].__setitem__("angular_positions_deg", [0.0, 0.0, 240.0]),
     "segments[0].angular_positions_deg[1]"),
    (lambda d: d["segments"][0].__setitem__("pitch_radius_mm", 0.3), "segments[0].pitch_radius_mm"),  # overlaps primary
    (lambda d: d.__setitem__("schema_version", 2), "schema_version"),
    (lambda d: d.__setitem__("segments", []), "segments"),
    (lambda d: d.__setitem__("illustrative", ["segments[5].name"]), "illustrative[0]"),
    (lambda d: d["base"].__setitem__("rpy_deg", [0.0, 0.0]), "base.rpy_deg"),
]


@pytest.mark.parametrize("mutate,path", BAD, ids=[b[1] for b in BAD])
def test_bad_field_is_reported_with_its_path(mutate, path):
    d = _base()
    mutate(d)
    probs = _problems(d)
    assert path in probs, list(probs)


def test_all_problems_are_reported_at_once():
    d = _base()
    d["segments"][0]["pitch_radius_mm"] = 0.0
    d["segments"][1]["limits"]["pull_stroke_mm"] = -2.0
    d["segments"][1]["typo"] = 1
    probs = _problems(d)
    assert {"segments[0].pitch_radius_mm", "segments[1].limits.pull_stroke_mm", "segments[1].typo"} <= set(probs)
    p = probs["segments[1].limits.pull_stroke_mm"]
    assert p.value == -2.0 and "mm" in p.allowed


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(RobotFileError) as e:
        load_robot(tmp_path / "missing.toml")
    assert e.value.problems[0].path == "<file>"
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [\n")
    with pytest.raises(RobotFileError):
        load_robot(bad)


def test_plant_differs_from_controller():
    d = load_robot(ROBOTS / "two_segment_4p2mm.toml")
    ctrl, plant = d.build(), d.build(plant=True)
    b = [[0.5, 0.0], [0.2, 0.3]]
    assert plant.q_m(b)[0, 0] == pytest.approx(1.1 * ctrl.q_m(b)[0, 0])
    assert copy.deepcopy(d) == d
