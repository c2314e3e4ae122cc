"""Fitting the circular model's calibration (paper Eq. 38) to desired and measured bends.

Pure numpy/scipy: the samples come from anywhere (recordings are read by
:mod:`teleop.recording.samples`, the command is ``cbr calibrate``).  SI inside:
bends in rad; degrees only in names ending ``_deg`` at the edges.

The data
--------
One sample of one segment is a pair of bending angles (``theta = theta_0 -
theta_L >= 0``, rad):

* ``desired``: the bend that the **uncalibrated** circular model (Eq. 36)
  assigns to the segment's commanded own actuation, ``|pinv(J_q36) q_own|``.
  This is the paper's desired value (Fig. 12: the actuation was computed by
  Eq. 36 for it), whatever calibration the controller that made the
  recording used: a calibrated controller only scales the q it sends.
* ``measured``: the bend actually reached (a tracker, pictures in the paper).

The model
---------
Eq. (38), ``theta_L,des = kappa theta_L,meas - theta_Lc``, in bends:
``theta_des = kappa theta_meas - o`` with ``o = (kappa - 1) theta_0 - theta_Lc``.
The measurement carries the noise, so the residual is taken on the
**measured** side (``r = theta_meas - (theta_des + o) / kappa``), not on the
desired side (regressing the exact ``desired`` on the noisy ``measured`` would
bias kappa toward 1 by ``var(noise) / var(theta)``, an errors-in-variables
bias).

Two fits are made:

* **constrained** (the result, :attr:`CalibrationFit.kappa` and
  :attr:`~CalibrationFit.theta_lc_rad`): ``o = 0``, one parameter kappa,
  ``theta_Lc = (kappa - 1) theta_0``.  :class:`cbr.model.circular.Calibration`
  accepts only ``|o| <= 0.005 deg``: a non-zero ``o`` makes Eq. (39) give
  ``q != 0`` at straight, where delta is undefined (a discontinuous
  actuation).  The constraint is physical as well: an unactuated segment
  (q = 0) is straight, so the regression must pass through straight.  Only
  this fit can be written into a robot description.
* **free** (:attr:`CalibrationFit.free`, the paper's two-parameter
  regression): kappa and theta_Lc independently, with the offset ``o`` and its
  confidence interval.  It tests the constraint: when ``o`` differs from 0
  by more than its confidence interval and ``OFFSET_WARN_RAD``,
  :attr:`CalibrationFit.offset_warning` says so (backlash, a dead band or a
  biased tracker; the constrained fit is then a compromise).  Needs a spread
  of bends (``MIN_SPREAD_RAD``), else it is skipped with a reason.

Samples are rejected and counted by reason (``REJECT_REASONS``): non-finite
values, bends outside ``[0, pi]``, and samples whose desired bend is below
``min_bend_rad`` (near straight the magnitude of a noisy measured bend is
biased upward, Rayleigh-like, and its direction is undefined).

Directions: kappa is one number for every bending direction delta, but the robot's error is not
isotropic (the exact model's three-fold anisotropy, about +-1.5 % of the bend at 25 deg for one
30 mm subsegment).  Samples weighted by time then give the directions a recording dwelt in (a hold,
a slow operator, a partial circle) that direction's error.  Given ``direction_rad``, each sample
weighs ``1 / (samples in its sector)`` (``DIRECTION_SECTORS`` equal sectors of delta), so every
sector visited counts the same; :attr:`CalibrationFit.direction_sectors` says how many were visited.

Robust option: ``robust="huber"`` or ``"soft_l1"`` (scipy's
``least_squares`` losses) with ``f_scale`` = 1.4826 x the median absolute
residual of the ordinary fit (a robust noise scale); samples beyond
``f_scale`` are counted as down-weighted.

Confidence intervals: covariance ``s^2 (J^T W J)^-1`` (``W`` the direction weights times the
loss's iteratively-reweighted least-squares weights),
inflated by ``n / n_eff`` with ``n_eff = n (1 - rho) / (1 + rho)`` from the
residuals' lag-1 autocorrelation ``rho`` in sample order (a tracker at 60 Hz
sees the same slow residual, e.g. the exact model's anisotropy, many
times: independent-sample intervals would be too narrow) and by Kish's design effect of the
direction weights, Student-t with
``n_eff - p`` degrees of freedom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import stdtrit  # the Student-t quantile (scipy.stats costs ~1 s to import)

from cbr.errors import CbrError, ParameterError
from cbr.model.circular import THETA_0, Calibration

__all__ = [
    "SegmentSamples",
    "RecordingSamples",
    "CalibrationDataError",
    "CalibrationFit",
    "FreeFit",
    "fit_calibration",
    "REJECT_REASONS",
    "MIN_SAMPLES",
    "MIN_RANGE_RAD",
    "MIN_SPREAD_RAD",
    "DEFAULT_MIN_BEND_RAD",
    "OFFSET_WARN_RAD",
    "ROBUST_LOSSES",
    "DIRECTION_SECTORS",
]

#: Equal sectors of the bending-plane angle delta that weigh the same (10 deg each).
DIRECTION_SECTORS = 36
#: Fewer usable samples than this: no fit.
MIN_SAMPLES = 10
#: The measured bends must span at least this (max - min, rad): otherwise no variation to fit.
MIN_RANGE_RAD = math.radians(2.0)
#: The free two-parameter fit needs this standard deviation of the measured bends (rad).
MIN_SPREAD_RAD = math.radians(1.0)
#: Samples with a desired bend below this are rejected ("near_straight").
DEFAULT_MIN_BEND_RAD = math.radians(2.0)
#: The free fit's |o| beyond its confidence interval and this is reported as a warning (rad).
OFFSET_WARN_RAD = math.radians(0.5)
#: Robust losses of scipy.optimize.least_squares accepted by ``robust``.
ROBUST_LOSSES = ("huber", "soft_l1")
#: Why a sample was not used.
REJECT_REASONS = ("non_finite", "out_of_range", "near_straight")
#: Largest kappa whose constrained theta_Lc = (kappa - 1) 90 deg fits a robot description (theta_lc_deg <= 90).
_KAPPA_MAX_WRITABLE = 2.0


@dataclass
class SegmentSamples:
    """One segment's samples, in time order: bends theta (rad), the bending-plane angle delta of the
    desired bend (rad) and times (s from the first sample)."""

    desired_rad: np.ndarray  # (N,)
    measured_rad: np.ndarray  # (N,)
    t_s: np.ndarray  # (N,)
    direction_rad: np.ndarray  # (N,)


@dataclass
class RecordingSamples:
    """Samples of every segment from one or more recordings of one robot.

    Built by a recording reader (the ``cbr.calibration_readers`` entry points; the pipeline's MCAP
    reader is ``teleop.recording.samples.read_calibration_samples``).
    """

    paths: list[str]
    robot_name: str
    n_segments: int
    source: str  # "tracker" or "plant_state"
    segments: list[SegmentSamples]
    tracker_messages: int
    skipped: dict = field(default_factory=dict)  # reason -> count
    metadata: dict = field(default_factory=dict)  # of the first recording
    duration_s: float = 0.0



class CalibrationDataError(CbrError, ValueError):
    """The samples cannot give a calibration: ``reason`` ("too_few", "degenerate", "bounds"), the
    numbers that decided it (``n_used``, ``range_rad``, ``rejected`` by reason, ``value``)."""

    def __init__(self, message: str, reason: str, n_used: int = 0, rejected: dict | None = None,
                 range_rad: float | None = None, value: float | None = None):
        self.reason, self.n_used, self.range_rad, self.value = reason, n_used, range_rad, value
        self.rejected = dict(rejected or {})
        super().__init__(message)


@dataclass(frozen=True)
class FreeFit:
    """The paper's two-parameter Eq. (38) regression (kappa, theta_Lc independent).

    ``offset_rad`` = o = (kappa - 1) theta_0 - theta_Lc; intervals are (low, high) at the fit's confidence.
    """

    kappa: float
    theta_lc_rad: float
    kappa_ci: tuple[float, float]
    theta_lc_ci_rad: tuple[float, float]
    offset_rad: float
    offset_ci_rad: tuple[float, float]
    residual_rms_rad: float
    covariance: np.ndarray  # (2, 2), parameters (kappa, theta_lc_rad)


@dataclass(frozen=True)
class CalibrationFit:
    """Result of :func:`fit_calibration` (one segment).

    ``kappa``, ``theta_lc_rad``: the constrained fit (o = 0), with intervals ``kappa_ci`` and
    ``theta_lc_ci_rad`` (low, high).  Arrays are over the ``n_used`` samples, in the input order:
    ``desired_rad``, ``measured_rad``, ``residual_rad`` (measured - predicted, rad).
    """

    kappa: float
    theta_lc_rad: float
    kappa_ci: tuple[float, float]
    theta_lc_ci_rad: tuple[float, float]
    kappa_std: float
    residual_rms_rad: float
    residual_max_abs_rad: float
    n_used: int
    n_effective: float
    direction_sectors: tuple[int, int]  # (sectors holding samples, sectors), (0, 0) without directions
    rejected: dict
    n_downweighted: int
    robust: str | None
    confidence: float
    free: FreeFit | None
    free_skipped: str | None
    desired_rad: np.ndarray = field(repr=False)
    measured_rad: np.ndarray = field(repr=False)
    residual_rad: np.ndarray = field(repr=False)

    @property
    def n_rejected(self) -> int:
        return int(sum(self.rejected.values()))

    @property
    def offset_warning(self) -> str | None:
        """A message when the free fit's straight offset o is significantly non-zero, else None."""
        f = self.free
        if f is None:
            return None
        lo, hi = f.offset_ci_rad
        if (lo > 0.0 or hi < 0.0) and abs(f.offset_rad) > OFFSET_WARN_RAD:
            return (f"the free Eq. (38) fit has o = (kappa - 1) 90 deg - theta_Lc = "
                    f"{math.degrees(f.offset_rad):.3f} deg "
                    f"(interval {math.degrees(lo):.3f} .. {math.degrees(hi):.3f} deg), not 0: the data do not pass "
                    f"through straight; the written calibration is constrained to o = 0")
        return None

    def predicted_measured(self, desired_rad) -> np.ndarray:
        """Measured bend predicted by the constrained fit, ``desired / kappa`` (rad, array like the input)."""
        return np.asarray(desired_rad, dtype=float) / self.kappa

    def predicted_band(self, desired_rad) -> np.ndarray:
        """Half-width (rad) of the confidence band of :meth:`predicted_measured` (delta method)."""
        d = np.asarray(desired_rad, dtype=float)
        lo, hi = self.kappa_ci
        return np.abs(d) / (self.kappa * self.kappa) * 0.5 * (hi - lo)

    def calibration(self) -> Calibration:
        """The fit as a :class:`Calibration`; values outside physical bounds raise :class:`CalibrationDataError`.

        Bounds: :class:`Calibration`'s validation (0 < kappa <= 10, o = 0) and a robot description's
        ``theta_lc_deg`` in [-90, 90] deg, i.e. kappa <= 2 for the constrained fit.
        """
        if not (math.isfinite(self.kappa) and 0.0 < self.kappa <= _KAPPA_MAX_WRITABLE):
            raise CalibrationDataError(
                f"fitted kappa = {self.kappa:.6g} is outside the physical range 0 < kappa <= {_KAPPA_MAX_WRITABLE:g} "
                f"(theta_Lc = (kappa - 1) 90 deg = {math.degrees(self.theta_lc_rad):.4g} deg must be within +-90 deg); "
                "refused", "bounds", self.n_used, self.rejected, value=self.kappa)
        try:
            return Calibration(self.kappa, self.theta_lc_rad)
        except ParameterError as exc:
            raise CalibrationDataError(f"fitted calibration refused: {exc}", "bounds", self.n_used, self.rejected,
                                       value=self.kappa) from None


def _t_quantile(confidence: float, dof: float) -> float:
    return float(stdtrit(max(1.0, dof), 0.5 + 0.5 * confidence))


def _effective_n(r: np.ndarray, p: int) -> float:
    """n (1 - rho) / (1 + rho) from the lag-1 autocorrelation of ``r`` (in sample order), within [p + 1, n]."""
    n = r.size
    c = r - r.mean()
    den = float(c @ c)
    rho = float(c[1:] @ c[:-1]) / den if den > 0.0 and n > 2 else 0.0
    rho = min(max(rho, 0.0), 0.999)
    return float(min(n, max(p + 1.0, n * (1.0 - rho) / (1.0 + rho))))


def _kish(w: np.ndarray) -> float:
    """Kish's design effect of weights ``w``: (sum w)^2 / (n sum w^2), in (0, 1]."""
    return float(w.sum() ** 2 / (w.size * (w @ w))) if w.size else 1.0


def _irls_weights(r: np.ndarray, robust: str | None, scale: float) -> np.ndarray:
    if robust is None:
        return np.ones_like(r)
    z = np.abs(r) / scale
    if robust == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.maximum(z, 1e-300))
    return 1.0 / np.sqrt(1.0 + z * z)  # soft_l1: rho(z^2) = 2 (sqrt(1 + z^2) - 1)


def _solve(fun, jac, x0, robust, scale):
    # scipy.optimize costs 0.2-0.8 s to import and nothing else in cbr needs it: only when a fit runs
    from scipy.optimize import least_squares

    res = least_squares(fun, x0, jac=jac, loss=robust or "linear", f_scale=scale, method="trf", x_scale="jac")
    return res.x


def _covariance(J: np.ndarray, r: np.ndarray, w: np.ndarray, n_eff: float) -> np.ndarray:
    n, p = J.shape
    sw = float(w.sum())
    s2 = float(w @ (r * r)) / max(sw - p, 1.0)
    A = J.T @ (J * w[:, None])
    return np.linalg.inv(A) * s2 * (n / n_eff)


def fit_calibration(desired_rad, measured_rad, robust: str | None = None, confidence: float = 0.95,
                    min_bend_rad: float = DEFAULT_MIN_BEND_RAD, direction_rad=None,
                    direction_sectors: int = DIRECTION_SECTORS) -> CalibrationFit:
    """Fit Eq. (38) to one segment's samples (module docstring).

    ``desired_rad``, ``measured_rad``: (N,) bends theta = theta_0 - theta_L in rad (desired: the Eq. 36
    bend of the commanded actuation; measured: the bend reached), in time order (the order matters only
    for the effective sample count).  ``direction_rad``: (N,) bending-plane angle delta of each sample
    (rad) or None; given, samples are weighted so that each of ``direction_sectors`` equal sectors of
    delta weighs the same (module docstring).  ``robust``: None, "huber" or "soft_l1".  Raises
    :class:`CalibrationDataError` (too few usable samples, no variation) or :class:`ParameterError`
    (bad arguments); rejected samples are counted in the result.
    """
    if robust is not None and robust not in ROBUST_LOSSES:
        raise ParameterError("robust", robust, "None, " + " or ".join(ROBUST_LOSSES))
    if not (0.0 < confidence < 1.0):
        raise ParameterError("confidence", confidence, "0 < confidence < 1")
    if not (math.isfinite(min_bend_rad) and 0.0 <= min_bend_rad < 0.5 * math.pi):
        raise ParameterError("min_bend_rad", min_bend_rad, "0 <= min_bend_rad < pi/2")
    d = np.asarray(desired_rad, dtype=float).ravel()
    m = np.asarray(measured_rad, dtype=float).ravel()
    if d.shape != m.shape:
        raise ParameterError("measured_rad", f"{m.size} samples", f"as many samples as desired_rad ({d.size})")
    if direction_rad is not None:
        delta = np.asarray(direction_rad, dtype=float).ravel()
        if delta.shape != d.shape:
            raise ParameterError("direction_rad", f"{delta.size} samples", f"as many samples as desired_rad ({d.size})")
    if not (isinstance(direction_sectors, int) and 1 <= direction_sectors <= 3600):
        raise ParameterError("direction_sectors", direction_sectors, "an integer in [1, 3600]")
    finite = np.isfinite(d) & np.isfinite(m)
    in_range = finite & (d >= 0.0) & (d <= math.pi) & (m >= 0.0) & (m <= math.pi)
    ok = in_range & (d >= min_bend_rad)
    rejected = {"non_finite": int((~finite).sum()), "out_of_range": int((finite & ~in_range).sum()),
                "near_straight": int((in_range & ~ok).sum())}
    d, m = d[ok], m[ok]
    n = int(d.size)
    sectors = 0
    wd = np.ones(n)  # direction weights, mean 1
    if direction_rad is not None and n:
        dl = delta[ok]
        dl = np.where(np.isfinite(dl), dl, 0.0)
        sec = np.floor(np.mod(dl, 2.0 * math.pi) / (2.0 * math.pi) * direction_sectors).astype(int) % direction_sectors
        counts = np.bincount(sec, minlength=direction_sectors)
        sectors = int((counts > 0).sum())
        wd = 1.0 / counts[sec]
        wd *= n / wd.sum()
    if n < MIN_SAMPLES:
        raise CalibrationDataError(
            f"{n} usable samples, at least {MIN_SAMPLES} needed (rejected: "
            + ", ".join(f"{k} {v}" for k, v in rejected.items()) + ")", "too_few", n, rejected)
    span = float(m.max() - m.min())
    if span < MIN_RANGE_RAD and float(m.max()) < MIN_RANGE_RAD:
        raise CalibrationDataError(
            f"degenerate samples: the measured bends span {math.degrees(span):.3g} deg and stay below "
            f"{math.degrees(MIN_RANGE_RAD):g} deg (no variation in angle to fit)", "degenerate", n, rejected,
            range_rad=span)

    # ---- constrained: m = d / kappa; parameter w = 1 / kappa (linear)
    sq = np.sqrt(wd)
    w0 = float((wd * d) @ m) / float((wd * d) @ d)
    r0 = m - d * w0
    scale = max(1.4826 * float(np.median(np.abs(r0 - np.median(r0)))), 1e-9)
    if robust is None:
        w_fit = w0
    else:
        w_fit = float(_solve(lambda x: sq * (m - d * x[0]), lambda x: -(sq * d)[:, None], [w0], robust, scale)[0])
    kappa = 1.0 / w_fit
    r = m - d * w_fit
    J = -d[:, None]
    weights = _irls_weights(sq * r, robust, scale) * wd
    n_eff = max(2.0, _effective_n(r, 1) * _kish(wd))
    cov_w = _covariance(J, r, weights, n_eff)
    tq = _t_quantile(confidence, n_eff - 1.0)
    sw = math.sqrt(float(cov_w[0, 0]))
    k_lo, k_hi = 1.0 / (w_fit + tq * sw), 1.0 / max(w_fit - tq * sw, 1e-12)
    kappa_std = sw / (w_fit * w_fit)  # d kappa / d w = -1 / w^2
    n_down = int((np.abs(r) > scale).sum()) if robust is not None else 0

    # ---- free: m_L = (d_L + tlc) / kappa in theta_L terms, i.e. m = (d + o) / kappa
    free, skipped = None, None
    if float(np.std(m)) < MIN_SPREAD_RAD:
        skipped = (f"the measured bends' spread {math.degrees(float(np.std(m))):.3g} deg is below "
                   f"{math.degrees(MIN_SPREAD_RAD):g} deg: the intercept is not determined")
    else:
        free = _free_fit(d, m, wd, robust, scale, confidence, kappa)
    return CalibrationFit(
        kappa=kappa, theta_lc_rad=(kappa - 1.0) * THETA_0, kappa_ci=(k_lo, k_hi),
        theta_lc_ci_rad=((k_lo - 1.0) * THETA_0, (k_hi - 1.0) * THETA_0), kappa_std=kappa_std,
        residual_rms_rad=float(np.sqrt(np.mean(r * r))), residual_max_abs_rad=float(np.max(np.abs(r))),
        n_used=n, n_effective=n_eff, direction_sectors=(sectors, direction_sectors if direction_rad is not None else 0),
        rejected=rejected, n_downweighted=n_down, robust=robust, confidence=confidence,
        free=free, free_skipped=skipped, desired_rad=d, measured_rad=m, residual_rad=r)


def _free_fit(d: np.ndarray, m: np.ndarray, wd: np.ndarray, robust, scale: float, confidence: float,
              kappa0: float) -> FreeFit:
    """Eq. (38) with kappa and theta_Lc free; residual on the measured side, direction weights ``wd``."""
    dl, ml = THETA_0 - d, THETA_0 - m  # theta_L
    sq = np.sqrt(wd)

    def fun(x):
        return ml - (dl + x[1]) / x[0]

    def jac(x):
        return np.stack([(dl + x[1]) / (x[0] * x[0]), np.full_like(dl, -1.0 / x[0])], axis=1)

    # linear start: ml = a dl + b, kappa = 1 / a, tlc = b kappa
    A = np.stack([dl, np.ones_like(dl)], axis=1)
    (a, b), *_ = np.linalg.lstsq(A * sq[:, None], ml * sq, rcond=None)
    x0 = [1.0 / a, b / a] if a > 0 else [kappa0, (kappa0 - 1.0) * THETA_0]
    x = _solve(lambda x: sq * fun(x), lambda x: sq[:, None] * jac(x), x0, robust, scale)
    r = fun(x)
    J = jac(x)
    w = _irls_weights(sq * r, robust, scale) * wd
    n_eff = max(3.0, _effective_n(r, 2) * _kish(wd))
    cov = _covariance(J, r, w, n_eff)
    tq = _t_quantile(confidence, n_eff - 2.0)
    k, tlc = float(x[0]), float(x[1])
    sk, st = math.sqrt(float(cov[0, 0])), math.sqrt(float(cov[1, 1]))
    g = np.array([THETA_0, -1.0])  # o = (kappa - 1) theta_0 - tlc
    so = math.sqrt(float(g @ cov @ g))
    o = (k - 1.0) * THETA_0 - tlc
    return FreeFit(kappa=k, theta_lc_rad=tlc, kappa_ci=(k - tq * sk, k + tq * sk),
                   theta_lc_ci_rad=(tlc - tq * st, tlc + tq * st), offset_rad=o,
                   offset_ci_rad=(o - tq * so, o + tq * so), residual_rms_rad=float(np.sqrt(np.mean(r * r))),
                   covariance=cov)
