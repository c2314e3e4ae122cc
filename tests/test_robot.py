"""Robot descriptions (cbr.description): shipped files load, bad files are rejected with the field path."""

import copy
import math
import tomllib

import pytest

import cbr.robots
from cbr.description import RobotFileError, load_description, parse_robot

ROBOTS = cbr.robots.data_dir()
FILES = sorted(ROBOTS.glob("*.toml"))


def test_three_robots_are_shipped():
    assert {f.name for f in FILES} >= {"xu_simaan_7p5mm.toml", "simaan_4p2mm.toml", "two_segment_4p2mm.toml"}


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_every_shipped_robot_loads_and_builds(path):
    d = load_description(path)
    rob = d.build()
    assert rob.n_segments == len(d.segments) >= 1
    assert d.illustrative  # every shipped file marks its chosen values
    assert d.summary().startswith(d.name)


def test_paper_robot_has_table1_values():
    d = load_description(ROBOTS / "xu_simaan_7p5mm.toml")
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
        parse_robot(data, str(ROBOTS / "test.toml"))  # resolve base.urdf like a file in robots/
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
    (lambda d: d["segments"][0]["calibration"].__setitem__("theta_lc_deg", 15.21),
     "segments[0].calibration.theta_lc_deg"),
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
    (lambda d: d["segments"][1].__setitem__("pitch_radius_mm", math.nan), "segments[1].pitch_radius_mm"),
    (lambda d: d["segments"][0]["limits"].__setitem__("pull_stroke_mm", math.inf), "segments[0].limits.pull_stroke_mm"),
    (lambda d: d["base"].__setitem__("urdf", "base/no_such_base.urdf"), "base.urdf"),
    (lambda d: d["segments"][0]["backbones"]["youngs_modulus_gpa"].pop(), "segments[0].backbones.youngs_modulus_gpa"),
]


@pytest.mark.parametrize("mutate,path", BAD, ids=[b[1] for b in BAD])
def test_bad_field_is_reported_with_its_path(mutate, path):
    d = _base()
    mutate(d)
    probs = _problems(d)
    assert path in probs, list(probs)
    with pytest.raises(RobotFileError) as e:
        parse_robot(d, str(ROBOTS / "test.toml"))
    assert path in str(e.value)  # the one error message names every field path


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
        load_description(tmp_path / "missing.toml")
    assert e.value.problems[0].path == "<file>"
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [\n")
    with pytest.raises(RobotFileError):
        load_description(bad)


def test_plant_differs_from_controller():
    d = load_description(ROBOTS / "two_segment_4p2mm.toml")
    ctrl, plant = d.build(), d.build(plant=True)
    b = [[0.5, 0.0], [0.2, 0.3]]
    assert plant.q_m(b)[0, 0] == pytest.approx(1.1 * ctrl.q_m(b)[0, 0])
    assert copy.deepcopy(d) == d


# ---- command line: cbr kinematics, cbr check


def _run(capsys, argv):
    from cbr.cli import main

    try:
        rc = main(argv)
    except SystemExit as e:  # argparse errors
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_kinematics_json_matches_the_library(capsys):
    import json

    import numpy as np

    from cbr.model.circular import bending_vector_from_psi

    f = str(ROBOTS / "two_segment_4p2mm.toml")
    rc, out, err = _run(capsys, ["kinematics", "--robot", f, "--config", "60,15", "--config", "80,-30", "--json"])
    assert rc == 0 and err == ""
    rep = json.loads(out)
    b = [bending_vector_from_psi(math.radians(60), math.radians(15)),
         bending_vector_from_psi(math.radians(80), math.radians(-30))]
    rob = load_description(f).build()
    np.testing.assert_allclose(rep["q_m"], rob.q_m(b), atol=1e-15)
    np.testing.assert_allclose(rep["tip_position_m"], rob.tip_pose(b)[:3, 3], atol=1e-15)
    assert np.array(rep["tip_rotation"]).shape == (3, 3)
    assert [s["q_m"] for s in rep["segments"]] == rep["q_m"]
    # the same configuration as a bending vector in degrees
    bd = [f"{math.degrees(x)!r},{math.degrees(y)!r}" for x, y in b]
    rc, out2, _ = _run(capsys, ["kinematics", "--robot", f, "--bending-deg", bd[0], "--bending-deg", bd[1], "--json"])
    np.testing.assert_allclose(json.loads(out2)["tip_position_m"], rep["tip_position_m"], atol=1e-15)


def test_cli_kinematics_exact_model_and_text(capsys):
    f = str(ROBOTS / "xu_simaan_7p5mm.toml")
    rc, out, _ = _run(capsys, ["kinematics", "--robot", f, "--config", "60,15", "--model", "exact"])
    assert rc == 0 and "q = [" in out and "tip position" in out


@pytest.mark.parametrize("argv,needle", [
    (["kinematics", "--robot", "nonexistent.toml", "--config", "60,15"], "nonexistent.toml"),
    (["kinematics", "--robot", str(ROBOTS / "xu_simaan_7p5mm.toml"), "--config", "60,15", "--config", "70,0"],
     "1 segment"),
    (["kinematics", "--robot", str(ROBOTS / "xu_simaan_7p5mm.toml"), "--config", "60"], "--config"),
    (["kinematics", "--robot", str(ROBOTS / "xu_simaan_7p5mm.toml"), "--config", "100,0"], "theta_L"),
    (["kinematics", "--robot", str(ROBOTS / "xu_simaan_7p5mm.toml"), "--config", "60,0", "--model", "spline"], "model"),
])
def test_cli_errors_are_one_line_and_exit_2(capsys, argv, needle):
    rc, out, err = _run(capsys, argv)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and needle in err


def test_cli_check(capsys, tmp_path):
    rc, out, err = _run(capsys, ["check", str(ROBOTS / "two_segment_4p2mm.toml")])
    assert rc == 0 and "2 segments" in out and "OK" in out
    bad = tmp_path / "bad.toml"
    bad.write_text((ROBOTS / "xu_simaan_7p5mm.toml").read_text()
                   .replace("pitch_radius_mm = 3.0", "pitch_radius_mm = -3.0"))
    rc, out, err = _run(capsys, ["check", str(bad)])
    assert rc == 2 and "segments[0].pitch_radius_mm" in err and err.count("\n") == 1
