"""Tip-wrench estimation from the actuation forces, through the exact loaded model.

What is measured: the three actuation forces ``tau_i`` (N, > 0 when the actuator
pulls; paper Eq. 34, what load cells in the actuation unit give) and the three
secondary backbone lengths ``L_i = L + q_i`` (m; or the actuation ``q``).
What is estimated: the in-plane tip wrench :class:`cbr.statics.loads.PlanarWrench`,
force ``(f_x, f_y)`` (N) at the primary's tip along the subsegment frame SPS
(``x_s = z_b``, ``y_s = -x_1``, docs/conventions.md) and moment ``m`` (N m) about
``z_s``, for one subsegment (the shipped 7.5 mm robot).

The forward map is :func:`cbr.statics.loads.deflect`: lengths held, wrench given ->
equilibrium (alpha, delta and the 12 backbone loads) -> ``tau = g_x`` of the
secondaries.  The inverse solves the 14 model rows of that deflection and the
three measurement equations together: a Gauss-Newton iteration in the
backbone loads, angles and the free wrench components, each step one
evaluation of the rows with their analytic Jacobian (:func:`cbr.statics._rows.evaluate`).
Eliminating the model rows gives the exact (implicit-function) Jacobian
``d tau / d wrench`` at fixed lengths, so the wrench step is a weighted
least-squares step; warm starts along a trajectory take 2-3 iterations.

Observability (what three forces can and cannot tell)
-----------------------------------------------------
Singular values of ``d tau / d wrench`` (moment scaled by 1/L, N/N), mode-1 lengths under a
small load, alpha 5-70 deg, delta 0-60 deg (the robot's symmetry covers the circle;
bench/bench_estimation.py prints the table):

* **Out of plane** (force along ``z_s``, moments about ``x_s``, ``y_s``): outside the planar
  model; three forces give at most three numbers.
* **Force only** (``m = 0``, a point load at the tip; the default): s1 = 1.9-4.1 (the base
  bending moment), s2 = 0.19-0.43 (mostly the force along the backbones): at 0.01 N load-cell
  noise the weak direction's std is 0.023-0.053 N; observable over the workspace.
* **Three components**: the third singular value is exactly zero where the bending plane
  contains a secondary (delta = 0, 60 deg, ...: the other two are mirror images and carry
  equal forces, so only two forces are independent) and 4e-6 (5 deg) to 4e-2 (70 deg)
  elsewhere: std 0.24 N to 2e3 N at 0.01 N.  The split of the base moment between a tip
  force and a tip moment is not observable; a tip moment passes for a tip force.
* **The axial force and the redundancy**: ``sum tau + g_x,p = f_x`` (force balance), and
  the primary's share is not measured; the inextensible model infers it from the lengths'
  common mode, to micrometres: 1 um of common-mode length error moves the estimate by
  0.08 N at 30 deg (:attr:`WrenchEstimate.length_sensitivity`; ``d tau / d L_common`` is
  0.77 N/um at 5 deg).  At the straight configuration the bending plane is undefined
  (:func:`cbr.statics.loads.deflect` refuses it) and the axial share is undetermined.
* A direction is observable when its noise std ``sigma_tau / s_i`` is at most
  ``max_std_n``; the others are held at the prior (default zero) and listed in
  :attr:`WrenchEstimate.unobservable_directions` (``strict=True``: :class:`ObservabilityError`).
* At exactly zero load the mode-1 primary force is exactly zero, where the Cartesian
  partials of :mod:`cbr.statics.loads` are wrong (up to tens of N/N off at 40 deg, 60 deg;
  central differences agree again under 0.01 N): the iteration still converges (its rows
  are exact), but evaluate sensitivities under a load.

Noise: the covariance is the linearised ``(G^T Sigma^-1 G)^-1`` on the observable
directions (``G = d tau / d wrench``); tests/test_estimation.py checks it by a
seeded Monte Carlo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbr.errors import CbrError, ConvergenceError, ParameterError
from cbr.model.params import SubsegmentGeometry, check_finite
from cbr.model.segment import rotation_bds_from_sps
from cbr.statics._equilibrium import check_lengths
from cbr.statics._folds import retry_on_folds
from cbr.statics._newton import build
from cbr.statics._problem import Problem
from cbr.statics._rows import R_COMP, R_EQ, R_LP, R_LS, R_QD
from cbr.statics.compensation import ActuationModel
from cbr.statics.loads import LoadedSubsegment, PlanarWrench, deflect

__all__ = ["WrenchEstimate", "WrenchEstimator", "ObservabilityError", "EstimationError", "COMPONENTS",
           "tau_of", "tau_sensitivity", "singular_values", "wrench_from_bds", "wrench_to_bds",
           "DEFAULT_SIGMA_TAU_N", "DEFAULT_MAX_STD_N", "PlaneForceFusion"]

#: Wrench components in order: force along x_s, y_s (N), moment about z_s (N m).
COMPONENTS = ("fx", "fy", "m")
#: Nominal load-cell noise of one actuation force (N, one sigma).
DEFAULT_SIGMA_TAU_N = 0.01
#: A wrench direction whose standard deviation (scaled, N) exceeds this is unobservable.
DEFAULT_MAX_STD_N = 0.05
_MAX_ITER = 30
#: A previous estimate whose lengths are within this (m) of the new ones warm-starts the iteration.
_WARM_LENGTH_M = 0.5e-3
#: Converged when the scaled wrench step is below this (N) ...
_STEP_TOL_N = 1e-6
#: Below this scaled model residual (and decreasing fast) an iteration reuses the last Jacobian.
_CHORD_BELOW = 1e-5
#: ... and the scaled model rows below this (3 nm in lengths: 6e-5 N of tau at 30 deg).
_MODEL_TOL = 1e-7
_MODEL_ROWS = R_EQ + (R_QD,) + R_COMP + (R_LP,) + R_LS


class EstimationError(ConvergenceError):
    """The estimator's iteration did not converge; ``wrench`` is the last iterate (not an answer)."""

    def __init__(self, message: str, residual: float, iterations: int, wrench: PlanarWrench,
                 alpha_rad: float | None = None):
        self.wrench = wrench
        super().__init__(message, residual, iterations, alpha_rad)


class ObservabilityError(CbrError):
    """A requested wrench direction is not observable from the three actuation forces.

    ``singular_values`` (scaled, N/N), ``std_n`` (their noise standard deviations, N),
    ``max_std_n`` (the threshold), ``directions`` (rows: unobservable unit vectors in the
    scaled components (f_x, f_y, m / L) of ``components``).
    """

    def __init__(self, components, singular_values, std_n, max_std_n: float, directions):
        self.components = tuple(components)
        self.singular_values = np.asarray(singular_values, float)
        self.std_n = np.asarray(std_n, float)
        self.max_std_n = float(max_std_n)
        self.directions = np.asarray(directions, float)
        super().__init__(
            f"wrench components {self.components}: {len(self.directions)} direction(s) unobservable from three "
            f"actuation forces (noise std {np.array2string(self.std_n, precision=3)} N against a limit of "
            f"{self.max_std_n:g} N; singular values {np.array2string(self.singular_values, precision=3)})")


@dataclass(frozen=True)
class WrenchEstimate:
    """An estimated tip wrench with its conditioning and noise.  SI units; wrench in SPS.

    ``state`` is the loaded equilibrium at the estimate (lengths held at the measured ones):
    its ``delta_rad`` fixes the SPS frame of ``wrench``.
    """

    wrench: PlanarWrench
    components: tuple[str, ...]  #: the components estimated (the others held at the prior)
    state: LoadedSubsegment
    sensitivity: np.ndarray  #: (3, 3) d tau / d (f_x, f_y, m) at fixed lengths, N/N and N/(N m)
    singular_values: np.ndarray  #: (k,) of the noise-free scaled sensitivity of the free components, N/N
    std_scaled_n: np.ndarray  #: (k,) sigma_tau / singular value: noise std along each direction, N
    directions: np.ndarray  #: (k, k) rows: right singular vectors in the scaled free components (m / L)
    observable: np.ndarray  #: (k,) bool, per direction
    covariance: np.ndarray  #: (3, 3) linearised covariance of (f_x, f_y, m) (observable part; fixed: 0)
    residual_n: np.ndarray  #: (3,) measured minus modelled tau at the estimate, N
    chi2: float  #: sum of (residual / sigma)^2: large means a load the planar model cannot explain
    iterations: int
    length_sensitivity: np.ndarray  #: (3, 3) d (f_x, f_y, m) / d L_i of the estimate, N/m and N m/m

    @property
    def std(self) -> np.ndarray:
        """(3,) standard deviations of (f_x, f_y, m) (N, N, N m); inf where unobservable."""
        s = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        for i, name in enumerate(COMPONENTS):
            if name in self.components and not self.component_observable(name):
                s[i] = math.inf
        return s

    @property
    def condition(self) -> float:
        """Largest over smallest singular value of the scaled sensitivity (inf if singular)."""
        sv = self.singular_values
        return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf

    @property
    def unobservable_directions(self) -> np.ndarray:
        """Rows: unit vectors (scaled free components) held at the prior, (d, k)."""
        return self.directions[~self.observable]

    @property
    def fully_observable(self) -> bool:
        return bool(np.all(self.observable))

    def component_observable(self, name: str) -> bool:
        """A free component is observable when it has no share (> 0.1) in an unobservable direction."""
        if name not in self.components:
            return False
        k = self.components.index(name)
        U = self.unobservable_directions
        return bool(U.size == 0 or float(np.abs(U[:, k]).max()) <= 0.1)

    @property
    def force_bds_n(self) -> np.ndarray:
        """(3,) the estimated force in BDS (no component normal to the bending plane)."""
        return wrench_to_bds(self.wrench, self.state.delta_rad)[0]


def tau_of(state: LoadedSubsegment) -> np.ndarray:
    """(3,) actuation forces tau_i = f_i . x_s of one subsegment (Eq. 34), N; > 0: the actuator pulls."""
    return np.array(state.force_sps_n[:3, 0], float)


def wrench_to_bds(wrench: PlanarWrench, delta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(force (3,) N, moment (3,) N m) in BDS of an in-plane wrench given in SPS at bending plane delta."""
    R = rotation_bds_from_sps(delta_rad)
    f = R @ np.array([wrench.force_n[0], wrench.force_n[1], 0.0])
    m = R @ np.array([0.0, 0.0, wrench.moment_nm])
    return f, m


def wrench_from_bds(force_bds_n, delta_rad: float, moment_bds_nm=(0.0, 0.0, 0.0)) -> tuple[PlanarWrench, np.ndarray]:
    """In-plane part of a BDS force (3,) N and moment (3,) N m as a PlanarWrench in SPS at delta.

    Returns (wrench, out_of_plane) with out_of_plane = (f . z_s (N), m . x_s, m . y_s (N m)):
    the part the planar model cannot represent (dropped).
    """
    f = np.asarray(force_bds_n, float)
    m = np.asarray(moment_bds_nm, float)
    if f.shape != (3,) or m.shape != (3,) or not (np.all(np.isfinite(f)) and np.all(np.isfinite(m))):
        raise ParameterError("force_bds_n / moment_bds_nm", (f.tolist(), m.tolist()), "finite 3-vectors in BDS")
    R = rotation_bds_from_sps(delta_rad)
    fs, ms = R.T @ f, R.T @ m
    return PlanarWrench((float(fs[0]), float(fs[1])), float(ms[2])), np.array([fs[2], ms[0], ms[1]])


def _check_vec3(name: str, v, allowed: str) -> np.ndarray:
    a = np.asarray(v, float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ParameterError(name, v, allowed)
    return a


def _model_problem(geom: SubsegmentGeometry, turn, wrench: PlanarWrench, lengths: np.ndarray) -> Problem:
    targets = np.zeros(len(_MODEL_ROWS))
    targets[11:14] = lengths
    return Problem(geom, tuple(turn), wrench, _MODEL_ROWS, tuple(range(14)), targets)


def _linearise(prob, c, Js, Jinv=None):
    """At the current iterate: (X = Js^-1 [c, Jw_s], cs, G = d tau / d w (3, 3)); ``Jinv``: Js^-1 if known."""
    Jw = np.zeros((14, 3))
    Jw[0, 0] = Jw[1, 1] = Jw[2, 2] = 1.0  # rows 0, 1, 2 are f_x - sum g_x, f_y - sum g_y, m - sum m + ...
    rhs = np.column_stack([c, Jw / prob.rs[:, None]])
    X = Jinv @ rhs if Jinv is not None else np.linalg.solve(Js, rhs)
    cs = prob.cs[:3]
    G = -cs[:, None] * X[:3, 1:]
    return X, cs, G


def tau_sensitivity(state: LoadedSubsegment) -> np.ndarray:
    """(3, 3) d tau / d (f_x, f_y, m) of :func:`cbr.statics.loads.deflect` at ``state`` (lengths held).

    Exact (implicit function theorem on the 14 rows with their analytic Jacobian).
    """
    prob = _model_problem(state.geometry, state.turn_base, state.wrench, state.length_m[:3])
    c, Js = prob.residual(state.as_vector())
    if c is None:
        raise ParameterError("state", "outside the model's domain", "a loaded equilibrium of cbr.statics.loads")
    return _linearise(prob, c, Js)[2]


def singular_values(state: LoadedSubsegment, components=COMPONENTS) -> tuple[np.ndarray, np.ndarray]:
    """Singular values (N/N) and right singular vectors (rows) of d tau / d wrench at ``state``,
    the moment scaled by the subsegment length (columns (f_x, f_y, m / L) of ``components``)."""
    free = _free_indices(components)
    s = np.array([1.0, 1.0, state.geometry.length_m])[free]
    G = tau_sensitivity(state)[:, free] * s
    _, sv, Vt = np.linalg.svd(G, full_matrices=False)
    return sv, Vt


def _free_indices(components) -> list[int]:
    comps = tuple(components)
    if not comps or len(set(comps)) != len(comps) or any(c not in COMPONENTS for c in comps):
        raise ParameterError("components", components, "a non-empty subset of ('fx', 'fy', 'm') without repeats")
    return [COMPONENTS.index(c) for c in COMPONENTS if c in comps]


class WrenchEstimator:
    """Online estimator of the in-plane tip wrench of one subsegment from (lengths, tau).

    ``geometry``: the subsegment; ``sigma_tau_n``: load-cell noise (N, scalar or (3,));
    ``components``: the wrench components estimated (default the force, the moment held
    at the prior: a point load at the tip); ``prior``: values of the components not
    estimated and of unobservable directions; ``max_std_n``: observability threshold on
    a direction's noise std (N; moment directions scaled by 1/L); ``strict``: raise
    :class:`ObservabilityError` instead of flagging.  Each call warm-starts from the
    previous estimate (``reset()`` forgets it).
    """

    def __init__(self, geometry: SubsegmentGeometry | None = None, sigma_tau_n=DEFAULT_SIGMA_TAU_N,
                 components=("fx", "fy"), prior: PlanarWrench | None = None, max_std_n: float = DEFAULT_MAX_STD_N,
                 strict: bool = False):
        self.geometry = geometry or SubsegmentGeometry()
        sig = np.broadcast_to(np.asarray(sigma_tau_n, float), (3,)).copy()
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise ParameterError("sigma_tau_n", sigma_tau_n, "finite load-cell noise > 0 N (scalar or 3 values)")
        self.sigma = sig
        self.free = _free_indices(components)
        self.components = tuple(COMPONENTS[i] for i in self.free)
        self.prior = prior or PlanarWrench()
        if not (math.isfinite(max_std_n) and max_std_n > 0):
            raise ParameterError("max_std_n", max_std_n, "a finite threshold > 0 N")
        self.max_std_n = float(max_std_n)
        self.strict = bool(strict)
        self.last: WrenchEstimate | None = None

    def reset(self) -> None:
        self.last = None

    def _start(self, lengths, start):
        if start is None and self.last is not None:
            start = self.last.state
        w0 = np.array([*self.prior.force_n, self.prior.moment_nm])
        if isinstance(start, LoadedSubsegment):
            w0[self.free] = np.array([*start.wrench.force_n, start.wrench.moment_nm])[self.free]
            if np.abs(start.length_m[:3] - lengths).max() > _WARM_LENGTH_M:
                start = None  # far away: start from the unloaded solution for these lengths
        if not isinstance(start, LoadedSubsegment):
            # the unloaded mode-1 bend with these lengths' differential part (loads.deflect's default
            # start, the circular model's angles, is far off at large bends), then the lengths themselves
            bend = ActuationModel(self.geometry, 1.0, tol_rad=1e-8).bend(lengths - self.geometry.length_m)
            start = deflect(lengths, PlanarWrench(), self.geometry, start=bend.solution)
        return start, w0

    def estimate(self, lengths_m, tau_n, start: LoadedSubsegment | None = None) -> WrenchEstimate:
        """The wrench for measured secondary lengths (3,) m and actuation forces (3,) N.

        Raises ParameterError (bad input, straight lengths), EstimationError (no convergence),
        ObservabilityError (``strict`` and a direction unobservable), BucklingError.
        """
        L = check_lengths(lengths_m)
        tau_m = _check_vec3("tau_n", tau_n, "3 finite actuation forces in N")
        st, w = self._start(L, start)
        geom = self.geometry
        prob = _model_problem(geom, st.turn_base, PlanarWrench((w[0], w[1]), w[2]), L)
        u = st.as_vector()
        free = self.free
        scale = np.array([1.0, 1.0, geom.length_m])[free]
        wprior = np.array([*self.prior.force_n, self.prior.moment_nm])[free] / scale
        c, Js = prob.residual(u)
        if c is None:
            raise EstimationError("start outside the model's domain", math.nan, 0, prob.wrench, float(u[12]))
        resid = float(np.abs(c).max())
        resid_prev = math.inf
        Jinv = None
        for it in range(1, _MAX_ITER + 1):
            try:
                if Js is not None:  # a fresh Jacobian (else: a chord iteration reusing the last inverse)
                    Jinv = np.linalg.inv(Js)
                X, cs, G = _linearise(prob, c, None, Jinv)
            except np.linalg.LinAlgError:
                raise EstimationError("singular model Jacobian", resid, it, prob.wrench, float(u[12])) from None
            e0 = tau_m - (u[:3] - cs * X[:3, 0])
            A = G[:, free] * scale / self.sigma[:, None]
            Uo, sv, Vt = np.linalg.svd(A, full_matrices=False)
            obs = (1.0 / np.maximum(sv, 1e-300)) <= self.max_std_n
            ws = w[free] / scale
            b = Uo.T @ (e0 / self.sigma)
            dws = Vt[obs].T @ (b[obs] / sv[obs]) + Vt[~obs].T @ (Vt[~obs] @ (wprior - ws))
            step_n = float(np.abs(dws).max()) if dws.size else 0.0
            if resid < _MODEL_TOL and step_n < _STEP_TOL_N:
                break
            dw = np.zeros(3)
            dw[free] = dws * scale
            du_s = -X[:, 0] - X[:, 1:] @ dw
            chord = resid < _CHORD_BELOW and resid < 0.2 * resid_prev
            resid_prev = resid
            t = 1.0
            for _ in range(20):
                u_new = u.copy()
                u_new += t * du_s * prob.cs
                w_new = w + t * dw
                bc_now = prob.base_curvature
                turn_now = prob.turn_base
                prob.turn_base = prob.predict_turn_base(u_new - u)
                prob.wrench = PlanarWrench((float(w_new[0]), float(w_new[1])), float(w_new[2]))
                if chord:
                    c_new, Js_new = prob.residual(u_new, jacobian=False)
                    if c_new is not None and float(np.abs(c_new).max()) < 0.5 * resid:
                        break
                    chord = False
                c_new, Js_new = prob.residual(u_new)
                if c_new is None:  # a base fold?
                    u_new, c_new, Js_new = retry_on_folds(prob, u, u_new, bc_now)
                if c_new is not None:
                    break
                prob.base_curvature, prob.turn_base = bc_now, turn_now
                t *= 0.5
            else:
                raise EstimationError("no step keeps the backbones real", resid, it, prob.wrench, float(u[12]))
            u, w, c, Js = u_new, w_new, c_new, Js_new
            resid = float(np.abs(c).max())
        else:
            raise EstimationError("wrench estimation did not converge", resid, _MAX_ITER, prob.wrench, float(u[12]))
        state = build(prob, u, it, resid)
        std = 1.0 / np.maximum(sv, 1e-300)
        sv_plain = np.linalg.svd(G[:, free] * scale, compute_uv=False)
        Vo = Vt[obs]
        cov_s = Vo.T @ np.diag(1.0 / sv[obs] ** 2) @ Vo
        cov = np.zeros((3, 3))
        cov[np.ix_(free, free)] = cov_s * np.outer(scale, scale)
        resid_tau = tau_m - u[:3]
        # d w / d L: lengths enter rows 11..13 (targets); dtau_model/dL at fixed w, mapped by the estimator's gain
        Jl = np.zeros((14, 3))
        Jl[11, 0] = Jl[12, 1] = Jl[13, 2] = -1.0
        Xl = Jinv @ (Jl / prob.rs[:, None])
        dtau_dL = -prob.cs[:3, None] * Xl[:3]
        gain = np.zeros((3, 3))
        gain[free] = (Vo.T @ np.diag(1.0 / sv[obs]) @ Uo[:, obs].T / self.sigma[None, :]) * scale[:, None]
        est = WrenchEstimate(
            wrench=prob.wrench, components=self.components, state=state, sensitivity=G,
            singular_values=sv_plain, std_scaled_n=std, directions=Vt, observable=obs,
            covariance=cov, residual_n=resid_tau, chi2=float(np.sum((resid_tau / self.sigma) ** 2)),
            iterations=it, length_sensitivity=-gain @ dtau_dL)
        if self.strict and not est.fully_observable:
            raise ObservabilityError(self.components, est.singular_values, std, self.max_std_n,
                                     est.unobservable_directions)
        self.last = est
        return est


class PlaneForceFusion:
    """The full tip force in BDS from in-plane estimates taken in different bending planes.

    One estimate sees only the force's part in its bending plane (span of ``x_s = z_b`` and ``y_s``,
    module docstring): ``y_k = P_k f`` with ``P_k`` the projector onto plane ``delta_k``.  As the plane
    turns, the estimates of a slowly varying force see different parts of it; exponentially weighted
    least squares over them (time constant ``time_constant_s``) gives ``f`` (3,) N, including the part
    normal to the current plane that the current estimate cannot see.  A direction never seen stays at
    zero (a small ridge, ``prior_weight`` samples' worth), so with one plane only this returns that
    plane's estimate.  Used by the online compensation: the force is carried into the *commanded*
    plane, and stays right while the measured one is stale.  Deterministic; no noise model beyond the
    averaging (about ``1/sqrt(rate * time_constant_s)`` of one estimate's noise)."""

    def __init__(self, time_constant_s: float = 0.3, prior_weight: float = 1e-3):
        t = check_finite("time_constant_s", time_constant_s, "a finite time constant > 0 s")
        if t <= 0.0:
            raise ParameterError("time_constant_s", time_constant_s, "a finite time constant > 0 s")
        w = check_finite("prior_weight", prior_weight, "a finite weight > 0 (samples)")
        if w <= 0.0:
            raise ParameterError("prior_weight", prior_weight, "a finite weight > 0 (samples)")
        self.time_constant_s, self.prior_weight = t, w
        self.reset()

    def reset(self) -> None:
        self._A = np.zeros((3, 3))
        self._b = np.zeros(3)
        self._t: float | None = None
        self.samples = 0

    def update(self, force_in_plane_bds_n, delta_rad: float, t_s: float) -> None:
        """Add one in-plane estimate (3,) N in BDS (``WrenchEstimate.force_bds_n``) of plane ``delta_rad``
        taken at time ``t_s`` (s, monotonic)."""
        y = _check_vec3("force_in_plane_bds_n", force_in_plane_bds_n, "a finite force (3,) N in BDS")
        d, t = check_finite("delta_rad", delta_rad), check_finite("t_s", t_s)
        R = rotation_bds_from_sps(d)
        x, yv = R[:, 0], R[:, 1]
        P = np.outer(x, x) + np.outer(yv, yv)
        g = 1.0 if self._t is None else math.exp(-max(t - self._t, 0.0) / self.time_constant_s)
        self._A = g * self._A + P
        self._b = g * self._b + P @ y
        self._t = t
        self.samples += 1

    def force_bds_n(self) -> np.ndarray:
        """(3,) N: the fused force (zeros before the first estimate)."""
        if self._t is None:
            return np.zeros(3)
        return np.linalg.solve(self._A + self.prior_weight * np.eye(3), self._b)

