"""Tip loads for the simulated plant and its loaded truth.  SI units, BDS frame.

Tip loads (:class:`TipLoad`): a force (and moment) on the end disk as a function of
the tip pose, in the base frame BDS:

* :class:`ConstantForce`: a fixed force (N) at the primary's tip, e.g. a 0.5 N weight;
* :class:`SpringContact`: a spring-like surface, the plane through ``point_m`` with
  outward unit ``normal``: ``f = k * penetration * normal`` while the tip is behind
  the plane (``penetration = (point - tip) . normal > 0``), zero otherwise;
* :class:`NoLoad`.

The planar model (:mod:`cbr.statics.loads`) takes the load's component in the bending
plane: force along ``x_s = z_b`` and ``y_s = -x_1``, moment about ``z_s``
(:func:`cbr.statics.estimation.wrench_from_bds`); the rest (force normal to the bending
plane, moments about ``x_s``, ``y_s``) is reported as ``out_of_plane`` and dropped.

The loaded truth (:class:`LoadedTruth`): for an applied command ``q`` the true
lengths (:class:`cbr.statics.compensation.ActuationModel` with the plant's calibration and
its radial gain, so that at zero load it moves as the plant's kinematics), the
equilibrium under the load with those lengths held (:func:`cbr.statics.loads.deflect`;
a pose-dependent load by fixed-point iteration between pose and load), the tip
pose, the true actuation forces (Eq. 34) and their measurement with seeded
Gaussian noise.  A solve takes 4-13 ms on this machine, so :class:`TruthThread` runs
it at ``rate_hz`` (default 100 Hz) on the latest q and a 1 kHz reader follows it:

* the pose offset (loaded minus unloaded pose, which the plant adds to its own
  unloaded pose) for the plant's current q, carried linearly along the path of the
  last two solves' commands (:func:`_path_fraction`).  Interpolated in time instead
  (``read()`` without ``q_m``) it is one or two solve periods late: offline on
  recorded sessions 0.009-0.015 deg and 0.012-0.013 mm from the exact truth at the
  current q, against 0.001-0.007 deg and 0.001-0.003 mm along the path;
* the forces and the command they belong to go linearly from the previous solve to
  the latest over one solve period after the latest arrives: continuous, one period
  late.  Publish the forces with the reading's ``q_m``, not the plant's current q:
  the forces change by about 0.06 N within 5 ms on a moving robot
  (bench/bench_estimation.py), and an estimate from a mismatched pair is off by more.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from cbr.errors import CbrError, ConvergenceError, ParameterError
from cbr.model.params import SubsegmentGeometry
from cbr.model.segment import rotation_bds_from_sps
from cbr.model.subsegment import SubsegmentSolution
from cbr.statics import loads as _L
from cbr.statics.compensation import ActuationModel
from cbr.statics.estimation import tau_of, wrench_from_bds
from cbr.statics.loads import LoadedSubsegment, PlanarWrench
from teleop.errors import ConfigError
from teleop.workers import Pacer, SeqBlock, SpawnedWorker, worker_process_setup

__all__ = ["one_subsegment_geometry", "TipLoad", "NoLoad", "ConstantForce", "SpringContact", "LoadedTruth",
           "TruthSample", "TruthThread", "TruthProcess", "TruthReading", "PeriodicThread", "pose_sps", "rotvec_of",
           "TRUTH_RATE_HZ", "DEFAULT_TAU_SIGMA_N"]

TRUTH_RATE_HZ = 100.0
DEFAULT_TAU_SIGMA_N = 0.01
#: The pose-load fixed point stops when the load moved less than this (N, or N m / L): its effect on the tip
#: is then ~1e-6 of the load's deflection at 0.5 N, far below what a session resolves.
_FIXED_POINT_TOL_N = 1e-6
_FIXED_POINT_ITER = 50
#: A command whose bending plane turned more than this since the last solve (near straight) starts from
#: its unloaded state: the previous loaded state, turned, is then a worse start (40 against 2 ms seen).
_PLANE_JUMP_RAD = math.radians(30.0)


def one_subsegment_geometry(desc, what: str, plant: bool) -> SubsegmentGeometry:
    """The only subsegment of a one-segment robot description, as the loaded model here needs (the plant's
    pitch radius when ``plant``, else the controller's); ``ConfigError`` naming ``what`` needs it otherwise."""
    if len(desc.segments) != 1 or len(desc.segments[0].geometry.subsegment_lengths_m) != 1:
        raise ConfigError(f"{what} needs a robot of one segment of one subsegment (the loaded model of "
                          f"teleop.nodes.tip_load); {desc.source} has {len(desc.segments)} segments")
    s = desc.segments[0]
    g = s.geometry
    return SubsegmentGeometry(g.subsegment_lengths_m[0], s.plant_pitch_radius_m if plant else g.pitch_radius_m,
                              g.tubes)


class TipLoad:
    """A tip load: ``wrench_bds(p, R) -> (force (3,) N, moment (3,) N m)`` in BDS for the tip pose
    (position p (3,) m, rotation R (3, 3) of the end disk, both in BDS)."""

    def wrench_bds(self, position_m: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class NoLoad(TipLoad):
    def wrench_bds(self, position_m, rotation):
        return np.zeros(3), np.zeros(3)


def _vec3(name: str, v, allowed: str) -> np.ndarray:
    a = np.asarray(v, float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ParameterError(name, v, allowed)
    return a


class ConstantForce(TipLoad):
    """A constant force ``force_n`` (3,) N (BDS) at the primary's tip, and an optional moment (3,) N m."""

    def __init__(self, force_n, moment_nm=(0.0, 0.0, 0.0)):
        self.force = _vec3("force_n", force_n, "a finite force (3,) in N, BDS")
        self.moment = _vec3("moment_nm", moment_nm, "a finite moment (3,) in N m, BDS")

    def wrench_bds(self, position_m, rotation):
        return self.force.copy(), self.moment.copy()


class SpringContact(TipLoad):
    """A spring-like surface: the plane through ``point_m`` (3,) m with outward unit ``normal`` (3,)
    (BDS), stiffness ``stiffness_n_m`` (N/m): ``f = k max(0, (point - tip) . normal) normal``."""

    def __init__(self, point_m, normal, stiffness_n_m: float):
        self.point = _vec3("point_m", point_m, "a finite point (3,) in m, BDS")
        n = _vec3("normal", normal, "a finite non-zero normal (3,), BDS")
        nn = float(np.linalg.norm(n))
        if nn == 0.0:
            raise ParameterError("normal", normal, "a non-zero normal (3,), BDS")
        self.normal = n / nn
        k = float(stiffness_n_m)
        if not (math.isfinite(k) and k > 0.0):
            raise ParameterError("stiffness_n_m", stiffness_n_m, "a finite stiffness > 0 N/m")
        self.k = k

    def penetration_m(self, position_m) -> float:
        return float((self.point - np.asarray(position_m, float)) @ self.normal)

    def wrench_bds(self, position_m, rotation):
        d = self.penetration_m(position_m)
        return (self.k * d * self.normal if d > 0.0 else np.zeros(3)), np.zeros(3)


def pose_sps(state: LoadedSubsegment | SubsegmentSolution) -> tuple[np.ndarray, np.ndarray]:
    """Tip (position (3,) m, rotation (3, 3)) of one subsegment in BDS (GCS as docs/conventions.md)."""
    R_bs = rotation_bds_from_sps(state.delta_rad)
    p = R_bs @ np.asarray(state.tip_position_sps_m, float)
    a = state.alpha_rad
    c, s = math.cos(-a), math.sin(-a)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return p, R_bs @ Rz @ R_bs.T


def rotvec_of(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad of a rotation matrix (angle below pi)."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = 0.5 * float(np.linalg.norm(w))
    c = 0.5 * (float(np.trace(R)) - 1.0)
    ang = math.atan2(s, c)
    return w * (0.5 * ang / s) if s > 1e-12 else 0.5 * w


def _rotmat(v) -> np.ndarray:
    v = np.asarray(v, float)
    th = float(np.linalg.norm(v))
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1.0 - math.cos(th)) / th ** 2 * (K @ K)


@dataclass(frozen=True)
class TruthSample:
    """The plant's true state for an applied command under a tip load.  SI units, BDS unless named."""

    q_m: np.ndarray  #: (3,) applied command
    lengths_m: np.ndarray  #: (3,) true secondary lengths
    state: LoadedSubsegment  #: loaded equilibrium (lengths held)
    unloaded: SubsegmentSolution  #: the equilibrium the same command gives without load
    position_m: np.ndarray  #: (3,) loaded tip position
    rotation: np.ndarray  #: (3, 3) loaded tip orientation
    unloaded_position_m: np.ndarray
    unloaded_rotation: np.ndarray
    wrench: PlanarWrench  #: the in-plane load, SPS of the loaded state
    out_of_plane: np.ndarray  #: (3,) dropped part: force along z_s (N), moments about x_s, y_s (N m)
    force_bds_n: np.ndarray  #: (3,) the load's full force
    tau_n: np.ndarray  #: (3,) true actuation forces (Eq. 34)
    tau_measured_n: np.ndarray  #: (3,) tau plus seeded Gaussian noise
    iterations: int  #: fixed-point iterations between pose and load
    solve_s: float  #: wall time of the solve

    @property
    def deflection_m(self) -> np.ndarray:
        return self.position_m - self.unloaded_position_m

    @property
    def deflection_rotvec(self) -> np.ndarray:
        """(3,) rotation vector of rotation @ unloaded_rotation^T (BDS), rad."""
        return rotvec_of(self.rotation @ self.unloaded_rotation.T)


class LoadedTruth:
    """The plant's loaded truth for one subsegment (module docstring).

    ``geometry``; ``kappa``: the plant's calibration; ``load``: a :class:`TipLoad`;
    ``sigma_tau_n``: load-cell noise (N); ``seed``: of that noise.
    """

    def __init__(self, geometry: SubsegmentGeometry | None = None, kappa: float = 1.0, load: TipLoad | None = None,
                 sigma_tau_n: float = DEFAULT_TAU_SIGMA_N, seed: int = 0, radial_gain=None):
        self.geometry = geometry or SubsegmentGeometry()
        self.actuation = ActuationModel(self.geometry, kappa, tol_rad=1e-10, radial_gain=radial_gain)
        self.load = load or NoLoad()
        s = float(sigma_tau_n)
        if not (math.isfinite(s) and s >= 0.0):
            raise ParameterError("sigma_tau_n", sigma_tau_n, "a finite noise >= 0 N")
        self.sigma = s
        self.rng = np.random.default_rng(seed)
        self._prev: LoadedSubsegment | None = None
        self._prev_unloaded: SubsegmentSolution | None = None
        self._prev_delta0: float | None = None  # the unloaded bending plane of the previous solve

    def _planar(self, p, R, delta):
        f, m = self.load.wrench_bds(p, R)
        w, oop = wrench_from_bds(f, delta, m)
        return w, oop, f

    def _deflect(self, L, w, start, s0) -> LoadedSubsegment:
        """deflect from ``start``, else from the unloaded solution ``s0``."""
        for st in ((start, s0) if start is not s0 else (s0,)):
            try:
                return _L.deflect(L, w, self.geometry, start=st)
            except ConvergenceError as exc:
                err = exc
        raise err

    def solve(self, q_m) -> TruthSample:
        """True loaded state for the applied command ``q_m`` (3,) m.

        Raises ParameterError (straight), LoadLimitError / BucklingError / ConvergenceError.
        """
        t0 = time.perf_counter()
        bd = self.actuation.unloaded(q_m, self._prev_unloaded)
        s0, L = bd.solution, bd.lengths_m
        self._prev_unloaded = s0
        p0, R0 = pose_sps(s0)
        start = self._prev if self._prev is not None else s0
        if isinstance(start, LoadedSubsegment) and (
                np.abs(start.length_m[:3] - L).max() > _L.WARM_LENGTH_M
                or abs(_L.wrap_angle_rad(s0.delta_rad - self._prev_delta0)) > _PLANE_JUMP_RAD):
            start = s0  # far from the previous state (a jump after a stall, a near-straight plane turning)
        p, R, delta = p0, R0, s0.delta_rad
        if isinstance(start, LoadedSubsegment):
            p, R = pose_sps(start)
            # the previous state turned with the command's plane: its load-induced turn of the plane kept,
            # delta wrapped next to this command's (an unturned start more than 3 deg off would be refused
            # by deflect's angle-step guard and end in slow homotopies)
            delta = s0.delta_rad + _L.wrap_angle_rad(start.delta_rad - self._prev_delta0)
            start = replace(start, delta_rad=delta)
        w, oop, f = self._planar(p, R, delta)
        it = 0
        for it in range(1, _FIXED_POINT_ITER + 1):
            st = self._deflect(L, w, start, s0)
            p, R = pose_sps(st)
            w_new, oop, f = self._planar(p, R, st.delta_rad)
            change = max(abs(w_new.force_n[0] - w.force_n[0]), abs(w_new.force_n[1] - w.force_n[1]),
                         abs(w_new.moment_nm - w.moment_nm) / self.geometry.length_m)
            start = st
            w = w_new
            if change < _FIXED_POINT_TOL_N:
                break
        else:
            raise ConvergenceError("loaded truth: pose and contact load did not settle (a stiff contact?)",
                                   change, _FIXED_POINT_ITER, st.alpha_rad)
        self._prev = st
        self._prev_delta0 = s0.delta_rad
        tau = tau_of(st)
        noisy = tau + self.sigma * self.rng.standard_normal(3) if self.sigma > 0 else tau.copy()
        return TruthSample(np.asarray(q_m, float).copy(), L, st, s0, p, R, p0, R0, st.wrench, oop, f, tau, noisy, it,
                           time.perf_counter() - t0)


@dataclass(frozen=True)
class TruthReading:
    """What the 1 kHz plant reads from :class:`TruthThread` at one tick (interpolated)."""

    deflection_m: tuple[float, float, float]  #: add to the unloaded tip position (BDS)
    deflection_rotvec: tuple[float, float, float]  #: rotate the unloaded tip orientation by this (BDS, left)
    tau_n: tuple[float, float, float]  #: true actuation forces (no noise: add it per tick)
    lengths_m: tuple[float, float, float]
    q_m: tuple[float, float, float]  #: the command these forces belong to (interpolated like them)
    age_s: float  #: time since the latest solve was published

    def apply(self, position_m, rotation):
        """(position (3,), rotation (3, 3)) of the loaded tip from an unloaded pose (BDS)."""
        p = np.asarray(position_m, float) + np.array(self.deflection_m)
        return p, _rotmat(self.deflection_rotvec) @ np.asarray(rotation, float)


#: The pose offset is carried along the last two solves' path at most this many solve steps back or ahead.
_PATH_FRACTION_RANGE = (-1.0, 2.0)


def _path_fraction(q0, q1, q_m) -> float | None:
    """Where ``q_m`` lies along the path of the last two solves' commands ``q0 -> q1`` (3,) m, in steps
    beyond ``q1`` (0 at q1, -1 at q0), clamped to _PATH_FRACTION_RANGE; None without ``q_m`` (time
    interpolation then), 0 when the two commands coincide."""
    if q_m is None:
        return None
    d = [b - a for a, b in zip(q0, q1)]
    nn = sum(x * x for x in d)
    if nn <= 0.0:
        return 0.0
    f = sum((q - b) * x for q, b, x in zip(q_m, q1, d)) / nn
    return min(_PATH_FRACTION_RANGE[1], max(_PATH_FRACTION_RANGE[0], f))


class PeriodicThread:
    """A daemon thread calling ``self.step()`` every ``period_s`` (absolute deadlines; an overrun
    re-bases the schedule instead of bursting).  Subclasses set ``period_s`` and ``thread_name``."""

    period_s = 0.01
    thread_name = "periodic"

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.step()
            nxt += self.period_s
            delay = nxt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                nxt = time.monotonic()

    def start(self):
        self._stop = getattr(self, "_stop", None) or threading.Event()
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and wait for it (at most ``timeout_s``)."""
        self._stop.set()
        thread = getattr(self, "_thread", None)
        if thread is not None:
            thread.join(timeout_s)


class TruthThread(PeriodicThread):
    """Runs :meth:`LoadedTruth.solve` at ``rate_hz`` on the latest command; :meth:`read` interpolates.

    Thread-safe latest-value exchange (a lock around two small assignments).  A failed
    solve keeps the last sample and is counted by error type in ``errors``.
    """

    def __init__(self, truth: LoadedTruth, rate_hz: float = TRUTH_RATE_HZ):
        r = float(rate_hz)
        if not (math.isfinite(r) and 1.0 <= r <= 1000.0):
            raise ParameterError("rate_hz", rate_hz, "a rate in [1, 1000] Hz")
        self.truth, self.period_s = truth, 1.0 / r
        self.thread_name = "loaded-truth"
        self._lock = threading.Lock()
        self._q: np.ndarray | None = None
        self._samples: list[tuple[float, TruthSample]] = []  # (publication time, sample), last two
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.solves = 0
        self.errors: dict[str, int] = {}
        self.solve_times_s: list[float] = []

    def set_q(self, q_m) -> None:
        q = np.asarray(q_m, float)
        if q.shape != (3,) or not np.all(np.isfinite(q)):
            raise ParameterError("q_m", q_m, "3 finite actuation values in m")
        with self._lock:
            self._q = q.copy()

    def step(self) -> TruthSample | None:
        """One solve on the latest command (what the thread does each period); None without a command."""
        with self._lock:
            q = self._q
        if q is None:
            return None
        try:
            s = self.truth.solve(q)
        except CbrError as exc:
            name = type(exc).__name__
            self.errors[name] = self.errors.get(name, 0) + 1
            return None
        self.solves += 1
        self.solve_times_s.append(s.solve_s)
        with self._lock:
            self._samples = (self._samples + [(time.monotonic(), s)])[-2:]
        return s

    def read(self, now_s: float | None = None, q_m=None) -> TruthReading | None:
        """Truth at ``now_s`` (time.monotonic()) for the plant's current applied command ``q_m`` (3,) m
        (None: the pose offset interpolated in time too); None before the first solve.  Module docstring."""
        with self._lock:
            samples = list(self._samples)
        if not samples:
            return None
        t = time.monotonic() if now_s is None else now_s
        t1, s1 = samples[-1]
        if len(samples) == 1:
            a, s0 = 1.0, s1
        else:
            t0, s0 = samples[0]
            a = min(1.0, max(0.0, (t - t1) / max(t1 - t0, 1e-9)))
        lerp = lambda x, y: tuple(float(v) for v in (1.0 - a) * x + a * y)  # noqa: E731
        b = _path_fraction(s0.q_m, s1.q_m, q_m)
        if b is None:
            defl, rot = lerp(s0.deflection_m, s1.deflection_m), lerp(s0.deflection_rotvec, s1.deflection_rotvec)
        else:
            along = lambda x, y: tuple(float(v) for v in y + b * (y - x))  # noqa: E731
            defl, rot = along(s0.deflection_m, s1.deflection_m), along(s0.deflection_rotvec, s1.deflection_rotvec)
        return TruthReading(defl, rot, lerp(s0.tau_n, s1.tau_n), lerp(s0.lengths_m, s1.lengths_m),
                            lerp(s0.q_m, s1.q_m), t - t1)

    def latest_force_bds_n(self) -> tuple[float, float, float]:
        """The load's true force (BDS, N) of the latest solve (zeros before the first)."""
        with self._lock:
            samples = list(self._samples)
        return tuple(float(v) for v in samples[-1][1].force_bds_n) if samples else (0.0, 0.0, 0.0)

    def stats(self) -> dict:
        ts = np.array(self.solve_times_s) if self.solve_times_s else np.array([math.nan])
        return {"solves": self.solves, "errors": dict(self.errors), "rate_hz": 1.0 / self.period_s,
                "solve_ms_p50": float(np.median(ts) * 1e3), "solve_ms_p99": float(np.percentile(ts, 99) * 1e3)}


#: One published truth sample in :class:`TruthProcess`'s shared block: time, deflection (3), rotation
#: vector (3), tau (3), lengths (3), q (3), force (3).
_SAMPLE = 19


def _truth_worker(inputs, outputs, stop, geometry, kappa, load, seed, rate_hz, gain) -> None:
    worker_process_setup()
    truth = LoadedTruth(geometry, kappa, load, sigma_tau_n=0.0, seed=seed, radial_gain=gain)
    sin, sout = SeqBlock(inputs), SeqBlock(outputs)
    prev = [0.0] * _SAMPLE
    solves = errors = 0
    times: list[float] = []
    solve_max = gap_max = 0.0
    pacer = Pacer(rate_hz)
    while not stop.value:
        seq, q = sin.read()
        if seq > 0:
            try:
                s = truth.solve(q[:3])
            except CbrError:
                errors += 1
            else:
                solves += 1
                times.append(s.solve_s)
                del times[:-200]
                now = time.monotonic()
                if prev[0] > 0.0:
                    gap_max = max(gap_max, now - prev[0])
                solve_max = max(solve_max, s.solve_s)
                cur = [now, *s.deflection_m, *s.deflection_rotvec, *s.tau_n, *s.lengths_m, *s.q_m, *s.force_bds_n]
                sout.write(prev + cur + [float(solves), float(errors), float(np.median(times)), solve_max, gap_max])
                prev = cur
            if errors and solves == 0:
                _, o = sout.read()
                o[2 * _SAMPLE + 1] = float(errors)
                sout.write(o)
        pacer.wait()


class TruthProcess(SpawnedWorker):
    """:class:`TruthThread`'s work in a process of its own: a loaded solve holds the GIL for milliseconds,
    which in a thread slows the plant's 1 kHz loop down to a few hundred Hz.  Same interface
    (``set_q``, ``read``, ``latest_force_bds_n``, ``stats``, ``stop``); shared memory with a seqlock."""

    def __init__(self, geometry: SubsegmentGeometry, kappa: float, load: TipLoad, rate_hz: float = TRUTH_RATE_HZ,
                 seed: int = 0, radial_gain=None):
        r = float(rate_hz)
        if not (math.isfinite(r) and 1.0 <= r <= 1000.0):
            raise ParameterError("rate_hz", rate_hz, "a rate in [1, 1000] Hz")
        super().__init__(_truth_worker, "loaded-truth", 3, 2 * _SAMPLE + 5,
                         (geometry, float(kappa), load, int(seed), r, radial_gain))
        self.rate_hz = r

    def set_q(self, q_m) -> None:
        self._sin.write([float(v) for v in q_m[:3]])

    def read(self, now_s: float | None = None, q_m=None) -> TruthReading | None:
        """Truth at ``now_s`` (time.monotonic()) for the applied command ``q_m``, as :meth:`TruthThread.read`;
        None before the first solve."""
        _, o = self._sout.read()
        s0, s1 = o[:_SAMPLE], o[_SAMPLE:2 * _SAMPLE]
        t1 = s1[0]
        if t1 <= 0.0:
            return None
        t = time.monotonic() if now_s is None else now_s
        if s0[0] <= 0.0:
            a, s0 = 1.0, s1
        else:
            a = min(1.0, max(0.0, (t - t1) / max(t1 - s0[0], 1e-9)))
        lerp = lambda i: tuple((1.0 - a) * s0[i + k] + a * s1[i + k] for k in range(3))  # noqa: E731
        b = _path_fraction(s0[13:16], s1[13:16], q_m)
        if b is None:
            defl, rot = lerp(1), lerp(4)
        else:
            along = lambda i: tuple(s1[i + k] + b * (s1[i + k] - s0[i + k]) for k in range(3))  # noqa: E731
            defl, rot = along(1), along(4)
        return TruthReading(defl, rot, lerp(7), lerp(10), lerp(13), t - t1)

    def latest_force_bds_n(self) -> tuple[float, float, float]:
        _, o = self._sout.read()
        return tuple(o[_SAMPLE + 16:_SAMPLE + 19])

    def stats(self) -> dict:
        _, o = self._sout.read()
        n = 2 * _SAMPLE
        return {"solves": int(o[n]), "errors": int(o[n + 1]), "rate_hz": self.rate_hz, "solve_ms_p50": 1e3 * o[n + 2],
                "solve_ms_max": 1e3 * o[n + 3], "longest_gap_ms": 1e3 * o[n + 4], "process": True}
