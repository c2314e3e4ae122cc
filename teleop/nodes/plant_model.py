"""The simulated robot: :class:`TruePlant` turns an actuation command into the true bend and tip pose.

:class:`TruePlant` is the physics of the plant node (:mod:`teleop.nodes.plant`, which does the timing,
the transport, the tracker and the tip load), without transport: per tick :meth:`TruePlant.step`
rate-limits every actuator toward the command (``ACTUATOR_RATE_M_S``) and the base joints toward theirs,
turns the applied q into the true bending vectors and returns the tip pose.

The true robot
--------------
The robot description's ``[segments.plant]`` calibration (default: the
controller's ``[segments.calibration]``; the paper's kappa = 1.169,
theta_Lc = 15.21 deg for the 7.5 mm robot) is the plant's true calibration
**relative to the controller's circular model**, exactly as the paper's
Eq. (38) was measured (Fig. 12: actuation from the circular Eq. 36, bend
measured).  Per segment k and tick:

1. own actuation ``q_own`` = q minus the geometric pass-through of the
   proximal segments' true bends;
2. its Eq. (36) bend ``c = pinv(J_q36) q_own`` (the bend the uncalibrated
   circular model assigns to it; magnitude ``theta_36``, direction ``delta``);
3. Eq. (38) inverted: the true bend magnitude is
   ``theta = max(0, theta_36 + o) / kappa``, ``o = (kappa - 1) theta_0 - theta_Lc``
   (``o = 0`` for every calibration :class:`cbr.Calibration` accepts, so
   ``theta = theta_36 / kappa``);
4. the **exact** model (elliptic integrals, mode 1, ``ExactInverse``) adds
   what a two-parameter calibration cannot represent: the bend the exact
   robot takes under the circular actuation of step 3's bend, divided by its
   mean radial gain over delta at that magnitude (``ExactInverse.radial_gain_table``).  So the
   exact model's three-fold anisotropy in delta (about +-1.5 % of the bend at
   25 deg for one 30 mm subsegment) and its bend-direction error (up to 0.9 deg
   at 25 deg) stay, but its radial mean is the description's calibration.

Why step 4 normalises: the exact model's q is not the circular one (the
circular q is its linearisation at straight; the difference grows as
theta^3).  Inverting the exact model directly would give a controller with kappa = 1
about 1/1.23 of the bend at 25 deg instead of 1/1.169 and a fully calibrated one still
6.5 % short: the plant's effective calibration would depend on the bend range, so no
recording could recover the description's values and the calibration would not close
the loop.  With the normalisation a least-squares fit of Eq. (38) over a trajectory
covering the delta circle recovers kappa and theta_Lc (``cbr calibrate``, tests/test_calibrate_e2e.py).

The tip pose is the primary's arc (exact in mode 1 for equal subsegment
lengths).  A segment the exact model cannot solve (non-standard angular
positions) or ``--model circular`` uses steps 1-3 only (Eq. 39 exactly),
announced on the log.  With ``--kappa`` the plant's theta_Lc follows it
(``(kappa - 1) 90 deg``).  :class:`TruePlant` carries no tip load: the node adds a
load's deflection to the pose in the BDS (:meth:`TruePlant.step_bds`, :mod:`teleop.nodes.tip_load`).

Keeping the rate (``ExactInverse``)
-----------------------------------
One exact solve costs 1-20 ms (measured: ~1 ms at small bends, 14-20 ms near
50-70 deg), far beyond a 1 ms tick, so the plant never solves in the loop:

1. by the robot's symmetry (secondaries at 0/120/240 deg; verified in
   tests) ``q_j(theta, delta) = g(theta, delta + sigma_j)`` with ``g`` even
   in delta, so exact solves for ``delta`` in [0, 60] deg only
   (``TABLE_THETA_STEP_RAD`` x ``TABLE_DELTA_STEP_RAD``) give ``g`` on the
   whole circle;
2. ``g`` is interpolated by a bicubic spline (periodic in delta);
3. the forward map ``c(b) = pinv(J_q) q_exact(b)`` is sampled on a fine polar
   grid and inverted onto a regular Cartesian grid of ``c``
   (``INVERSE_GRID_N`` squared nodes, scattered linear interpolation);
4. per tick: one bilinear interpolation per segment (a few microseconds).

The table is cached under ``$XDG_CACHE_HOME/cbr`` (default ``~/.cache/cbr``)
keyed by the geometry; a build (seconds) shows its progress when the log is a terminal.  Beyond
the table (the bend limit or the fold of the mode-1 branch, whichever is smaller) the bend is
clamped to its edge.

:class:`PlantOptions` holds the node's options as well (rates, tracker seed, tip load, duration):
one object configures the node and its simulated robot.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
import pinocchio as pin
from scipy.interpolate import LinearNDInterpolator, RectBivariateSpline
from tqdm import tqdm

import cbr
from cbr.errors import ConvergenceError
from cbr.kinematics.wholebody import WholeBodyRobot
from cbr.model.circular import STANDARD_ANGULAR_POSITIONS_RAD
from cbr.model.segment import SegmentGeometry
from cbr.model.segment_models import ExactSegment, make_segment
from cbr.robots import DEFAULT_ROBOT
from cbr.statics.estimation import DEFAULT_SIGMA_TAU_N
from teleop.geometry import matmul3, matvec3

__all__ = ["ExactInverse", "TruePlant", "PlantOptions", "ACTUATOR_RATE_M_S", "PLANT_RATE_HZ", "TRACKER_RATE_HZ",
           "TRUTH_RATE_HZ", "LOAD_CELL_SIGMA_N", "CONTACT_STIFFNESS_N_M"]

PLANT_RATE_HZ = 1000.0
TRACKER_RATE_HZ = 60.0
ACTUATOR_RATE_M_S = 0.020
#: Tip load: loaded solves per second (interpolated per tick), load-cell noise (N), a spring surface's
#: default stiffness (N/m).
TRUTH_RATE_HZ = 100.0
LOAD_CELL_SIGMA_N = DEFAULT_SIGMA_TAU_N
CONTACT_STIFFNESS_N_M = 300.0
TABLE_THETA_STEP_RAD = math.radians(5.0)
TABLE_DELTA_STEP_RAD = math.radians(10.0)
INVERSE_GRID_N = 121
#: The exact model's mean radial gain is tabulated on this many bends (0 to the table's edge) x directions.
RADIAL_GAIN_N_THETA = 61
RADIAL_GAIN_N_DELTA = 72
TABLE_VERSION = 1


def _cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cbr"


class ExactInverse:
    """Bend of one exact segment from its own actuation q (3,), by table (see the module docstring)."""

    def __init__(self, segment: ExactSegment, max_bending_rad: float, cache: bool = True,
                 progress: TextIO | None = None, label: str = "exact table"):
        """``progress``: a stream that shows a table build's progress (``label`` beside it); None: none."""
        self.segment = segment
        xy = np.asarray(segment.secondary_xy_m)
        self.Jq = np.stack([-xy[:, 0], xy[:, 1]], axis=1)  # circular kappa = 1, (3, 2)
        self.P = np.linalg.pinv(self.Jq)  # (2, 3): c = P q
        key = hashlib.sha1(repr((TABLE_VERSION, segment.geometry, max_bending_rad, TABLE_THETA_STEP_RAD,
                                 TABLE_DELTA_STEP_RAD, INVERSE_GRID_N)).encode()).hexdigest()[:16]
        path = _cache_dir() / f"plant-exact-{key}.npz"
        self.build_s = 0.0
        self.from_cache = False
        if cache and path.is_file():
            try:
                d = np.load(path)
                self.thetas, self.g, self.cmax, self.grid = d["thetas"], d["g"], float(d["cmax"]), d["grid"]
                self.theta_max = float(self.thetas[-1])
                self.from_cache = True
            except (OSError, KeyError, ValueError):
                self.from_cache = False
        if not self.from_cache:
            t0 = time.perf_counter()
            self._build(max_bending_rad, progress, label)
            self.build_s = time.perf_counter() - t0
            if cache:
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = path.with_suffix(".tmp.npz")
                    np.savez(tmp, thetas=self.thetas, g=self.g, cmax=self.cmax, grid=self.grid)
                    os.replace(tmp, path)
                except OSError:
                    pass
        self.n = self.grid.shape[0]
        self.h = 2.0 * self.cmax / (self.n - 1)
        self._grid = self.grid.tolist()
        self._P = self.P.tolist()

    # ---- table construction
    def _build(self, max_bending_rad: float, progress: TextIO | None, label: str) -> None:
        n_th = int(math.ceil(max_bending_rad / TABLE_THETA_STEP_RAD)) + 1
        thetas = np.linspace(0.0, max_bending_rad, n_th)
        n_ds = int(round((math.pi / 3) / TABLE_DELTA_STEP_RAD)) + 1
        ds = np.linspace(0.0, math.pi / 3, n_ds)
        nd = 6 * (n_ds - 1)
        deltas = np.arange(nd) * (2.0 * math.pi / nd)  # [0, 2 pi)
        g = np.zeros((n_th, nd))
        ok_rows = 1
        sig = STANDARD_ANGULAR_POSITIONS_RAD
        with tqdm(total=n_th - 1, desc=label, unit="bend", file=progress, disable=progress is None,
                  leave=False) as bar:
            for i, th in enumerate(thetas[1:], start=1):
                row = np.full(nd, np.nan)
                try:
                    for d in ds:
                        q = self.segment.q_m((th * math.cos(d), th * math.sin(d)))
                        for j in range(3):
                            for dd in (d + sig[j], -(d + sig[j])):
                                row[int(round((dd % (2 * math.pi)) / (2 * math.pi / nd))) % nd] = q[j]
                except ConvergenceError:
                    break  # the mode-1 branch folds: the table ends at the previous row
                if np.any(np.isnan(row)):
                    raise RuntimeError("symmetric fill left a hole in the exact table")  # a bug, not a user error
                g[i] = row
                ok_rows = i + 1
                bar.update()
        self.thetas, self.g = thetas[:ok_rows], g[:ok_rows]
        self.theta_max = float(self.thetas[-1])
        # periodic spline in delta: pad 3 on each side
        pad = 3
        dpad = np.concatenate([deltas[-pad:] - 2 * math.pi, deltas, deltas[:pad] + 2 * math.pi])
        gpad = np.concatenate([self.g[:, -pad:], self.g, self.g[:, :pad]], axis=1)
        spl = RectBivariateSpline(self.thetas, dpad, gpad, kx=min(3, len(self.thetas) - 1), ky=3)
        # forward map on a fine polar grid
        tf = np.linspace(0.0, self.theta_max, 4 * len(self.thetas))
        df = np.linspace(0.0, 2 * math.pi, 4 * nd, endpoint=False)
        T, D = np.meshgrid(tf, df, indexing="ij")
        qs = np.stack([spl.ev(T.ravel(), ((D.ravel() + s) % (2 * math.pi))) for s in sig], axis=1)
        c = qs @ self.P.T
        b = np.stack([T.ravel() * np.cos(D.ravel()), T.ravel() * np.sin(D.ravel())], axis=1)
        self.cmax = float(np.max(np.abs(c))) * 1.02
        ax = np.linspace(-self.cmax, self.cmax, INVERSE_GRID_N)
        CX, CY = np.meshgrid(ax, ax, indexing="ij")
        interp = LinearNDInterpolator(c, b)
        grid = interp(CX, CY)  # (N, N, 2), NaN outside the reachable set
        # outside: the bend on the boundary in the same direction
        bad = np.isnan(grid[..., 0])
        if np.any(bad):
            ang = np.arctan2(CY[bad], CX[bad])
            rim = np.stack([self.theta_max * np.cos(ang), self.theta_max * np.sin(ang)], axis=1)
            grid[bad] = rim
        self.grid = grid
        self._spline = spl

    # ---- runtime
    def bend(self, q_own) -> tuple[float, float]:
        """True bending vector (rad) for the segment's own (calibration-corrected) actuation q (3,), m."""
        P = self._P
        cx = P[0][0] * q_own[0] + P[0][1] * q_own[1] + P[0][2] * q_own[2]
        cy = P[1][0] * q_own[0] + P[1][1] * q_own[1] + P[1][2] * q_own[2]
        fx = (cx + self.cmax) / self.h
        fy = (cy + self.cmax) / self.h
        n1 = self.n - 1
        fx = 0.0 if fx < 0.0 else (n1 - 1e-9 if fx > n1 - 1e-9 else fx)
        fy = 0.0 if fy < 0.0 else (n1 - 1e-9 if fy > n1 - 1e-9 else fy)
        i, j = int(fx), int(fy)
        ax, ay = fx - i, fy - j
        G = self._grid
        g00, g01, g10, g11 = G[i][j], G[i][j + 1], G[i + 1][j], G[i + 1][j + 1]
        u = (1 - ax) * ((1 - ay) * g00[0] + ay * g01[0]) + ax * ((1 - ay) * g10[0] + ay * g11[0])
        v = (1 - ax) * ((1 - ay) * g00[1] + ay * g01[1]) + ax * ((1 - ay) * g10[1] + ay * g11[1])
        th = math.hypot(u, v)
        if th > self.theta_max:
            u, v = u * self.theta_max / th, v * self.theta_max / th
        return u, v

    def radial_gain_table(self, n_theta: int = RADIAL_GAIN_N_THETA, n_delta: int = RADIAL_GAIN_N_DELTA):
        """Mean radial gain of the exact robot under circular actuation: ``(thetas (n,), gains (n,))``.

        ``gains[i]`` = mean over ``n_delta`` directions delta of ``|bend(q36(theta_i, delta))| / theta_i``,
        ``q36`` the circular Eq. (36) actuation (kappa = 1), theta in rad; ``gains[0]`` = 1 (the
        circular model is the exact one's linearisation at straight).  Plain lookups of :meth:`bend`.
        """
        thetas = np.linspace(0.0, self.theta_max, n_theta)
        deltas = np.arange(n_delta) * (2.0 * math.pi / n_delta)
        gains = np.ones(n_theta)
        for i, th in enumerate(thetas[1:], start=1):
            acc = 0.0
            for d in deltas:
                q = self.Jq @ np.array([th * math.cos(d), th * math.sin(d)])
                acc += math.hypot(*self.bend(q.tolist()))
            gains[i] = acc / (n_delta * th)
        return thetas, gains


@dataclass
class PlantOptions:
    """The plant's options (SI units): the simulated robot reads ``model``, ``kappa`` and
    ``actuator_rate_m_s``; the node the robot file, the rates, the tracker's seed, the tip load and the duration."""

    robot_file: str = DEFAULT_ROBOT
    rate_hz: float = PLANT_RATE_HZ
    tracker_rate_hz: float = TRACKER_RATE_HZ
    actuator_rate_m_s: float = ACTUATOR_RATE_M_S
    kappa: float | None = None  # override of the description's plant calibration
    seed: int = 0
    model: str = "exact"
    seconds: float | None = None
    tip_force_n: tuple[float, float, float] | None = None  # a constant tip force, segment 0's BDS
    contact_plane: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None  # (point m, normal)
    contact_stiffness_n_m: float = CONTACT_STIFFNESS_N_M
    load_cell_sigma_n: float = LOAD_CELL_SIGMA_N
    truth_rate_hz: float = TRUTH_RATE_HZ


class TruePlant:
    """The simulated robot without transport: ``step(q_cmd, dt)`` -> applied q, true b, tip pose."""

    def __init__(self, desc: cbr.description.RobotDescription, opts: PlantOptions, log: TextIO = sys.stderr):
        """The simulated robot of ``desc`` (``opts``: ``model``, ``kappa``, ``actuator_rate_m_s``); what it
        builds goes to ``log``, with a table build's progress when ``log`` is a terminal."""
        self.desc = desc
        self.K = len(desc.segments)
        self.circ = desc.build("circular", plant=True)  # geometry (pose), pass-through coupling
        self.kappas = [opts.kappa if opts.kappa is not None else s.plant_calibration.kappa for s in desc.segments]
        # Eq. (38)'s straight offset o = (kappa - 1) theta_0 - theta_Lc (0 within 0.005 deg for any accepted
        # Calibration; with a --kappa override theta_Lc follows kappa, o = 0)
        self.offsets = [0.0 if opts.kappa is not None else s.plant_calibration.straight_offset_rad
                        for s in desc.segments]
        self.inverses: list[ExactInverse | None] = []
        self.gains: list[list | None] = []  # per segment: (thetas, mean radial gains) of the exact model
        progress = log if _is_terminal(log) else None
        for k, s in enumerate(desc.segments):
            inv = None
            if opts.model == "exact":
                try:
                    ex = desc.build("exact", plant=True).segments[k] if self.K == 1 else _exact_segment(desc, k)
                    inv = ExactInverse(ex, s.limits.max_bending_rad, progress=progress,
                                       label=f"plant: segment {k}: exact table")
                    print(f"plant: segment {k}: exact table, bend <= {math.degrees(inv.theta_max):.1f} deg, "
                          + ("from cache" if inv.from_cache else f"built in {inv.build_s:.2f} s"), file=log)
                except cbr.ParameterError as exc:
                    print(f"plant: segment {k}: exact model unavailable ({exc}); circular model instead", file=log)
            self.inverses.append(inv)
            self.gains.append(None if inv is None else [a.tolist() for a in inv.radial_gain_table()])
        xy = [seg.secondary_xy_m for seg in self.circ.segments]
        self.pinv = [np.linalg.pinv(np.stack([-np.asarray(x)[:, 0], np.asarray(x)[:, 1]], axis=1)).tolist() for x in xy]
        self.xy = xy
        self.max_bend = [s.limits.max_bending_rad for s in desc.segments]
        self.q = [0.0] * (3 * self.K)
        self.rate = opts.actuator_rate_m_s
        # the rigid base (the description's URDF, or the fixed base): joints start at home and follow the
        # base commands at their URDF velocity limits; the tip pose is in the world (the URDF's root)
        self.whole = WholeBodyRobot.from_description(desc, model="circular", plant=True, geometry=False)
        base = self.whole.base
        self.nb = base.nq
        self.base_euclidean = base.euclidean
        self.q_base = [float(x) for x in base.home()]
        self.base_vmax = [float(v) for v in base.velocity_limit]
        self._R_mount = base.transform_attach_from_bds[:3, :3].tolist()
        self._p_mount = base.transform_attach_from_bds[:3, 3].tolist()
        self._bds_key, self._bds = None, None

    def step(self, q_cmd, dt: float, base_cmd=None):
        """Apply the actuation command ``q_cmd`` (3K,) m and the base command ``base_cmd`` (nq,) (None: hold)
        for ``dt`` s under the rate limits; returns ``(q, b, p_world, R_world)`` (no tip load)."""
        q, b, p, R = self.step_bds(q_cmd, dt, base_cmd)
        return (q, b) + self.to_world(p, R)

    def unloaded_tip_bds(self, q):
        """The unloaded tip pose ``(p, R)`` in BDS for the applied actuation ``q`` (3K,) m."""
        b = self.bending(q)
        p, R, _ = self.circ.tip_pose_and_jacobian_fast([(b[2 * k], b[2 * k + 1]) for k in range(self.K)])
        return p, R

    def step_bds(self, q_cmd, dt: float, base_cmd=None):
        """:meth:`step` with the tip pose in segment 0's BDS (where a tip load's deflection is added)."""
        lim = self.rate * dt
        q = [qa + max(-lim, min(lim, qc - qa)) for qa, qc in zip(self.q, q_cmd)]
        self.q = q
        if base_cmd is not None and self.nb:
            if self.base_euclidean:
                self.q_base = [x + max(-v * dt, min(v * dt, c - x))
                               for x, c, v in zip(self.q_base, base_cmd, self.base_vmax)]
            else:
                self.q_base = [float(c) for c in base_cmd]
        b = self.bending(q)
        p, R, _ = self.circ.tip_pose_and_jacobian_fast([(b[2 * k], b[2 * k + 1]) for k in range(self.K)])
        return q, b, p, R

    def transform_world_from_bds(self):
        """``(p (3,), R 3x3)`` of the BDS in the world at the applied base joints, plain lists (Pinocchio's FK
        only when the joints moved since the last call: a fixed or resting base costs nothing per tick)."""
        key = tuple(self.q_base)
        if key == self._bds_key:
            return self._bds
        self._bds_key, self._bds = key, self._transform_world_from_bds()
        return self._bds

    def _transform_world_from_bds(self):
        w = self.whole
        pin.forwardKinematics(w.model, w.data, np.asarray(self.q_base, dtype=float))
        oMf = pin.updateFramePlacement(w.model, w.data, w.base.attach_frame_id)
        Ra, pa = oMf.rotation.tolist(), oMf.translation.tolist()
        Rm, pm = self._R_mount, self._p_mount
        R = matmul3(Ra, Rm)
        d = matvec3(Ra, pm)
        return [pa[0] + d[0], pa[1] + d[1], pa[2] + d[2]], R

    def to_world(self, p_bds, R_bds):
        """A pose in the BDS -> the world, at the applied base joints."""
        pb, Rb = self.transform_world_from_bds()
        d = matvec3(Rb, p_bds)
        return (pb[0] + d[0], pb[1] + d[1], pb[2] + d[2]), matmul3(Rb, R_bds)

    def bending(self, q):
        """True bending vectors (flat, 2K, rad) for the applied actuation q (3K, m): module docstring, steps 1-4."""
        b: list[float] = []
        for k in range(self.K):
            own = []
            for i, (x, y) in enumerate(self.xy[k]):
                pt = 0.0
                for j in range(k):
                    pt += -(x * b[2 * j] - y * b[2 * j + 1])
                own.append(q[3 * k + i] - pt)
            P = self.pinv[k]
            cu = P[0][0] * own[0] + P[0][1] * own[1] + P[0][2] * own[2]  # Eq. (36) bend of the own actuation
            cv = P[1][0] * own[0] + P[1][1] * own[1] + P[1][2] * own[2]
            th36 = math.hypot(cu, cv)
            th = max(0.0, th36 + self.offsets[k]) / self.kappas[k]  # Eq. (38) inverted
            s = th / th36 if th36 > 0.0 else 0.0
            u, v = cu * s, cv * s  # the calibrated circular bend (Eq. 39 exactly)
            inv = self.inverses[k]
            if inv is not None and th > 0.0:
                ue, ve = inv.bend([o * s for o in own])  # the exact robot under the circular actuation of (u, v)
                g = _interp(self.gains[k], th)
                u, v = ue / g, ve / g
            th = math.hypot(u, v)
            if th > self.max_bend[k]:
                u, v = u * self.max_bend[k] / th, v * self.max_bend[k] / th
            b += [u, v]
        return b


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, OSError, ValueError):
        return False


def _interp(table, x: float) -> float:
    """Linear interpolation in a (xs ascending, ys) table of plain lists, held at the ends."""
    xs, ys = table
    if x <= xs[0]:
        return ys[0]
    n = len(xs) - 1
    if x >= xs[n]:
        return ys[n]
    h = xs[1] - xs[0]
    i = min(n - 1, int((x - xs[0]) / h))
    f = (x - xs[i]) / h
    return ys[i] + f * (ys[i + 1] - ys[i])


def _exact_segment(desc, k: int):
    s = desc.segments[k]
    g = SegmentGeometry(s.geometry.subsegment_lengths_m, s.plant_pitch_radius_m, s.geometry.tubes)
    return make_segment("exact", g, s.angular_positions_rad)


