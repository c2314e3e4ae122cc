"""The plain-float path of backbone_integrals equals the array version (values and partials)."""

import math

import numpy as np

from cbr import CbrError, mode1, mode2
from cbr.model.elliptic import backbone_integrals, backbone_integrals_fast
from cbr.model.params import SubsegmentGeometry, Tube
from cbr.model.subsegment import solve_subsegment

DEG = math.pi / 180.0


def _compare(f, phi, m, alpha, EI, tb):
    A = backbone_integrals(f, phi, m, alpha, EI, turn_base=tb, deriv=True)
    B = backbone_integrals_fast(f, phi, m, alpha, EI, turn_base=tb)
    for name, x, y in zip(("I1", "Ic", "Is", "dI1", "dIc", "dIs"), A, B):
        ok = np.isfinite(x)
        assert np.array_equal(ok, np.isfinite(y)), (name, x, y)
        assert np.allclose(x[ok], y[ok], rtol=1e-9, atol=1e-12 * max(1.0, np.abs(x[ok]).max(initial=0.0))), (name, x, y)


def test_fast_path_equals_array_path_on_solutions_and_perturbations():
    rng = np.random.default_rng(31)
    cases = turning = 0
    for k in range(40):
        tubes = tuple(Tube(rng.uniform(0.6e-3, 1.0e-3), 0.0, rng.uniform(50e9, 70e9)) for _ in range(4))
        g = SubsegmentGeometry(rng.uniform(15e-3, 35e-3), rng.uniform(2e-3, 4e-3), tubes)
        try:
            s = solve_subsegment(rng.uniform(5, 60) * DEG, rng.uniform(0, 360) * DEG, g, mode2(g) if k % 2 else mode1())
        except CbrError:
            continue
        tb = s.m_nm > 0
        turning += int(tb.any())
        for pert in (0.0, 0.02, 0.1):
            f = np.abs(s.f_n * (1 + pert * rng.standard_normal(4)))
            phi = s.phi_rad + pert * rng.standard_normal(4)
            m = s.m_nm * (1 + pert * rng.standard_normal(4))
            _compare(f, phi, m, s.alpha_rad, g.EI, tb)
            cases += 1
    assert cases > 60 and turning > 0


def test_fast_path_special_cases():
    EI = 8.75e-4
    # f = 0 (Eqs. 13-15), both signs of m; impossible turning; unreachable base; all four phi ranges
    f = np.array([0.0, 0.0, 1e-12, 3.0, 3.0, 3.0, 3.0])
    phi = np.array([0.3, -0.2, 0.3, 0.4, 2.6, -0.3, -2.9])
    m = np.array([-0.02, 0.02, 0.01, -0.03, -0.03, -0.03, -0.05])
    _compare(f, phi, m, 0.5, EI, False)
    _compare(f, phi, m, 0.5, EI, True)
