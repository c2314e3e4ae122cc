"""Online wrench estimation and compensation: observability, noise, speed, acceptance.

Prints, for one subsegment (Table 1 geometry, mode-1 unloaded states, the controller's kappa 1.169):
  * singular values of d tau / d wrench across the workspace: force only (m = 0) and all three
    components (moment scaled by 1/L), with the noise std of the weakest direction at 0.01 N;
  * the estimate's noise (linearised) and its sensitivity to a 1 um common-mode length error;
  * medians (and p90) along a trajectory at 100 Hz: estimation, restoration, the whole step
    (wall time and thread CPU time: on a shared machine the CPU time is the cost, wall time what
    the thread sees), and the truth's solve;
  * the truth thread's 1 kHz reading (interpolated between 200 Hz solves) against a solve per tick;
  * a 1 kHz loop's period error alone, with the compensation in a thread, in its own process;
  * the offline acceptance (teleop.nodes.compensator.offline_trial): RMS tip errors with and without
    compensation under 0.5 N, and without load.
Budget: estimation + restoration step median <= 5 ms.

Run:  python bench/bench_estimation.py [--steps N]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

import cbr
from cbr.model.params import SubsegmentGeometry
from cbr.model.subsegment import solve_subsegment
from cbr.statics import _rows, loads
from cbr.statics import estimation as E
from cbr.statics.loads import PlanarWrench
from teleop.nodes import compensator as TC
from teleop.nodes import tip_load as TL

BUDGET_MS = 5.0
KAPPA = 1.169
SIGMA = 0.01


def observability(g) -> None:
    print(f"singular values of d tau / d wrench (N/N; moment / L), mode-1 lengths, f = (0.1, -0.3) N (at zero "
          f"load the mode-1 primary force is exactly 0, where cbr.statics.loads' Cartesian partials are wrong); "
          f"std = {SIGMA} N / s_min")
    print(f"{'alpha':>6}{'delta':>7} | {'force only: s1':>15}{'s2':>7}{'std2 N':>8} | "
          f"{'3 comp: s1':>11}{'s2':>7}{'s3':>9}{'std3 N':>9}")
    for a in (5.0, 15.0, 30.0, 45.0, 60.0, 70.0):
        for d in (0.0, 15.0, 30.0, 45.0, 60.0):
            try:
                s0 = solve_subsegment(math.radians(a), math.radians(d), g, cbr.mode1())
            except cbr.FoldError as exc:
                print(f"{a:>6.0f}{d:>7.0f} | past the mode-1 fold ({math.degrees(exc.alpha_fold_rad):.1f} deg)")
                continue
            st = loads.deflect(s0.length_m[:3], PlanarWrench((0.1, -0.3)), g, start=s0)
            sv2, _ = E.singular_values(st, ("fx", "fy"))
            sv3, _ = E.singular_values(st)
            std3 = SIGMA / sv3[2] if sv3[2] > 0 else math.inf
            print(f"{a:>6.0f}{d:>7.0f} | {sv2[0]:>15.2f}{sv2[1]:>7.3f}{SIGMA / sv2[1]:>8.3f} | "
                  f"{sv3[0]:>11.2f}{sv3[1]:>7.3f}{sv3[2]:>9.1e}{std3:>9.2g}")


def noise(g) -> None:
    s0 = solve_subsegment(math.radians(30), math.radians(15), g, cbr.mode1())
    st = loads.deflect(s0.length_m[:3], PlanarWrench((0.0, -0.5)), g, start=s0)
    for comps in (("fx", "fy"), ("fx", "fy", "m")):
        est = E.WrenchEstimator(g, SIGMA, comps).estimate(st.length_m[:3], E.tau_of(st))
        dw = est.length_sensitivity @ np.full(3, 1e-6)
        std = ", ".join(f"{v:.3g}" for v in est.std)
        print(f"alpha 30 deg, delta 15 deg, f = (0, -0.5) N, components {comps}: std (f_x, f_y, m) = ({std}) "
              f"(N, N, N m) at {SIGMA} N; 1 um common-mode length error -> f error ({dw[0]:.3g}, {dw[1]:.3g}) N")


def _stats(ts) -> str:
    t = np.array(ts) * 1e3
    return f"{np.median(t):7.2f} {np.percentile(t, 90):7.2f}"


def speed(g, steps: int) -> None:
    t = np.arange(steps) / 100.0
    th = np.radians(30.0 + 5.0 * np.sin(2 * math.pi * t))
    de = np.radians(15.0) + np.radians(45.0) * t
    B = np.stack([th * np.cos(de), th * np.sin(de)], axis=1)
    truth = TL.LoadedTruth(g, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), SIGMA, seed=1)
    online = TC.OnlineCompensation(g, KAPPA, "orientation", SIGMA)
    dq = np.zeros(3)
    T = {"truth solve": [], "bend + estimate": [], "restore": [], "step (wall)": [], "step (thread CPU)": []}
    for k, b in enumerate(B):
        q = TC.circular_q(b, g, KAPPA)
        s = truth.solve(q + dq)
        T["truth solve"].append(s.solve_s)
        w0, c0 = time.perf_counter(), time.thread_time()
        # OnlineCompensation.step, timed in two parts: the unloaded bend of the command, the lengths of
        # the applied q from it and the estimate; then the restoration and the command
        prev = online.compensator.prev
        bd = online.actuation.unloaded(q, prev.unloaded.solution if prev is not None else None)
        L = online.actuation.lengths(q + dq, near=bd)
        est = online.estimator.estimate(L, s.tau_measured_n)
        w1 = time.perf_counter()
        res = online.compensator.step(q, est.wrench, est.state.delta_rad, unloaded=bd)
        w2, c2 = time.perf_counter(), time.thread_time()
        dq = res.delta_q_m
        if k >= 3:  # after the cold start
            T["bend + estimate"].append(w1 - w0)
            T["restore"].append(w2 - w1)
            T["step (wall)"].append(w2 - w0)
            T["step (thread CPU)"].append(c2 - c0)
    print(f"along a trajectory at 100 Hz ({steps} steps: 30 +- 5 deg at 1 Hz, plane turning 45 deg/s, 0.5 N), ms:")
    print(f"{'':<22}{'median':>7} {'p90':>7}")
    for name, v in T.items():
        print(f"{name:<22}{_stats(v)}")
    med = 1e3 * float(np.median(T["step (wall)"]))
    st = online.estimator.last.state
    u = st.as_vector()
    c0 = time.thread_time()
    for _ in range(200):
        _rows.evaluate(u, g, st.turn_base, st.wrench, True)
    ev = (time.thread_time() - c0) / 200 * 1e3
    cpu = 1e3 * float(np.median(T["step (thread CPU)"]))
    print(f"one evaluation of the loaded rows with their Jacobian: {ev:.3f} ms CPU; "
          f"the step costs {cpu / ev:.1f} of them")
    print(f"budget {BUDGET_MS:.0f} ms: estimation + restoration median {med:.2f} ms wall, {cpu:.2f} ms CPU "
          f"(ratio {med / BUDGET_MS:.2f} / {cpu / BUDGET_MS:.2f})")


def interpolation(g, rate_hz: float = 200.0, ms: int = 100) -> None:
    """The truth thread's reading at 1 kHz (linear from the previous solve to the latest over one
    solve period, i.e. one period late) against the truth solved at every tick."""
    t = np.arange(ms) / 1000.0
    th = np.radians(30.0 + 5.0 * np.sin(2 * math.pi * t))
    de = np.radians(15.0) + np.radians(45.0) * t
    truth = TL.LoadedTruth(g, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), 0.0)
    direct = [truth.solve(TC.circular_q((a * math.cos(d), a * math.sin(d)), g, KAPPA)) for a, d in zip(th, de)]
    every = int(round(1000.0 / rate_hz))
    ep, er, et, ef, ef_now = [], [], [], [], []
    est = E.WrenchEstimator(g, SIGMA)
    act = TC.OnlineCompensation(g, KAPPA).actuation
    for k in range(2 * every, ms):
        k1 = (k // every) * every  # the latest solve, published at tick k1
        a = (k - k1) / every
        s0, s1 = direct[k1 - every], direct[k1]
        dp = (1 - a) * s0.deflection_m + a * s1.deflection_m
        dr = (1 - a) * s0.deflection_rotvec + a * s1.deflection_rotvec
        tau = (1 - a) * s0.tau_n + a * s1.tau_n
        ep.append(float(np.linalg.norm(dp - direct[k].deflection_m)))
        er.append(float(np.linalg.norm(dr - direct[k].deflection_rotvec)))
        et.append(float(np.abs(tau - direct[k].tau_n).max()))
        f_true = np.array(direct[k].wrench.force_n)
        q_pair = (1 - a) * s0.q_m + a * s1.q_m  # the command these forces belong to
        for q, out in ((q_pair, ef), (direct[k].q_m, ef_now)):
            e = est.estimate(act.lengths(q), tau)
            out.append(float(np.linalg.norm(np.array(e.wrench.force_n) - f_true)))
    d_mag = float(np.mean([np.linalg.norm(s.deflection_m) for s in direct]))
    print(f"truth thread at {rate_hz:.0f} Hz read at 1 kHz (one period late, linear), same trajectory, 0.5 N: "
          f"deflection {1e3 * d_mag:.3f} mm; reading error max {1e6 * max(ep):.2f} um, "
          f"{math.degrees(max(er)):.5f} deg, tau {max(et):.4f} N; force estimated from the reading's forces with "
          f"its own q: error max {max(ef):.4f} N, with the plant's current q: {max(ef_now):.4f} N")


def jitter(g, seconds: float = 3.0) -> None:
    """A 1 kHz loop (sleep to 60 us before the deadline, then spin, as teleop.clock.RateLoop) that
    submits inputs every tick: alone, with the compensation in a thread of the same process, and
    with it in its own process.  Period error |actual - deadline|."""
    import sys
    sys.setswitchinterval(1e-4)
    truth = TL.LoadedTruth(g, KAPPA, TL.ConstantForce((0.5, 0.0, 0.0)), SIGMA, seed=3)
    samples = []
    for k in range(50):  # consistent (q, tau) pairs along the trajectory, replayed in the loop
        a, d = math.radians(30 + 5 * math.sin(0.2 * k)), math.radians(15 + 0.9 * k)
        q = TC.circular_q((a * math.cos(d), a * math.sin(d)), g, KAPPA)
        samples.append((q, truth.solve(q).tau_measured_n))

    def loop(worker):
        period, t0 = 1e-3, time.perf_counter()
        nxt, errs, k = t0 + period, [], 0
        while time.perf_counter() - t0 < seconds:
            dl = nxt - time.perf_counter() - 60e-6
            if dl > 0:
                time.sleep(dl)
            while time.perf_counter() < nxt:
                pass
            errs.append(time.perf_counter() - nxt)
            nxt += period
            k += 1
            if worker is not None:
                q, tau = samples[(k // 20) % len(samples)]
                worker.submit(q, q, tau)
                worker.correction()
        e = np.abs(np.array(errs)) * 1e6
        return f"p50 {np.percentile(e, 50):6.0f} us  p99 {np.percentile(e, 99):6.0f} us  max {e.max():6.0f} us"

    print("1 kHz loop period error (no real-time priority):")
    print(f"  alone                          {loop(None)}")
    ct = TC.CompensatorThread(TC.OnlineCompensation(g, KAPPA), 100.0).start()
    print(f"  compensation thread, same GIL  {loop(ct)}   ({ct.stats.steps} steps)")
    ct.stop()
    cp = TC.CompensatorProcess(g, KAPPA).start()
    time.sleep(2.0)  # the spawned interpreter's imports
    print(f"  compensation process           {loop(cp)}   ({cp.counts()[0]} steps)")
    cp.stop()


def acceptance(g, steps: int) -> None:
    t = np.arange(steps) / 100.0
    th = np.radians(30.0 + 5.0 * np.sin(2 * math.pi * t))
    de = np.radians(15.0) + np.radians(45.0) * t
    B = np.stack([th * np.cos(de), th * np.sin(de)], axis=1)
    print(f"offline acceptance ({steps} steps at 100 Hz, sigma_tau {SIGMA} N), RMS against the unloaded truth:")
    cases = [("0.5 N along +x_b", TL.ConstantForce((0.5, 0.0, 0.0))),
             ("0.5 N along -z_b", TL.ConstantForce((0.0, 0.0, -0.5))),
             ("contact 300 N/m", TL.SpringContact((0.007, 0.0, 0.0), (-1.0, 0.0, 0.0), 300.0)),
             ("no load", TL.NoLoad())]
    for name, load in cases:
        for target in ("orientation", "position"):
            r = TC.offline_trial(B, load, target, g, KAPPA, SIGMA, seed=2)
            print(f"  {name:<17} {target:<12} orientation {math.degrees(r.rms_orientation_uncompensated_rad):.4f} -> "
                  f"{math.degrees(r.rms_orientation_rad):.4f} deg (x{r.orientation_ratio:.1f}); position "
                  f"{1e3 * r.rms_position_uncompensated_m:.4f} -> {1e3 * r.rms_position_m:.4f} mm "
                  f"(x{r.position_ratio:.1f}); force error {r.force_error_rms_n:.3f} N; errors {r.errors or 0}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--skip", default="", help="comma list of parts to skip: observability,noise,speed,"
                    "interpolation,jitter,acceptance")
    args = ap.parse_args()
    skip = set(args.skip.split(",")) if args.skip else set()
    g = SubsegmentGeometry()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    for name, fun in (("observability", lambda: observability(g)), ("noise", lambda: noise(g)),
                      ("speed", lambda: speed(g, args.steps)), ("interpolation", lambda: interpolation(g)),
                      ("jitter", lambda: jitter(g)),
                      ("acceptance", lambda: acceptance(g, args.steps))):
        if name not in skip:
            fun()
            print()


if __name__ == "__main__":
    main()
