"""Online tip-load compensation beside the 1 kHz loop (a thread or a process of its own), and its offline trial.

:class:`OnlineCompensation` is one step: measured (applied q, actuation forces)
-> wrench estimate (:class:`cbr.statics.estimation.WrenchEstimator`, through the
controller's :class:`cbr.statics.compensation.ActuationModel` for the true lengths) ->
shape restoration for the latest uncompensated command (:class:`cbr.statics.compensation.Compensator`)
-> a correction ``delta_q`` (3,) m that the 1 kHz loop adds to its command.

:class:`CompensatorThread` runs it at ``rate_hz`` (default 100 Hz) on the latest
inputs the loop submits (:meth:`CompensatorThread.submit`, a lock around one
assignment) and publishes the latest correction (:meth:`CompensatorThread.correction`:
a tuple of three finite floats, never NaN).  A step that raises a library error
(:class:`cbr.errors.CbrError`) keeps the last correction and counts the error by
type; a correction larger than ``max_correction_m`` is refused the same way.

:func:`offline_trial` measures the compensation without zenoh: a plain loop at the compensation
rate over a trajectory, the commanded bend -> circular q (the slave's calibrated model) -> the truth
under the load (:class:`teleop.nodes.tip_load.LoadedTruth`) -> measured forces with noise ->
estimate -> restore -> corrected q -> truth; tip errors against the unloaded truth
of the same command, with and without compensation.

Wiring (one subsegment; the shipped 7.5 mm robot)
-------------------------------------------------
Plant, with a tip load (:mod:`teleop.nodes.plant`): ``tt = TruthProcess(geometry, kappa_plant, load,
100-200 Hz).start()`` (or ``TruthThread(LoadedTruth(geometry, kappa_plant, load, 0.0), rate).start()``);
per 1 kHz tick after ``TruePlant.step_bds``:
``tt.set_q(q_applied)``, ``r = tt.read()``; if r: ``p, R = r.apply(p, R)`` (the table's
unloaded pose plus the truth's deflection) and publish ``r.tau_n`` plus seeded noise with
``r.q_m`` (the command these forces belong to).  Slave: ``ct = CompensatorProcess(geometry,
kappa_ctrl, target, sigma_tau_n).start()`` (or :class:`CompensatorThread`); per tick
``ct.submit(q_uncompensated, q_of_the_forces, tau_measured)`` and command
``q_uncompensated + ct.correction()`` (then the stroke limits).  ``ct.counts()`` for the
status, ``ct.estimate_force()`` and ``OnlineCompensation.predict_uncompensated``
for the display.  The step computes in Python for about 4-5 ms (half a core at 100 Hz) and a
thread holds the GIL meanwhile: measured (bench/bench_estimation.py), a 1 kHz loop's median
period error goes from about 30 us to 80-160 us with the thread in its process, and stays at
30 us with :class:`CompensatorProcess` (the same submit / correction calls, shared memory).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from cbr.errors import CbrError, ParameterError
from cbr.model.params import SubsegmentGeometry
from cbr.model.segment import rotation_bds_from_sps
from cbr.statics.compensation import (
    COMPENSATION_TARGETS,
    ActuationModel,
    CompensationResult,
    Compensator,
    radial_gain_table,
    rotate_plane,
)
from cbr.statics.estimation import (
    DEFAULT_SIGMA_TAU_N,
    PlaneForceFusion,
    WrenchEstimate,
    WrenchEstimator,
    wrench_from_bds,
)
from cbr.statics.loads import deflect
from teleop.nodes.tip_load import LoadedTruth, PeriodicThread, TipLoad, pose_sps, rotvec_of
from teleop.workers import Pacer, SeqBlock, SpawnedWorker, worker_process_setup

__all__ = ["OnlineCompensation", "CompensatorThread", "CompensatorProcess", "CommandLead", "offline_trial",
           "TrialResult", "circular_q", "COMPENSATOR_RATE_HZ", "MAX_CORRECTION_M", "MAX_LEAD_S"]

COMPENSATOR_RATE_HZ = 100.0
#: The compensator's radial-gain table (cbr.statics.compensation.radial_gain_table) reaches this bend (rad).
GAIN_TABLE_MAX_RAD = math.radians(70.0)
#: The force the restoration uses is fused over the bending planes of this long (s): OnlineCompensation.
FUSE_S = 0.3
#: Corrections beyond this (any secondary, m) are refused (held): a 0.5 N tip load needs about 30-130 um.
MAX_CORRECTION_M = 1.0e-3


def circular_q(b, geometry: SubsegmentGeometry, kappa: float) -> np.ndarray:
    """The slave's command for bending vector b = (theta_x, theta_y) rad: q_i = -kappa (x_i theta_x - y_i theta_y)."""
    r = geometry.pitch_radius_m
    sig = np.array([0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0])
    return -kappa * (r * np.cos(sig) * b[0] - r * np.sin(sig) * b[1])


@dataclass(frozen=True)
class StepOutput:
    """One compensation step: the estimate and the restoration (see their types)."""

    estimate: WrenchEstimate
    result: CompensationResult
    compute_s: float

    @property
    def delta_q_m(self) -> np.ndarray:
        return self.result.delta_q_m


class OnlineCompensation:
    """Estimation + restoration for one subsegment, warm-started step to step.

    ``geometry``, ``kappa`` (the controller's calibration), ``target`` ('orientation' |
    'position'), ``sigma_tau_n`` (load-cell noise, N), ``components`` (estimated wrench
    components; default the tip force, moment zero: a point load).  ``fuse_s``: with a force-only
    estimate, the force carried into the commanded plane is the latest estimate's in-plane part plus,
    normal to that plane, the part of the force fused over the planes of the last ``fuse_s`` seconds
    (:class:`cbr.statics.estimation.PlaneForceFusion`; None: the in-plane part alone).  The estimate cannot see
    that normal part; it matters when the commanded plane has turned away from the estimate's (the
    forces are late).  The in-plane part stays the latest (fusing it too lagged behind a contact force
    that changes along the trajectory: 6x -> 1.7x offline).
    """

    def __init__(self, geometry: SubsegmentGeometry | None = None, kappa: float = 1.0, target: str = "orientation",
                 sigma_tau_n: float = DEFAULT_SIGMA_TAU_N, components=("fx", "fy"), fuse_s: float | None = FUSE_S,
                 radial_gain=None):
        self.geometry = geometry or SubsegmentGeometry()
        self.actuation = ActuationModel(self.geometry, kappa, radial_gain=radial_gain)
        self.estimator = WrenchEstimator(self.geometry, sigma_tau_n, components)
        self.compensator = Compensator(self.actuation, target)
        self.fusion = PlaneForceFusion(fuse_s) if fuse_s is not None and "m" not in components else None
        self._measured_key = None  # the (applied q, forces) of the last estimate
        self._estimate: WrenchEstimate | None = None
        #: Estimates made (a step whose measurements repeat the last ones reuses its estimate).
        self.estimates = 0

    def step(self, q_cmd_m, q_applied_m, tau_measured_n, t_s: float | None = None) -> StepOutput:
        """Correction for the uncompensated command ``q_cmd_m`` (3,) m from the applied command
        ``q_applied_m`` (3,) m and the measured forces (3,) N, measured at ``t_s`` (s, monotonic;
        default now).  Raises CbrError subclasses."""
        t0 = time.perf_counter()
        prev = self.compensator.prev
        bd = self.actuation.unloaded(q_cmd_m, prev.unloaded.solution if prev is not None else None)
        key = (tuple(float(v) for v in q_applied_m), tuple(float(v) for v in tau_measured_n))
        fresh = key != self._measured_key or self._estimate is None
        if fresh:  # new measurements (repeated ones, from a stalled plant, give the same estimate: skip it)
            lengths = self.actuation.lengths(q_applied_m, near=bd)
            self._estimate = self.estimator.estimate(lengths, tau_measured_n)
            self._measured_key = key
            self.estimates += 1
        est = self._estimate
        if self.fusion is None:
            res = self.compensator.step(q_cmd_m, est.wrench, est.state.delta_rad, unloaded=bd)
        else:
            f_est = est.force_bds_n
            if fresh:
                self.fusion.update(f_est, est.state.delta_rad, time.monotonic() if t_s is None else t_s)
            # the latest estimate's in-plane part, completed by the fused part normal to its plane
            n = rotation_bds_from_sps(est.state.delta_rad)[:, 2]
            w, _ = wrench_from_bds(f_est + n * float(n @ self.fusion.force_bds_n()), bd.delta_rad)
            res = self.compensator.step(q_cmd_m, w, unloaded=bd)
        return StepOutput(est, res, time.perf_counter() - t0)

    def predict_deflection(self, q_cmd_m, estimate: WrenchEstimate) -> np.ndarray:
        """(3,) m in BDS: the tip's displacement under ``estimate``'s wrench with the uncompensated command,
        from the unloaded tip of that command (what compensation removes; the viewer adds it to the drawn
        tip).  Raises CbrError subclasses."""
        bd, st = self._predict(q_cmd_m, estimate)
        return pose_sps(st)[0] - pose_sps(bd.solution)[0]

    def predict_uncompensated(self, q_cmd_m, estimate: WrenchEstimate):
        """(position (3,) m, rotation (3, 3)) in BDS the tip would have under ``estimate``'s wrench with
        the uncompensated command (for display: the deflection the compensation removes).  One
        deflection, a few ms: call it at display rate.  Raises CbrError subclasses."""
        return pose_sps(self._predict(q_cmd_m, estimate)[1])

    def _predict(self, q_cmd_m, estimate: WrenchEstimate):
        bd = self.actuation.unloaded(q_cmd_m)
        w = rotate_plane(estimate.wrench, estimate.state.delta_rad, bd.delta_rad)
        return bd, deflect(bd.lengths_m, w, self.geometry, start=estimate.state)

    def reset(self) -> None:
        self.estimator.reset()
        self.compensator.reset()
        self._measured_key, self._estimate = None, None
        if self.fusion is not None:
            self.fusion.reset()


@dataclass
class CompensatorStats:
    steps: int = 0
    errors: dict = field(default_factory=dict)
    refused: int = 0
    compute_s: list = field(default_factory=list)

    def as_dict(self) -> dict:
        t = np.array(self.compute_s) if self.compute_s else np.array([math.nan])
        return {"steps": self.steps, "errors": dict(self.errors), "refused": self.refused,
                "compute_ms_p50": float(np.median(t) * 1e3), "compute_ms_p99": float(np.percentile(t, 99) * 1e3)}


class CompensatorThread(PeriodicThread):
    """The compensation at ``rate_hz`` in a thread; latest-value exchange with the 1 kHz loop.

    The loop calls ``submit(q_cmd, q_applied, tau_measured)`` (uncompensated command, the
    plant's applied q, the measured forces) and adds ``correction()`` to its command.
    """

    def __init__(self, online: OnlineCompensation, rate_hz: float = COMPENSATOR_RATE_HZ,
                 max_correction_m: float = MAX_CORRECTION_M):
        r = float(rate_hz)
        if not (math.isfinite(r) and 1.0 <= r <= 1000.0):
            raise ParameterError("rate_hz", rate_hz, "a rate in [1, 1000] Hz")
        self.online, self.period_s = online, 1.0 / r
        self.thread_name = "compensator"
        self.max_correction_m = float(max_correction_m)
        self._lock = threading.Lock()
        self._inputs: tuple | None = None
        self._seq_in = 0
        self._seq_done = 0
        self._correction: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._estimate: WrenchEstimate | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = CompensatorStats()

    def submit(self, q_cmd_m, q_applied_m, tau_measured_n) -> None:
        """Latest inputs (three 3-sequences: m, m, N); cheap, from the 1 kHz loop."""
        inputs = (tuple(float(v) for v in q_cmd_m), tuple(float(v) for v in q_applied_m),
                  tuple(float(v) for v in tau_measured_n))
        with self._lock:
            self._inputs = inputs
            self._seq_in += 1

    def correction(self) -> tuple[float, float, float]:
        """The latest correction delta_q (3,) m: finite floats, (0, 0, 0) before the first step."""
        return self._correction

    def estimate(self) -> WrenchEstimate | None:
        """The latest wrench estimate (for display: ``force_bds_n``, ``std``)."""
        return self._estimate

    def step(self) -> bool:
        """One compensation on the latest inputs (what the thread does each period); True if it
        produced a new correction.  Errors are counted and the last correction held."""
        with self._lock:
            inputs, seq = self._inputs, self._seq_in
        if inputs is None or seq == self._seq_done:
            return False
        self._seq_done = seq
        q_cmd, q_app, tau = (np.array(v) for v in inputs)
        try:
            out = self.online.step(q_cmd, q_app, tau)
        except CbrError as exc:
            name = type(exc).__name__
            self.stats.errors[name] = self.stats.errors.get(name, 0) + 1
            return False
        dq = out.delta_q_m
        if not np.all(np.isfinite(dq)) or float(np.abs(dq).max()) > self.max_correction_m:
            self.stats.refused += 1
            return False
        self.stats.steps += 1
        self.stats.compute_s.append(out.compute_s)
        self._estimate = out.estimate
        self._correction = (float(dq[0]), float(dq[1]), float(dq[2]))  # one reference assignment: atomic
        return True


_IN, _OUT = 9, 20  # q_cmd, q_applied, tau | delta_q, force_bds, std of f_x f_y, time, steps, errors, refused,
#                   compute p50 (ms), wall per step p50 (ms), the q_cmd of delta_q, predicted deflection
#: Every this many steps the worker also predicts the uncompensated deflection (for the viewer; an unloaded
#: and a loaded solve, 2.3 ms alone: 2 Hz at the default rate; at 10 Hz a loaded session's compensator
#: managed about half its steps: 284-366 against 553 in 10 s).
PREDICT_EVERY_STEPS = 50


def _worker(inputs, outputs, stop, geometry, kappa, target, sigma, components, rate_hz, max_corr, gain) -> None:
    worker_process_setup()
    if gain == "exact":  # computed here, off the slave's start-up (~0.5 s)
        gain = radial_gain_table(geometry, GAIN_TABLE_MAX_RAD)
    online = OnlineCompensation(geometry, kappa, target, sigma, components, radial_gain=gain)
    ct = CompensatorThread(online, rate_hz, max_corr)
    sin, sout = SeqBlock(inputs), SeqBlock(outputs)
    last = 0.0
    walls: list[float] = []
    pred = [0.0, 0.0, 0.0]
    pacer = Pacer(rate_hz)
    while not stop.value:
        seq, vals = sin.read()
        if seq != last and seq > 0:
            last = seq
            ct.submit(vals[0:3], vals[3:6], vals[6:9])
            t0 = time.perf_counter()
            ok = ct.step()
            walls.append(time.perf_counter() - t0)
            del walls[:-200]
            wall_ms = 1e3 * float(np.median(walls))
            comp_ms = 1e3 * float(np.median(ct.stats.compute_s[-200:])) if ct.stats.compute_s else math.nan
            if ok:
                e = ct.estimate()
                std = e.std[:2]
                f = e.force_bds_n
                if ct.stats.steps % PREDICT_EVERY_STEPS == 1:
                    try:
                        pred = [float(v) for v in online.predict_deflection(np.array(vals[0:3]), e)]
                    except CbrError:
                        pass  # keep the last prediction: it is for display only
                sout.write([*ct.correction(), *f, float(std[0]), float(std[1]), time.monotonic(), float(ct.stats.steps),
                            float(sum(ct.stats.errors.values())), float(ct.stats.refused), comp_ms, wall_ms,
                            *vals[0:3], *pred])
            else:
                _, o = sout.read()
                o[9], o[10] = float(ct.stats.steps), float(sum(ct.stats.errors.values()))
                o[11] = float(ct.stats.refused)
                o[12], o[13] = comp_ms, wall_ms
                sout.write(o)
        pacer.wait()


#: CommandLead predicts the command at most this far ahead (s).
MAX_LEAD_S = 0.1
#: Weight of one lag sample in CommandLead's running mean (one a tick: a time constant of ~0.5 s at 1 kHz).
_LEAD_WEIGHT = 0.002


class CommandLead:
    """The command a correction will be applied to: the compensator works on the command predicted
    ``lead_s`` ahead, ``lead_s`` the mean lag, over the ticks, from submitting a command to applying the
    correction computed for it (about 40 ms on a loaded 2-core machine, where the corrections applied
    matched the ideal ones of 40 ms before best).  The prediction is linear in the command's rate between
    submissions; without a rate (the first one, after a pause) it is the command itself.

    ``predict(q_m, t_s)`` -> the command to submit (3,) m; ``applied(q_for_m, t_s)``, each tick, with the
    command the correction being applied was computed for (as the compensator returns it)."""

    def __init__(self, max_lead_s: float = MAX_LEAD_S):
        self.max_lead_s = float(max_lead_s)
        self.lead_s = 0.0
        self._prev: tuple[float, tuple[float, ...]] | None = None  # (t, q) of the last submission
        self._sent: dict[tuple[float, ...], float] = {}  # submitted command -> submission time

    def predict(self, q_m, t_s: float) -> tuple[float, ...]:
        q = tuple(float(v) for v in q_m)
        out = q
        if self._prev is not None:
            dt = t_s - self._prev[0]
            if 0.0 < dt <= self.max_lead_s:
                k = self.lead_s / dt
                out = tuple(a + k * (a - b) for a, b in zip(q, self._prev[1]))
        self._prev = (t_s, q)
        self._sent[out] = t_s
        if len(self._sent) > 64:
            self._sent.pop(next(iter(self._sent)))
        return out

    def applied(self, q_for_m, t_s: float) -> None:
        t0 = self._sent.get(tuple(float(v) for v in q_for_m))
        if t0 is None:
            return
        lag = min(max(t_s - t0, 0.0), self.max_lead_s)
        self.lead_s += _LEAD_WEIGHT * (lag - self.lead_s)


class CompensatorProcess(SpawnedWorker):
    """:class:`CompensatorThread`'s work in its own process (no GIL shared with the 1 kHz loop).

    Same exchange: ``submit(q_cmd, q_applied, tau)`` and ``correction()`` (finite, held on errors),
    through shared memory with a seqlock (no lock on the loop's side); ``estimate_force()`` gives
    the latest (force in BDS (3,) N, std of f_x, f_y (2,) N) and ``counts()`` (steps, errors,
    refused).  The process is spawned (a fresh interpreter: about a second to start).  It runs at normal
    priority on every CPU: tried at SCHED_FIFO on the loop's CPU, it took that CPU's idle time from the
    plant's loaded truth, whose samples then stalled for up to 0.8 s (stale forces for the estimator).
    ``radial_gain``: the actuation model's table (:class:`cbr.statics.compensation.ActuationModel`); ``"exact"``
    (default) has the worker compute the exact model's (:func:`cbr.statics.compensation.radial_gain_table` up to
    ``GAIN_TABLE_MAX_RAD``, ~0.5 s, off the slave's start-up); None: no gain.
    """

    def __init__(self, geometry: SubsegmentGeometry | None = None, kappa: float = 1.0, target: str = "orientation",
                 sigma_tau_n: float = DEFAULT_SIGMA_TAU_N, components=("fx", "fy"),
                 rate_hz: float = COMPENSATOR_RATE_HZ, max_correction_m: float = MAX_CORRECTION_M, radial_gain="exact"):
        if target not in COMPENSATION_TARGETS:
            raise ParameterError("target", target, " | ".join(COMPENSATION_TARGETS))
        super().__init__(_worker, "compensator", _IN, _OUT,
                         (geometry or SubsegmentGeometry(), float(kappa), target, float(sigma_tau_n), tuple(components),
                          float(rate_hz), float(max_correction_m), radial_gain))

    def submit(self, q_cmd_m, q_applied_m, tau_measured_n) -> None:
        vals = [float(v) for v in (*q_cmd_m, *q_applied_m, *tau_measured_n)]
        if len(vals) != _IN:
            raise ParameterError("inputs", len(vals), "3 + 3 + 3 values (m, m, N)")
        self._sin.write(vals)

    def correction(self) -> tuple[float, float, float]:
        _, o = self._sout.read()
        return (o[0], o[1], o[2])

    def correction_for(self) -> tuple[tuple[float, float, float], float, tuple[float, float, float]]:
        """(correction (3,) m, its age s (inf before the first), the uncompensated command (3,) m it was
        computed for), from one consistent read."""
        _, o = self._sout.read()
        age = time.monotonic() - o[8] if o[8] > 0.0 else math.inf
        return (o[0], o[1], o[2]), age, (o[14], o[15], o[16])

    def predicted_deflection(self) -> tuple[float, float, float]:
        """The latest predicted uncompensated deflection (3,) m in BDS (zeros before the first)."""
        _, o = self._sout.read()
        return (o[17], o[18], o[19])

    def estimate_force(self) -> tuple[tuple[float, float, float], tuple[float, float]]:
        _, o = self._sout.read()
        return (o[3], o[4], o[5]), (o[6], o[7])

    def counts(self) -> tuple[int, int, int]:
        _, o = self._sout.read()
        return int(o[9]), int(o[10]), int(o[11])

    def step_ms(self) -> tuple[float, float]:
        """Median (compute, wall) time of the latest 200 steps, ms (wall includes waiting for a CPU)."""
        _, o = self._sout.read()
        return o[12], o[13]


@dataclass(frozen=True)
class TrialResult:
    """Offline acceptance over a trajectory: RMS tip errors against the unloaded truth of each command."""

    rms_orientation_rad: float  #: with compensation
    rms_position_m: float
    rms_orientation_uncompensated_rad: float
    rms_position_uncompensated_m: float
    force_error_rms_n: float  #: RMS |estimated - true in-plane force|
    compute_ms_p50: float  #: estimation + restoration step
    steps: int
    errors: dict

    @property
    def orientation_ratio(self) -> float:
        return self.rms_orientation_uncompensated_rad / max(self.rms_orientation_rad, 1e-300)

    @property
    def position_ratio(self) -> float:
        return self.rms_position_uncompensated_m / max(self.rms_position_m, 1e-300)


def offline_trial(bends, load: TipLoad, target: str = "orientation", geometry: SubsegmentGeometry | None = None,
                  kappa: float = 1.169, sigma_tau_n: float = DEFAULT_SIGMA_TAU_N, seed: int = 0,
                  settle_steps: int = 3) -> TrialResult:
    """Simulate the compensation loop over ``bends`` ((N, 2) bending vectors rad, one per 1/100 s step).

    Per step k: q_cmd = circular_q(b_k) (the slave's model, calibration ``kappa``, equal to
    the plant's); applied q = q_cmd + delta_q(k-1); the truth under ``load`` gives the measured
    forces (seeded noise ``sigma_tau_n``); the compensation step gives delta_q(k), applied from
    step k+1.  The uncompensated run applies q_cmd itself.  Errors: rotation angle and
    position distance of the loaded truth from the unloaded truth of q_cmd; the first
    ``settle_steps`` (the correction starts at zero) are not counted.
    """
    if target not in COMPENSATION_TARGETS:
        raise ParameterError("target", target, " | ".join(COMPENSATION_TARGETS))
    B = np.asarray(bends, float)
    if B.ndim != 2 or B.shape[1] != 2 or len(B) <= settle_steps or not np.all(np.isfinite(B)):
        raise ParameterError("bends", B.shape, f"(N, 2) finite bending vectors, N > {settle_steps}")
    g = geometry or SubsegmentGeometry()
    truth_c = LoadedTruth(g, kappa, load, sigma_tau_n, seed)
    truth_u = LoadedTruth(g, kappa, load, 0.0, seed)
    online = OnlineCompensation(g, kappa, target, max(sigma_tau_n, 1e-4))
    dq = np.zeros(3)
    eo, ep, euo, eup, ef, times = [], [], [], [], [], []
    errors: dict = {}
    for k, b in enumerate(B):
        q_cmd = circular_q(b, g, kappa)
        tc = truth_c.solve(q_cmd + dq)
        tu = truth_u.solve(q_cmd)
        ref_p, ref_R = tu.unloaded_position_m, tu.unloaded_rotation
        if k >= settle_steps:
            eo.append(float(np.linalg.norm(rotvec_of(tc.rotation @ ref_R.T))))
            ep.append(float(np.linalg.norm(tc.position_m - ref_p)))
            euo.append(float(np.linalg.norm(rotvec_of(tu.rotation @ ref_R.T))))
            eup.append(float(np.linalg.norm(tu.position_m - ref_p)))
        try:
            out = online.step(q_cmd, q_cmd + dq, tc.tau_measured_n, t_s=k / 100.0)
        except CbrError as exc:
            errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
            continue
        dq = out.delta_q_m.copy()
        times.append(out.compute_s)
        f_true = wrench_from_bds(tc.force_bds_n, out.estimate.state.delta_rad)[0].force_n
        ef.append(float(np.hypot(*(np.array(out.estimate.wrench.force_n) - np.array(f_true)))))
    rms = lambda v: float(math.sqrt(np.mean(np.square(v)))) if v else math.nan  # noqa: E731
    return TrialResult(rms(eo), rms(ep), rms(euo), rms(eup), rms(ef),
                       float(np.median(times) * 1e3) if times else math.nan, len(B), errors)
