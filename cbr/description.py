"""Robot descriptions: TOML files (stdlib ``tomllib``) validated on load.

Every problem of a file is reported at once, each with its path
(``segments[1].pitch_radius_mm``), the value found and the allowed range or
type; unknown keys are errors.  Units are in the key names (mm, deg, GPa);
the loaded :class:`RobotDescription` is SI.  Layout of a file::

    schema_version = 1
    name = "..."                       # required
    description = "..."                # optional
    illustrative = ["segments[0].limits.pull_stroke_mm", ...]   # values not from the paper

    [base]                             # optional: the rigid base (a Pinocchio model, cbr.kinematics.base)
    urdf = "base/stage4.urdf"          # optional: URDF of the base, relative to this file
    attach_frame = "cbr_mount"         # required with urdf: the frame carrying the BDS
    position_mm = [0.0, 0.0, 0.0]      # pose of the BDS in the attach frame (in the world without urdf)
    rpy_deg = [0.0, 0.0, 0.0]          # roll, pitch, yaw (x, y, z fixed axes)

    [[segments]]                       # base to tip, segments[0] proximal
    name = "..."                       # optional
    subsegment_lengths_mm = [30.0]     # paper order: t = 1 (distal) first
    pitch_radius_mm = 3.0
    angular_positions_deg = [0.0, 120.0, 240.0]   # optional, default (0, 120, 240)
    [segments.backbones]               # per backbone, order 1, 2, 3, p
    youngs_modulus_gpa = [62.0, 62.0, 62.0, 62.0]
    outer_diameter_mm = [0.889, 0.889, 0.889, 0.889]
    inner_diameter_mm = [0.762, 0.762, 0.762, 0.762]
    [segments.limits]
    pull_stroke_mm = 6.0               # q >= -pull (backbone pulled in)
    push_stroke_mm = 6.0               # q <= push
    max_bending_deg = 75.0
    [segments.calibration]             # the controller's Eq. (39)
    kappa = 1.169
    theta_lc_deg = 15.21
    [segments.plant]                   # optional: the true plant (simulation)
    kappa = 1.0
    theta_lc_deg = 0.0
    pitch_radius_mm = 3.0

Routing of distal backbones through proximal segments: :mod:`cbr.model.multisegment`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cbr.robots as robots
from cbr.errors import CbrError, ParameterError
from cbr.model.circular import CALIBRATION_OFFSET_TOL_RAD, THETA_0, Calibration
from cbr.model.multisegment import MultiSegmentRobot, SegmentLimits
from cbr.model.params import Resolution, Tube
from cbr.model.segment import SegmentGeometry
from cbr.model.segment_models import make_segment

__all__ = [
    "SCHEMA_VERSION",
    "Problem",
    "RobotFileError",
    "SegmentDescription",
    "RobotDescription",
    "load_description",
    "parse_robot",
]

SCHEMA_VERSION = 1
#: Smallest clearance between two tubes in a disk (mm) below which holes collide.
MIN_HOLE_CLEARANCE_MM = 0.0


@dataclass(frozen=True)
class Problem:
    """One problem in a description: ``path`` (``segments[1].pitch_radius_mm``), ``value``, ``allowed``."""

    path: str
    value: Any
    allowed: str

    def __str__(self) -> str:
        return f"{self.path} = {self.value!r}: expected {self.allowed}"


class RobotFileError(CbrError, ValueError):
    """A robot description is invalid; ``problems`` lists every problem, ``source`` the file."""

    def __init__(self, source: str, problems: list[Problem]):
        self.source, self.problems = source, tuple(problems)
        n = len(self.problems)
        super().__init__(f"{source}: {n} problem{'s' if n != 1 else ''}: " + "; ".join(str(p) for p in self.problems))


@dataclass(frozen=True)
class SegmentDescription:
    """One segment, SI; ``calibration`` is the controller's, ``plant_*`` the simulated plant's."""

    name: str
    geometry: SegmentGeometry
    angular_positions_rad: tuple[float, float, float]
    limits: SegmentLimits
    calibration: Calibration
    plant_calibration: Calibration
    plant_pitch_radius_m: float


@dataclass(frozen=True)
class RobotDescription:
    """A validated robot description (SI units); ``segments[0]`` is proximal."""

    name: str
    description: str
    segments: tuple[SegmentDescription, ...]
    base_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    illustrative: tuple[str, ...] = field(default_factory=tuple)
    source: str = "<dict>"
    #: absolute path of the base URDF, or None for a fixed base
    base_urdf: str | None = None
    #: the URDF frame the BDS is attached to (with ``base_urdf``)
    base_attach_frame: str | None = None

    def build(self, model: str = "circular", plant: bool = False,
              resolution: Resolution | None = None) -> MultiSegmentRobot:
        """The :class:`MultiSegmentRobot` of this description.

        ``model``: "circular" or "exact"; ``plant=True`` uses the plant's
        calibration and pitch radius instead of the controller's.
        """
        segs = []
        for s in self.segments:
            g = s.geometry
            if plant:
                g = SegmentGeometry(g.subsegment_lengths_m, s.plant_pitch_radius_m, g.tubes)
            segs.append(make_segment(model, g, s.angular_positions_rad,
                                     s.plant_calibration if plant else s.calibration, resolution))
        return MultiSegmentRobot(segs, [s.limits for s in self.segments])

    def summary(self) -> str:
        """Human-readable summary (mm, deg)."""
        lines = [f"{self.name}: {len(self.segments)} segment{'s' if len(self.segments) != 1 else ''}"
                 + (f" - {self.description}" if self.description else "")]
        for k, s in enumerate(self.segments):
            g = s.geometry
            lens = ", ".join(f"{v * 1e3:g}" for v in g.subsegment_lengths_m)
            ang = ", ".join(f"{math.degrees(a):g}" for a in s.angular_positions_rad)
            t = g.tubes[0]
            lines.append(
                f"  segments[{k}] {s.name}: L = {g.length_m * 1e3:g} mm "
                f"({g.n} subsegment{'s' if g.n != 1 else ''}: {lens} mm), "
                f"r = {g.pitch_radius_m * 1e3:g} mm, sigma = ({ang}) deg, "
                f"tubes {t.outer_diameter_m * 1e3:g}/{t.inner_diameter_m * 1e3:g} mm "
                f"E = {t.youngs_modulus_pa * 1e-9:g} GPa"
            )
            lines.append(
                f"      stroke -{s.limits.pull_stroke_m * 1e3:g}..+{s.limits.push_stroke_m * 1e3:g} mm, "
                f"bending <= {math.degrees(s.limits.max_bending_rad):g} deg, "
                f"calibration kappa = {s.calibration.kappa:g}, "
                f"theta_Lc = {math.degrees(s.calibration.theta_lc_rad):g} deg"
            )
        if self.illustrative:
            lines.append(f"  illustrative (not from the paper): {len(self.illustrative)} values")
        return "\n".join(lines)


# ---------------------------------------------------------------- validation

class _Checker:
    def __init__(self):
        self.problems: list[Problem] = []

    def add(self, path, value, allowed):
        self.problems.append(Problem(path, value, allowed))

    def table(self, path, d, required, optional):
        """Check d is a table and has no unknown keys; report missing required keys."""
        if not isinstance(d, dict):
            self.add(path, d, "a table")
            return False
        allowed = list(required) + list(optional)
        for key in d:
            if key not in allowed:
                self.add(_join(path, key), d[key], "no such key; allowed keys: " + ", ".join(allowed))
        for key in required:
            if key not in d:
                self.add(_join(path, key), None, "a value (required key missing)")
        return True

    def number(self, path, v, lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False, unit=""):
        rng = (f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
               f"{' ' + unit if unit else ''}")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.add(path, v, rng)
            return None
        x = float(v)
        if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo) or (hi_open and x == hi):
            self.add(path, v, rng)
            return None
        return x

    def numbers(self, path, v, n, **kw):
        if not isinstance(v, list) or (n is not None and len(v) != n) or (n is None and len(v) < 1):
            self.add(path, v, f"a list of {n if n is not None else 'one or more'} numbers")
            return None
        out = [self.number(f"{path}[{i}]", x, **kw) for i, x in enumerate(v)]
        return None if any(x is None for x in out) else out

    def string(self, path, v):
        if not isinstance(v, str):
            self.add(path, v, "a string")
            return None
        return v


def _join(path, key):
    return f"{path}.{key}" if path else key


_TOP_REQUIRED = ("schema_version", "name", "segments")
_TOP_OPTIONAL = ("description", "illustrative", "base")
_SEG_REQUIRED = ("subsegment_lengths_mm", "pitch_radius_mm", "backbones", "limits", "calibration")
_SEG_OPTIONAL = ("name", "angular_positions_deg", "plant")
_TUBE_KEYS = ("youngs_modulus_gpa", "outer_diameter_mm", "inner_diameter_mm")
_LIMIT_KEYS = ("pull_stroke_mm", "push_stroke_mm", "max_bending_deg")
_CAL_KEYS = ("kappa", "theta_lc_deg")


def _calibration(c: _Checker, path, d, required=True):
    if not c.table(path, d, _CAL_KEYS if required else (), _CAL_KEYS if not required else ()):
        return None
    k = (c.number(_join(path, "kappa"), d["kappa"], 0.0, 10.0, lo_open=True) if "kappa" in d
         else (None if required else 1.0))
    if "theta_lc_deg" in d:
        t = c.number(_join(path, "theta_lc_deg"), d["theta_lc_deg"], -90.0, 90.0, unit="deg")
    else:  # an optional theta_Lc defaults to the value consistent with kappa
        t = None if (required or k is None) else math.degrees((k - 1.0) * THETA_0)
    if k is None or t is None:
        return None
    try:
        return Calibration(k, math.radians(t))
    except ParameterError:
        want = math.degrees((k - 1.0) * THETA_0)
        c.add(_join(path, "theta_lc_deg"), d.get("theta_lc_deg", 0.0),
              f"(kappa - 1) * 90 deg = {want:.6g} deg within {math.degrees(CALIBRATION_OFFSET_TOL_RAD):g} deg "
              "(Eq. 39 must give q = 0 at straight)")
        return None


def _segment(c: _Checker, path, d):
    if not c.table(path, d, _SEG_REQUIRED, _SEG_OPTIONAL):
        return None
    name = c.string(_join(path, "name"), d["name"]) if "name" in d else path
    lens = c.numbers(_join(path, "subsegment_lengths_mm"), d["subsegment_lengths_mm"], None, lo=0.0, hi=1000.0,
                     lo_open=True, unit="mm") if "subsegment_lengths_mm" in d else None
    r = c.number(_join(path, "pitch_radius_mm"), d["pitch_radius_mm"], 0.0, 100.0, lo_open=True, unit="mm") \
        if "pitch_radius_mm" in d else None
    ang = [0.0, 120.0, 240.0]
    if "angular_positions_deg" in d:
        ang = c.numbers(_join(path, "angular_positions_deg"), d["angular_positions_deg"], 3,
                        lo=-360.0, hi=360.0, unit="deg")
        if ang is not None:
            for i in range(3):
                for j in range(i):
                    if abs(math.remainder(ang[i] - ang[j], 360.0)) < 1e-9:
                        c.add(f"{path}.angular_positions_deg[{i}]", ang[i], "three distinct angles (mod 360 deg)")
    tubes = None
    bp = _join(path, "backbones")
    if "backbones" in d and c.table(bp, d["backbones"], _TUBE_KEYS, ()):
        b = d["backbones"]
        E = c.numbers(_join(bp, "youngs_modulus_gpa"), b["youngs_modulus_gpa"], 4, lo=0.0, hi=1000.0, lo_open=True,
                      unit="GPa") if "youngs_modulus_gpa" in b else None
        do = c.numbers(_join(bp, "outer_diameter_mm"), b["outer_diameter_mm"], 4, lo=0.0, hi=20.0, lo_open=True,
                       unit="mm") if "outer_diameter_mm" in b else None
        di = c.numbers(_join(bp, "inner_diameter_mm"), b["inner_diameter_mm"], 4, lo=0.0, hi=20.0,
                       unit="mm") if "inner_diameter_mm" in b else None
        if do is not None and di is not None:
            for j in range(4):
                if di[j] >= do[j]:
                    c.add(f"{bp}.inner_diameter_mm[{j}]", di[j], f"0 <= d_i < d_o = {do[j]:g} mm")
                    di = None
                    break
        if E is not None and do is not None and di is not None:
            tubes = tuple(Tube(do[j] * 1e-3, di[j] * 1e-3, E[j] * 1e9) for j in range(4))
    limits = None
    lp = _join(path, "limits")
    if "limits" in d and c.table(lp, d["limits"], _LIMIT_KEYS, ()):
        lim = d["limits"]
        pull = c.number(_join(lp, "pull_stroke_mm"), lim["pull_stroke_mm"], 0.0, 1000.0, lo_open=True, unit="mm") \
            if "pull_stroke_mm" in lim else None
        push = c.number(_join(lp, "push_stroke_mm"), lim["push_stroke_mm"], 0.0, 1000.0, lo_open=True, unit="mm") \
            if "push_stroke_mm" in lim else None
        bend = c.number(_join(lp, "max_bending_deg"), lim["max_bending_deg"], 0.0, 180.0, lo_open=True, unit="deg") \
            if "max_bending_deg" in lim else None
        if None not in (pull, push, bend):
            limits = SegmentLimits(pull * 1e-3, push * 1e-3, math.radians(bend))
    cal = _calibration(c, _join(path, "calibration"), d["calibration"]) if "calibration" in d else None
    plant_cal, plant_r = cal, r
    if "plant" in d:
        pp = _join(path, "plant")
        p = d["plant"]
        if c.table(pp, p, (), _CAL_KEYS + ("pitch_radius_mm",)):
            if "kappa" in p or "theta_lc_deg" in p:
                plant_cal = _calibration(c, pp, {k: p[k] for k in _CAL_KEYS if k in p}, required=False)
            if "pitch_radius_mm" in p:
                plant_r = c.number(_join(pp, "pitch_radius_mm"), p["pitch_radius_mm"], 0.0, 100.0,
                                   lo_open=True, unit="mm")
    # holes of this segment's secondaries and the primary must not overlap
    if r is not None and ang is not None and tubes is not None:
        pts = [(r * math.cos(math.radians(a)), r * math.sin(math.radians(a)), tubes[i].outer_diameter_m * 1e3 / 2)
               for i, a in enumerate(ang)] + [(0.0, 0.0, tubes[3].outer_diameter_m * 1e3 / 2)]
        for i in range(4):
            for j in range(i):
                gap = math.hypot(pts[i][0] - pts[j][0], pts[i][1] - pts[j][1]) - pts[i][2] - pts[j][2]
                if gap <= MIN_HOLE_CLEARANCE_MM:
                    c.add(_join(path, "pitch_radius_mm"), d["pitch_radius_mm"],
                          f"a pitch circle on which backbones {j + 1 if j < 3 else 'p'} and {i + 1 if i < 3 else 'p'} "
                          f"do not overlap (they overlap by {-gap:.3g} mm)")
    if None in (lens, r, ang, tubes, limits, cal, plant_cal, plant_r):
        return None
    geom = SegmentGeometry(tuple(v * 1e-3 for v in lens), r * 1e-3, tubes)
    return SegmentDescription(name, geom, tuple(math.radians(a) for a in ang), limits, cal, plant_cal, plant_r * 1e-3)


def _check_shared_holes(c: _Checker, segs) -> None:
    """In segment j's disks sit the primary and the secondaries of segments j, j+1, ...: no overlaps."""
    for j in range(len(segs)):
        holes = [(0.0, 0.0, segs[j].geometry.tubes[3].outer_diameter_m / 2, None)]
        for k in range(j, len(segs)):
            s = segs[k]
            for i, ((x, y), t) in enumerate(zip(
                    [(s.geometry.pitch_radius_m * math.cos(a), s.geometry.pitch_radius_m * math.sin(a))
                     for a in s.angular_positions_rad], s.geometry.tubes[:3])):
                holes.append((x, y, t.outer_diameter_m / 2, (k, i)))
        for a in range(len(holes)):
            for b in range(a):
                ha, hb = holes[a], holes[b]
                if ha[3] is None or hb[3] is None or ha[3][0] == hb[3][0]:
                    continue  # within one segment: checked with the segment
                gap = math.hypot(ha[0] - hb[0], ha[1] - hb[1]) - ha[2] - hb[2]
                if gap <= MIN_HOLE_CLEARANCE_MM * 1e-3:
                    k, i = ha[3]
                    c.add(f"segments[{k}].angular_positions_deg[{i}]", math.degrees(segs[k].angular_positions_rad[i]),
                          f"a hole clear of segments[{hb[3][0]}] backbone {hb[3][1] + 1} in segments[{j}]'s disks "
                          f"(they overlap by {-gap * 1e3:.3g} mm)")


def _path_exists(data, path: str) -> bool:
    cur = data
    for part in path.split("."):
        key, _, rest = part.partition("[")
        if not isinstance(cur, dict) or key not in cur:
            return False
        cur = cur[key]
        for idx in rest.rstrip("]").split("][") if rest else ():
            if not (idx.isdigit() and isinstance(cur, list) and int(idx) < len(cur)):
                return False
            cur = cur[int(idx)]
    return True


def parse_robot(data: dict, source: str = "<dict>") -> RobotDescription:
    """Validate a parsed TOML document; raise :class:`RobotFileError` listing every problem."""
    c = _Checker()
    if not c.table("", data, _TOP_REQUIRED, _TOP_OPTIONAL):
        raise RobotFileError(source, c.problems)
    if "schema_version" in data and (isinstance(data["schema_version"], bool)
                                     or data["schema_version"] != SCHEMA_VERSION):
        c.add("schema_version", data["schema_version"], f"{SCHEMA_VERSION}")
    name = c.string("name", data["name"]) if "name" in data else None
    if name is not None and not name.strip():
        c.add("name", name, "a non-empty string")
    desc = c.string("description", data["description"]) if "description" in data else ""
    illus: list[str] = []
    if "illustrative" in data:
        v = data["illustrative"]
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            c.add("illustrative", v, "a list of key paths (strings)")
        else:
            for i, p in enumerate(v):
                if not _path_exists(data, p):
                    c.add(f"illustrative[{i}]", p, "the path of a key present in this file")
            illus = v
    pos, rpy = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    urdf, frame = None, None
    if "base" in data and c.table("base", data["base"], (), ("position_mm", "rpy_deg", "urdf", "attach_frame")):
        b = data["base"]
        if "position_mm" in b:
            pos = c.numbers("base.position_mm", b["position_mm"], 3, unit="mm") or pos
        if "rpy_deg" in b:
            rpy = c.numbers("base.rpy_deg", b["rpy_deg"], 3, lo=-360.0, hi=360.0, unit="deg") or rpy
        if "urdf" in b:
            u = c.string("base.urdf", b["urdf"])
            if u is not None:
                here = Path(source).parent if source not in ("<dict>", "") else Path.cwd()
                p = (here / u).resolve()
                if not p.is_file():
                    c.add("base.urdf", u, f"an existing URDF file (relative to {here})")
                else:
                    urdf = str(p)
            if "attach_frame" not in b:
                c.add("base.attach_frame", None, "the URDF frame carrying the BDS (required with base.urdf)")
        if "attach_frame" in b:
            frame = c.string("base.attach_frame", b["attach_frame"])
            if "urdf" not in b:
                c.add("base.attach_frame", b["attach_frame"], "no attach_frame without base.urdf")
    segs = []
    if "segments" in data:
        s = data["segments"]
        if not isinstance(s, list) or not s:
            c.add("segments", s, "an array of one or more [[segments]] tables")
        else:
            segs = [_segment(c, f"segments[{k}]", d) for k, d in enumerate(s)]
    if not c.problems:
        _check_shared_holes(c, segs)
    if c.problems:
        raise RobotFileError(source, c.problems)
    return RobotDescription(name, desc, tuple(segs), tuple(v * 1e-3 for v in pos),
                            tuple(math.radians(v) for v in rpy), tuple(illus), source, urdf, frame)


def load_description(robot: str | Path) -> RobotDescription:
    """Read and validate a robot description: a shipped robot's name or a TOML file (module docstring)."""
    p = robots.resolve(robot)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise RobotFileError(str(p), [Problem("<file>", str(p), f"a readable file ({exc.strerror})")]) from None
    except tomllib.TOMLDecodeError as exc:
        raise RobotFileError(str(p), [Problem("<file>", str(p), f"valid TOML ({exc})")]) from None
    return parse_robot(data, str(p))
