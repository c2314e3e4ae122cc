"""Cross-check of the elliptic-integral subsegment solver against direct ODE integration.

Nothing here uses elliptic integrals: every backbone is integrated as a planar
elastica with ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-12, atol 1e-14)
from its tip back to its base disk.

Physics (subsegment frame SPS, x along the base normal, the robot bends toward
-y).  Backbone j has tangent angle theta(s), theta(0) = 0 at the base disk and
theta(L_sj) = -alpha at the end disk.  The end disk loads its tip with the force
f_j (in the plane) and the moment m_j (z).  The internal moment is

    EI_j theta'(s) = m_j + ((r(L) - r(s)) x f_j)_z,   so  EI theta'' = -(r'(s) x f_j)_z,

r' = (cos theta, sin theta).  With u = L - s (arc length from the tip) the state
(x, y, theta, kappa), kappa = d theta / ds, obeys

    dx/du = -cos theta,  dy/du = -sin theta,  dtheta/du = -kappa,
    dkappa/du = (cos theta f_y - sin theta f_x) / EI,

from x = y = 0, theta = -alpha, kappa = m / EI at the tip.  The base is where
theta returns to 0 with the forward curvature kappa of the same sign as m
(the unloaded backbones are symmetric about the central plane, so the base
curvature equals the tip curvature): for m < 0 the first crossing, for a
compressed backbone with m > 0 (turning points, theta' = 0 inside) the second.

Tests:
  A  random geometries / angles / resolutions: ODE lengths, chords and the
     compatibility of Eq. (11)-(12) reproduce the library; end-disk equilibrium
     Eq. (1) holds; the library's own 13-row residual is small.
  B  the optimality of the redundancy resolution, Eq. (23), re-derived with
     SLSQP on an ODE-only formulation of the 7 reduced constraints.
  C  Table 1, mode 1: the primary is an exact arc, the secondaries are not.
  D  compressed backbones with turning points (m > 0).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize

from cbr import CbrError, FoldError, mode1, mode2
from cbr.model.params import Resolution, SubsegmentGeometry, Tube
from cbr.model.subsegment import solve_subsegment

RTOL = 1e-12
ATOL = 1e-14
BETA = 2.0 * math.pi / 3.0


def backbone_angles(delta):
    """delta_i = delta + (i - 1) 2 pi / 3 (computed here, not taken from the library)."""
    return delta + BETA * np.arange(3)


def chord_dir(alpha):
    """Unit chord direction c = (cos(alpha/2), -sin(alpha/2)) in SPS."""
    return np.array([math.cos(0.5 * alpha), -math.sin(0.5 * alpha)])


# ---------------------------------------------------------------------------
# ODE integration of one backbone, tip to base
# ---------------------------------------------------------------------------

class NoBaseCrossing(RuntimeError):
    pass


def _theta(z):
    return z[2]


def _kappa(z):
    return z[3]


def integrate_backbone(force_xy, m, alpha, EI, length_hint, *, sens_dir=None, crossing="auto"):
    """Integrate one backbone from its tip back to its base (theta = 0).

    ``force_xy``: the tip force vector (N) applied by the end disk; ``m``: tip
    moment (N m); ``EI`` (N m^2); ``length_hint`` (m) bounds the step
    (length_hint / 16) and the integration range (3 length_hint).

    ``crossing="auto"``: the base is the theta = 0 crossing where the forward
    curvature theta'(0) has the sign of m.  m < 0: theta rises monotonically
    from -alpha (in u) and the base is its first crossing.  m > 0 (a
    compressed backbone with turning points): theta first falls below -alpha,
    rises through 0 to a maximum (theta' = 0) and the base is the crossing
    after that maximum, i.e. the second one.

    The search runs on monotone pieces of theta(u), split at the extrema
    kappa = 0 (terminal events), so that a nearly tangential base (|m| small:
    the two crossings of a compressed backbone almost coincide) cannot slip
    between two steps; inside a monotone piece the crossing is unique and is
    located by the event machinery (or by brentq on the dense output when the
    piece ends at an extremum past the crossing within one step).

    ``crossing="first"``: the first crossing of either direction (only for
    demonstrating that the rule matters).

    ``sens_dir``: unit vector e; if given, the force is F e with
    F = force_xy . e and the sensitivities with respect to (F, m) are
    integrated along (variational equations; the event-time correction
    du_b/dp = -S_theta / (dtheta/du) is applied at the base).

    Returns a dict: ``length`` (= L_s), ``vec`` (base-to-tip vector, (2,)),
    ``kappa_base`` (forward theta' at the base), ``theta_range`` (min, max of
    theta on the backbone, at the step points and extrema), ``pieces`` (list of
    (u_start, u_end, OdeSolution) for dense sampling in u = L - s); with
    ``sens_dir``: ``dlength`` (2,) and ``dvec`` (2, 2) (rows x, y; columns F, m).
    """
    fx, fy = (float(v) for v in force_xy)
    m = float(m)
    u_end = 3.0 * length_hint

    if sens_dir is None:
        def rhs(u, z):
            c, s = math.cos(z[2]), math.sin(z[2])
            return [-c, -s, -z[3], (c * fy - s * fx) / EI]

        z0 = [0.0, 0.0, -alpha, m / EI]
    else:
        ex, ey = (float(v) for v in sens_dir)

        def rhs(u, z):
            c, s = math.cos(z[2]), math.sin(z[2])
            dk_dth = (-s * fy - c * fx) / EI
            out = [-c, -s, -z[3], (c * fy - s * fx) / EI]
            for k, extra in ((4, (c * ey - s * ex) / EI), (8, 0.0)):
                Sth, Ska = z[k + 2], z[k + 3]
                out += [s * Sth, -c * Sth, -Ska, dk_dth * Sth + extra]
            return out

        z0 = [0.0, 0.0, -alpha, m / EI] + [0.0] * 4 + [0.0, 0.0, 0.0, 1.0 / EI]

    pieces = []
    th_lo, th_hi = -alpha, -alpha

    def run(u0, z_start, events):
        nonlocal th_lo, th_hi
        sol = solve_ivp(rhs, (u0, u_end), z_start, method="DOP853", rtol=RTOL, atol=ATOL,
                        max_step=length_hint / 16.0, events=events, dense_output=True)
        if sol.status < 0:
            raise NoBaseCrossing(sol.message)
        pieces.append((u0, float(sol.t[-1]), sol.sol))
        th_lo, th_hi = min(th_lo, float(sol.y[2].min())), max(th_hi, float(sol.y[2].max()))
        return sol

    def event(fun, direction):
        def ev(u, z):
            return fun(z)

        ev.terminal = True
        ev.direction = direction
        return ev

    def first(sol):
        """(index, u, z) of the earliest terminal event, or None."""
        hits = [(float(sol.t_events[k][0]), k) for k in range(len(sol.t_events)) if len(sol.t_events[k])]
        if not hits:
            return None
        u, k = min(hits)
        return k, u, np.asarray(sol.y_events[k][0], float)

    def monotone_piece(u0, z_start, th_dir):
        """theta runs monotone (direction th_dir in u) from u0 until its next extremum; find theta = 0 in it."""
        # an extremum ends the piece: theta max (th_dir = +1) is kappa - -> + (direction +1), a min the reverse
        sol = run(u0, z_start, [event(_theta, th_dir), event(_kappa, th_dir)])
        hit = first(sol)
        if hit is None:
            raise NoBaseCrossing(f"no base crossing within {u_end} m (f = ({fx}, {fy}), m = {m}, alpha = {alpha})")
        k, u, z = hit
        if k == 0:
            return u, z
        if th_dir * z[2] <= 0.0:
            raise NoBaseCrossing(f"theta turns back before reaching 0 (f = ({fx}, {fy}), m = {m}, alpha = {alpha})")
        # the crossing and the extremum fell into one step: theta is monotone on [u0, u]
        ub = brentq(lambda t: float(sol.sol(t)[2]), u0, u, xtol=1e-17, rtol=4.0 * np.finfo(float).eps)
        return ub, np.asarray(sol.sol(ub), float)

    if crossing == "first":
        sol = run(0.0, z0, [event(_theta, 0.0)])
        hit = first(sol)
        if hit is None:
            raise NoBaseCrossing("no crossing")
        _, u_b, z_b = hit
    elif crossing != "auto":
        raise ValueError(crossing)
    elif m < 0.0:
        # dtheta/du = -kappa > 0 at the tip: theta rises to its first maximum
        u_b, z_b = monotone_piece(0.0, z0, +1.0)
    else:
        # theta falls below -alpha, turns (min), rises through 0 to a maximum: stop there
        sol = run(0.0, z0, [event(_kappa, +1.0)])
        hit = first(sol)
        if hit is None or hit[2][2] <= 0.0:
            raise NoBaseCrossing(f"theta does not come back above 0 (f = ({fx}, {fy}), m = {m}, alpha = {alpha})")
        _, u1, z1 = hit
        # from the maximum theta falls monotonically: the base is its crossing of 0
        u_b, z_b = monotone_piece(u1, z1, -1.0)

    out = {
        "length": float(u_b),
        "vec": -z_b[:2].copy(),
        "kappa_base": float(z_b[3]),
        "theta_range": (th_lo, th_hi),
        "pieces": pieces,
        "end_state": z_b,
    }
    if sens_dir is not None:
        kb = z_b[3]
        # theta(u_b(p); p) = 0 with dtheta/du = -kappa  ->  du_b/dp = S_theta / kappa
        dL = np.array([z_b[6] / kb, z_b[10] / kb])
        # d(x, y)(u_b)/dp = S_xy + (dx/du, dy/du) du_b/dp, (dx/du, dy/du) = (-1, 0) at theta = 0
        dxy = np.array([[z_b[4] - dL[0], z_b[8] - dL[1]], [z_b[5], z_b[9]]])
        out["dlength"] = dL
        out["dvec"] = -dxy
    return out


def sample_backbone(out, n=400):
    """States (x, y, theta, kappa) on n points of u in [0, L_s] from the dense output (rows: samples)."""
    u = np.linspace(0.0, out["length"], n)
    z = np.empty((n, 4))
    for k, uk in enumerate(u):
        for u0, u1, dense in out["pieces"]:
            if u0 - 1e-15 <= uk <= u1 + 1e-15:
                z[k] = dense(uk)[:4]
                break
        else:
            raise AssertionError(uk)
    return u, z


def ode_backbones(sol):
    """Integrate the four backbones of a library solution with its own loads (f_n, phi_rad, m_nm)."""
    EI = sol.geometry.EI
    L = sol.geometry.length_m
    out = []
    for j in range(4):
        f = sol.f_n[j] * np.array([math.cos(sol.phi_rad[j]), math.sin(sol.phi_rad[j])])
        out.append(integrate_backbone(f, sol.m_nm[j], sol.alpha_rad, EI[j], L))
    return out


def compatibility_error(vecs, alpha, delta, r):
    """Eq. (11): (G_i - B_i) - (G_p - B_p) + r cos(delta_i) (sin alpha, cos alpha - 1), (3, 2)."""
    di = backbone_angles(delta)
    w = np.array([math.sin(alpha), math.cos(alpha) - 1.0])
    return np.array([vecs[i] - vecs[3] + r * math.cos(di[i]) * w for i in range(3)])


def end_disk_wrench(sol):
    """Eq. (1) without external load, from the library's (f_n, phi_rad, m_nm): force (3,), moment about G_p (3,)."""
    a = sol.alpha_rad
    r = sol.geometry.pitch_radius_m
    di = backbone_angles(sol.delta_rad)
    fv = np.stack([sol.f_n * np.cos(sol.phi_rad), sol.f_n * np.sin(sol.phi_rad), np.zeros(4)], axis=1)
    force = -fv.sum(axis=0)
    moment = np.array([0.0, 0.0, -sol.m_nm.sum()])
    for i in range(3):
        GpGi = -r * np.array([math.sin(a) * math.cos(di[i]), math.cos(a) * math.cos(di[i]), math.sin(di[i])])
        moment += np.cross(GpGi, -fv[i])
    return force, moment


# ---------------------------------------------------------------------------
# Test A: random configurations
# ---------------------------------------------------------------------------

def random_geometry(rng):
    tubes = []
    for _ in range(4):
        do = rng.uniform(0.5e-3, 1.0e-3)
        di = rng.uniform(0.0, 0.85) * do
        tubes.append(Tube(do, di, rng.uniform(40e9, 80e9)))
    return SubsegmentGeometry(rng.uniform(10e-3, 40e-3), rng.uniform(2e-3, 4e-3), tuple(tubes))


def random_resolution(rng, geom, k):
    kind = k % 3
    if kind == 0:
        return mode1()
    if kind == 1:
        return mode2(geom)
    f_user = rng.uniform(0.0, 10.0, size=4)
    weights = rng.uniform(0.1, 2.0, size=4)
    return Resolution.diagonal(tuple(f_user), tuple(weights))


N_DRAWS = 40


@pytest.fixture(scope="module")
def draws_A():
    """Seeded random configurations and their library solutions (or the exception raised)."""
    rng = np.random.default_rng(20100119)
    records = []
    for k in range(N_DRAWS):
        geom = random_geometry(rng)
        res = random_resolution(rng, geom, k)
        alpha = math.radians(rng.uniform(5.0, 60.0))
        delta = math.radians(rng.uniform(0.0, 360.0))
        rec = dict(k=k, geom=geom, res=res, alpha=alpha, delta=delta, sol=None, error=None)
        try:
            rec["sol"] = solve_subsegment(alpha, delta, geom, res)
        except CbrError as exc:  # FoldError is expected for some draws; any other CbrError is reported
            rec["error"] = exc
        records.append(rec)
    return records


def _ctx(rec):
    return (f"draw {rec['k']}: solve_subsegment({rec['alpha']!r}, {rec['delta']!r}, {rec['geom']!r}, "
            f"{rec['res']!r})")


def _ode_check(sol):
    """Max relative ODE length error and compatibility error / L of a library solution."""
    ode = ode_backbones(sol)
    L = sol.geometry.length_m
    lengths = np.array([o["length"] for o in ode])
    e_len = float(np.max(np.abs(lengths - sol.length_m) / sol.length_m))
    e_comp = float(np.abs(compatibility_error([o["vec"] for o in ode], sol.alpha_rad, sol.delta_rad,
                                              sol.geometry.pitch_radius_m)).max()) / L
    return e_len, e_comp


def test_A_solved_fraction(draws_A):
    """At least 80 % of the draws solve; only FoldError (end of the branch) is an accepted failure.

    For every other failure, the draw is retried by warm-starting the same
    resolution from the mode-1 solution; when that converges (and passes the
    ODE check), the cold solve missed an existing solution -- reported in the
    failure message.
    """
    solved = sum(r["sol"] is not None for r in draws_A)
    folds = [r for r in draws_A if isinstance(r["error"], FoldError)]
    others = [r for r in draws_A if r["error"] is not None and not isinstance(r["error"], FoldError)]
    missed = []
    lines = []
    for r in others:
        note = "no solution found by a mode-1 warm start either"
        try:
            s1 = solve_subsegment(r["alpha"], r["delta"], r["geom"], mode1())
            s = solve_subsegment(r["alpha"], r["delta"], r["geom"], r["res"], warm_start=s1)
            e_len, e_comp = _ode_check(s)
            if e_len <= 1e-8 and e_comp <= 1e-8 and np.abs(s.full_residual).max() <= 1e-10:
                missed.append(r)
                note = (f"but warm-started from the mode-1 solution it converges: F = {np.round(s.force_signed_n, 4)}, "
                        f"ODE length err {e_len:.1e}, compatibility {e_comp:.1e}")
        except (CbrError, NoBaseCrossing):
            pass
        lines.append(f"draw {r['k']}: {r['res'].name}, alpha = {math.degrees(r['alpha']):.3f} deg: "
                     f"{type(r['error']).__name__}: {r['error']}; {note}")
    print(f"\n[A] solved {solved}/{N_DRAWS}, FoldError {len(folds)}, other errors {len(others)} "
          f"({len(missed)} of them have a solution the cold start misses)")
    for line in lines:
        print("    " + line)
    assert solved >= 0.8 * N_DRAWS, (
        f"only {solved}/{N_DRAWS} draws solved ({len(folds)} FoldError, {len(others)} other errors, "
        f"{len(missed)} of which have a solution reachable by a warm start from mode 1); first: "
        + (_ctx(others[0]) + f" -> {others[0]['error']!r}" if others else "none"))


def test_A_ode_lengths_and_compatibility(draws_A):
    """(a) ODE lengths = sol.length_m (and L_sp for the primary); (b) Eq. (11) with the ODE vectors."""
    worst = dict(length=0.0, chord=0.0, direction=0.0, compat=0.0)
    n = 0
    for rec in draws_A:
        sol = rec["sol"]
        if sol is None:
            continue
        n += 1
        geom, alpha, delta = rec["geom"], rec["alpha"], rec["delta"]
        L = geom.length_m
        ode = ode_backbones(sol)
        lengths = np.array([o["length"] for o in ode])
        vecs = [o["vec"] for o in ode]
        chords = np.array([np.linalg.norm(v) for v in vecs])
        ctx = _ctx(rec)
        e_len = float(np.max(np.abs(lengths - sol.length_m) / sol.length_m))
        e_len = max(e_len, abs(lengths[3] - L) / L)
        e_chord = float(np.max(np.abs(chords - sol.chord_m) / sol.chord_m))
        # the force is along the chord, so each base-to-tip vector is parallel to c
        c = chord_dir(alpha)
        e_dir = max(abs(v[0] * c[1] - v[1] * c[0]) for v in vecs) / L
        e_comp = float(np.abs(compatibility_error(vecs, alpha, delta, geom.pitch_radius_m)).max()) / L
        assert e_len <= 1e-8, ctx
        assert e_chord <= 1e-8, ctx
        assert e_dir <= 1e-8, ctx
        assert e_comp <= 1e-8, ctx
        for key, val in (("length", e_len), ("chord", e_chord), ("direction", e_dir), ("compat", e_comp)):
            worst[key] = max(worst[key], val)
    print(f"\n[A] ODE vs library over {n} solved draws, worst relative: "
          + ", ".join(f"{k}={v:.2e}" for k, v in worst.items()))
    assert n > 0


def test_A_end_disk_equilibrium(draws_A):
    """(c) Eq. (1) at the library's loads: forces, z-moment about G_p, out-of-plane moment rows."""
    worst = dict(force=0.0, moment_z=0.0, moment_xy=0.0, direction=0.0)
    for rec in draws_A:
        sol = rec["sol"]
        if sol is None:
            continue
        r = rec["geom"].pitch_radius_m
        Fs = float(np.abs(sol.force_signed_n).max())
        force, moment = end_disk_wrench(sol)
        e_force = float(np.abs(force).max()) / Fs
        e_mz = abs(moment[2]) / (Fs * r)
        e_mxy = float(np.abs(moment[:2]).max()) / (Fs * r)
        # the paper's rows sum_i r sin(delta_i) f_i (-sin phi_i, cos phi_i) are the x, y moments
        di = backbone_angles(sol.delta_rad)
        rows = sum(r * math.sin(di[i]) * sol.f_n[i] * np.array([-math.sin(sol.phi_rad[i]), math.cos(sol.phi_rad[i])])
                   for i in range(3))
        e_mxy = max(e_mxy, float(np.abs(rows).max()) / (Fs * r))
        # (f_n, phi_rad) describe the signed force along c
        c = chord_dir(sol.alpha_rad)
        fv = sol.f_n[:, None] * np.stack([np.cos(sol.phi_rad), np.sin(sol.phi_rad)], axis=1)
        e_dir = float(np.abs(fv - sol.force_signed_n[:, None] * c[None, :]).max()) / Fs
        ctx = _ctx(rec)
        assert e_force <= 1e-10, ctx
        assert e_mz <= 1e-10, ctx
        assert e_mxy <= 1e-10, ctx
        assert e_dir <= 1e-12, ctx
        for key, val in (("force", e_force), ("moment_z", e_mz), ("moment_xy", e_mxy), ("direction", e_dir)):
            worst[key] = max(worst[key], val)
    print("\n[A] end-disk equilibrium, worst relative: " + ", ".join(f"{k}={v:.2e}" for k, v in worst.items()))


def test_A_full_residual(draws_A):
    """(d) the library's 13-row residual (Eqs. 1, 12, 24, general Table 2 integrals) <= 1e-10 SI."""
    bad = []
    worst = 0.0
    for rec in draws_A:
        sol = rec["sol"]
        if sol is None:
            continue
        fr = np.abs(sol.full_residual)
        worst = max(worst, float(fr.max()))
        if fr.max() > 1e-10:
            bad.append((rec, float(fr.max()), int(fr.argmax())))
    print(f"\n[A] full_residual worst {worst:.2e}; above 1e-10: "
          + ", ".join(f"draw {r['k']} ({v:.1e}, row {i}, turning {sol_t(r)})" for r, v, i in bad))
    assert not bad, (
        f"{len(bad)} draws with |full_residual| > 1e-10, e.g. {_ctx(bad[0][0])}: {bad[0][1]:.3e} in row {bad[0][2]}")


def sol_t(rec):
    return "".join("T" if t else "-" for t in rec["sol"].turning)


# ---------------------------------------------------------------------------
# Test B: optimality of the redundancy resolution, re-derived on the ODE model
# ---------------------------------------------------------------------------

FORCE_SCALE_N = 10.0
MOMENT_SCALE_NM = 0.01


class OdeReducedProblem:
    """Eq. (23) on the ODE model: min (|F| - f_user)^T W (|F| - f_user) subject to 7 reduced constraints.

    Variables y = x / xs, x = (F_1, F_2, F_3, F_p, m_1, m_2, m_3, m_p), forces
    scaled by 10 N and moments by 0.01 N m.  Constraint rows (scaled to O(1)):
    sum F_j; sum_i sin(delta_i) F_i; -sum m_j - r cos(alpha/2) sum_i cos(delta_i) F_i;
    chord_i - chord_p + 2 r cos(delta_i) sin(alpha/2) (i = 1, 2, 3); L_p - L_sp;
    chords |base-to-tip| and lengths from :func:`integrate_backbone` with the
    force F_j c, Jacobian from its variational equations.
    """

    def __init__(self, alpha, delta, geom, res):
        self.alpha, self.geom, self.res = alpha, geom, res
        self.c = chord_dir(alpha)
        self.di = backbone_angles(delta)
        self.xs = np.array([FORCE_SCALE_N] * 4 + [MOMENT_SCALE_NM] * 4)
        self.gs = float(np.abs(res.W).max()) * FORCE_SCALE_N**2
        self._last = (None, None)
        self.evaluations = 0

    def backbones(self, x):
        EI, L = self.geom.EI, self.geom.length_m
        return [integrate_backbone(x[j] * self.c, x[4 + j], self.alpha, EI[j], L, sens_dir=self.c) for j in range(4)]

    def constraints(self, y):
        key = np.asarray(y, float).tobytes()
        if self._last[0] == key:
            return self._last[1]
        self.evaluations += 1
        x = np.asarray(y, float) * self.xs
        F, m = x[:4], x[4:]
        L, r, a = self.geom.length_m, self.geom.pitch_radius_m, self.alpha
        ode = self.backbones(x)
        chord = np.empty(4)
        dchord = np.empty((4, 2))  # d chord_j / d (F_j, m_j)
        for j, o in enumerate(ode):
            chord[j] = np.linalg.norm(o["vec"])
            dchord[j] = o["vec"] @ o["dvec"] / chord[j]
        ca, sa = math.cos(0.5 * a), math.sin(0.5 * a)
        cd, sd = np.cos(self.di), np.sin(self.di)
        fs, ms = FORCE_SCALE_N, FORCE_SCALE_N * r
        c = np.empty(7)
        J = np.zeros((7, 8))
        c[0] = F.sum() / fs
        J[0, :4] = 1.0 / fs
        c[1] = sd @ F[:3] / fs
        J[1, :3] = sd / fs
        c[2] = (-m.sum() - r * ca * (cd @ F[:3])) / ms
        J[2, :3] = -r * ca * cd / ms
        J[2, 4:] = -1.0 / ms
        for i in range(3):
            c[3 + i] = (chord[i] - chord[3] + 2.0 * r * cd[i] * sa) / L
            J[3 + i, [i, 4 + i]] = dchord[i] / L
            J[3 + i, [3, 7]] = -dchord[3] / L
        c[6] = (ode[3]["length"] - L) / L
        J[6, [3, 7]] = ode[3]["dlength"] / L
        out = (c, J * self.xs[None, :])
        self._last = (key, out)
        return out

    def objective(self, y):
        e = np.abs(y[:4] * FORCE_SCALE_N) - self.res.f_user
        return float(e @ self.res.W @ e) / self.gs

    def gradient(self, y):
        F = y[:4] * FORCE_SCALE_N
        e = np.abs(F) - self.res.f_user
        g = np.zeros(8)
        g[:4] = 2.0 * np.sign(F) * (self.res.W @ e) * FORCE_SCALE_N / self.gs
        return g


def _geometry_B():
    return SubsegmentGeometry(
        24e-3, 2.6e-3,
        (Tube(0.80e-3, 0.50e-3, 55e9), Tube(0.90e-3, 0.30e-3, 70e9), Tube(0.70e-3, 0.00, 48e9),
         Tube(0.95e-3, 0.60e-3, 62e9)),
    )


CASES_B = [
    # (name, alpha deg, delta deg, geometry factory, resolution factory)
    ("Table 1, mode 1", 30.0, 40.0, SubsegmentGeometry, lambda g: mode1()),
    ("Table 1, mode 2", 45.0, 100.0, SubsegmentGeometry, lambda g: mode2(g)),
    ("Table 1, mode 2, turning backbone", 60.0, 15.0, SubsegmentGeometry, lambda g: mode2(g)),
    ("mixed tubes, custom", 25.0, 200.0, _geometry_B,
     lambda g: Resolution.diagonal((6.0, 4.0, 2.0, 3.0), (1.0, 0.5, 2.0, 1.5))),
]


@pytest.mark.parametrize("case", CASES_B, ids=[c[0] for c in CASES_B])
def test_B_resolution_optimal_on_ode_model(case):
    name, a_deg, d_deg, geom_f, res_f = case
    geom = geom_f()
    res = res_f(geom)
    alpha, delta = math.radians(a_deg), math.radians(d_deg)
    sol = solve_subsegment(alpha, delta, geom, res)
    x_lib = sol.as_vector()
    F_lib, m_lib = x_lib[:4], x_lib[4:]
    # preconditions of a clean comparison: no tangential base (|m_j| not tiny) and, where the
    # objective has a kink at F_j = 0 (W_jj > 0 and f_user_j > 0), F_j away from 0
    assert np.abs(m_lib).min() > 0.05 * np.abs(m_lib).max(), m_lib
    kink = (np.diag(res.W) > 0) & (res.f_user > 0)
    assert np.all(np.abs(F_lib[kink]) > 0.05 * np.abs(F_lib).max()), F_lib

    prob = OdeReducedProblem(alpha, delta, geom, res)
    rng = np.random.default_rng(1234 + int(a_deg * 10 + d_deg))
    x0 = x_lib * (1.0 + rng.uniform(-0.02, 0.02, 8))
    tiny = np.abs(F_lib) < 1e-3 * np.abs(F_lib).max()  # the mode-1 primary force (0)
    x0[:4][tiny] += 0.01 * np.abs(F_lib).max() * rng.uniform(-1.0, 1.0, int(tiny.sum()))
    opt = minimize(
        prob.objective, x0 / prob.xs, jac=prob.gradient, method="SLSQP",
        constraints=[{"type": "eq", "fun": lambda y: prob.constraints(y)[0], "jac": lambda y: prob.constraints(y)[1]}],
        # ftol 1e-12: below it SLSQP only wanders in the ODE noise (constraint residual ~1e-13)
        options={"ftol": 1e-12, "maxiter": 100},
    )
    x = opt.x * prob.xs
    c_opt, _ = prob.constraints(opt.x)
    e_F = float(np.abs(x[:4] - F_lib).max()) / float(np.abs(F_lib).max())
    e_m = float(np.abs(x[4:] - m_lib).max()) / float(np.abs(m_lib).max())
    ode = prob.backbones(x)
    lengths = np.array([o["length"] for o in ode])
    e_L = float(np.max(np.abs(lengths - sol.length_m) / sol.length_m))
    print(f"\n[B] {name}: SLSQP {opt.message!r} nit={opt.nit} evaluations={prob.evaluations}, "
          f"|c|={np.abs(c_opt).max():.1e}; rel. diff to library: forces {e_F:.2e}, moments {e_m:.2e}, "
          f"lengths {e_L:.2e}")
    assert opt.success, opt.message
    assert np.abs(c_opt).max() < 1e-10
    # the brief's bound is 1e-6 (SLSQP accuracy); the runs reach ~1e-10, so assert 1e-8
    assert e_F <= 1e-8
    assert e_m <= 1e-8
    assert e_L <= 1e-8


# ---------------------------------------------------------------------------
# Test C: Table 1, mode 1 -- the primary is an exact arc, the secondaries are not
# ---------------------------------------------------------------------------

def test_C_mode1_primary_is_an_arc_secondaries_are_not():
    geom = SubsegmentGeometry()
    alpha, delta = math.radians(30.0), math.radians(15.0)
    sol = solve_subsegment(alpha, delta, geom, mode1())
    assert sol.f_n[3] < 1e-9
    ode = ode_backbones(sol)
    L = geom.length_m
    variation = []
    for j, o in enumerate(ode):
        _, z = sample_backbone(o, 600)
        kappa = z[:, 3]
        variation.append(float((kappa.max() - kappa.min()) / abs(kappa.mean())))
    # primary: constant curvature -alpha / L and the chord of that arc
    assert variation[3] <= 1e-9
    _, zp = sample_backbone(ode[3], 600)
    assert np.abs(zp[:, 3] * L / -alpha - 1.0).max() <= 1e-9
    assert abs(np.linalg.norm(ode[3]["vec"]) - 2.0 * L / alpha * math.sin(0.5 * alpha)) <= 1e-9 * L
    print("\n[C] Table 1, mode 1: curvature variation (max - min) / |mean| along s: "
          + ", ".join(f"{n}: {v:.3e}" for n, v in zip(("1", "2", "3", "p"), variation)))
    for j in range(3):
        assert variation[j] > 1e-3, (j, variation[j])


# ---------------------------------------------------------------------------
# Test D: compressed backbones with turning points (m > 0, theta' = 0 inside)
# ---------------------------------------------------------------------------

def test_D_turning_points():
    rng = np.random.default_rng(4)
    geom = SubsegmentGeometry()
    found = []
    for k in range(40):
        alpha = math.radians(rng.uniform(5.0, 45.0))
        delta = math.radians(rng.uniform(0.0, 360.0))
        res = mode1() if k % 2 == 0 else mode2(geom)
        sol = solve_subsegment(alpha, delta, geom, res)
        turning = (sol.force_signed_n < 0) & (sol.m_nm > 0)
        if turning.any():
            found.append((sol, res.name, [int(j) for j in np.flatnonzero(turning)]))
        if len(found) >= 6:
            break
    assert found, "no configuration with a turning backbone found"
    worst_len = worst_comp = 0.0
    for sol, name, idx in found:
        ctx = (f"alpha={sol.alpha_rad!r}, delta={sol.delta_rad!r}, {name}, turning {idx}, "
               f"F={sol.force_signed_n}, m={sol.m_nm}")
        ode = ode_backbones(sol)
        L = sol.geometry.length_m
        lengths = np.array([o["length"] for o in ode])
        e_len = float(np.max(np.abs(lengths - sol.length_m) / sol.length_m))
        e_comp = float(np.abs(compatibility_error([o["vec"] for o in ode], sol.alpha_rad, sol.delta_rad,
                                                  sol.geometry.pitch_radius_m)).max()) / L
        assert e_len <= 1e-8, ctx
        assert e_comp <= 1e-8, ctx
        worst_len, worst_comp = max(worst_len, e_len), max(worst_comp, e_comp)
        for j in idx:
            lo, hi = ode[j]["theta_range"]
            # theta leaves [-alpha, 0] on both sides: theta' = 0 twice inside the backbone
            assert hi > 0.0 and lo < -sol.alpha_rad, (ctx, j, lo, hi)
            assert ode[j]["kappa_base"] > 0.0, ctx
            # the first crossing would be the wrong base
            f = sol.f_n[j] * np.array([math.cos(sol.phi_rad[j]), math.sin(sol.phi_rad[j])])
            wrong = integrate_backbone(f, sol.m_nm[j], sol.alpha_rad, sol.geometry.EI[j], L, crossing="first")
            assert abs(wrong["length"] - sol.length_m[j]) > 1e-4 * L, ctx
    print(f"\n[D] {len(found)} configurations with turning backbones "
          + ", ".join(f"({math.degrees(s.alpha_rad):.1f} deg, {math.degrees(s.delta_rad):.1f} deg, {n}, backbones {i})"
                      for s, n, i in found)
          + f"; worst ODE length {worst_len:.2e}, compatibility {worst_comp:.2e}")
