"""Command line: ``cbr deflect`` and ``cbr restore`` (paper Sec. 5, Table 5).

Registered by :func:`cbr.cli.build_parser` through :func:`add_load_commands`.
Millimetres, degrees at this edge; SI inside.  Library errors: one line on
stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
from scipy.integrate import solve_ivp

from cbr.cli.common import EXIT_USAGE, add_model_options, attempt, build_segment, check_cli_angles, floats
from cbr.errors import ParameterError
from cbr.model.segment import SegmentSolution, rotation_bds_from_sps, solve_segment
from cbr.model.subsegment import solve_subsegment
from cbr.statics.loads import PlanarWrench, deflect, restore
from cbr.statics.segment_loads import deflect_segment, restore_segment, unloaded_tip_base_m

__all__ = ["add_load_commands"]

_NAMES = ("1", "2", "3", "p")


def add_load_commands(sub) -> None:
    """Add the ``deflect`` and ``restore`` subcommands to the subparsers ``sub`` of ``cbr``."""
    d = sub.add_parser("deflect", help="deflection under a tip wrench, lengths held (Table 5, 2nd column)")
    add_model_options(d)
    _add_load_options(d)
    d.add_argument("--lengths-mm", default=None, metavar="L1,L2,L3",
                   help="secondary backbone lengths, mm "
                        "(default: the unloaded solution at --alpha-deg, --delta-deg, --mode)")
    d.set_defaults(func=_cmd_deflect)
    r = sub.add_parser("restore", help="lengths restoring the unloaded tip orientation or position (Table 5)")
    add_model_options(r)
    _add_load_options(r)
    r.add_argument("--target", choices=("orientation", "position", "position-exact"), default="orientation",
                   help="orientation: Eq. 40; position: Eq. 41 as the paper solves it (T_py, alpha shot); "
                        "position-exact: both tip coordinates (default orientation)")
    r.set_defaults(func=_cmd_restore)


def _add_load_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("external wrench at the end disk (in the bending plane)")
    g.add_argument("--force-n", default="0,0", metavar="FX,FY",
                   help="force at the primary's tip, N, components along x_s, y_s (default 0,0; Table 5: 0,-0.5)")
    g.add_argument("--moment-nm", type=float, default=0.0, help="moment about z_s, N m (default 0)")
    g.add_argument("--wrench-frame", choices=("base", "subsegment"), default="base",
                   help="subsegment: SPS of the distal subsegment (Table 5); base: the proximal SPS, fixed in the "
                        "BDS (x_s = z_b, y_s = -x_1); the same frame for one subsegment")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="draw unloaded, deflected and restored shapes")


def _setup(args):
    check_cli_angles(args)
    geom, res = build_segment(args)
    f = floats(args.force_n, "--force-n", (2,))
    wrench = PlanarWrench((f[0], f[1]), args.moment_nm)
    if geom.n > 1 and getattr(args, "target", None) == "position":
        raise ParameterError("--target", "position", "orientation or position-exact for --subsegments > 1")
    if geom.n > 1 and args.plot:
        raise ParameterError("--plot", args.plot, "one subsegment only (--subsegments 1)")
    return geom, res, wrench


def _segment_state(sol) -> dict:
    """JSON/table fields of a SegmentSolution or LoadedSegment: distal subsegment's loads, totals, tip."""
    subs = sol.subsegments
    d = subs[0]
    L = sol.backbone_lengths_m
    if isinstance(sol, SegmentSolution):
        tip_b = unloaded_tip_base_m(sol)
    else:
        tip_b = sol.tip_position_base_m
    return {
        "alpha_rad": [float(s.alpha_rad) for s in subs],
        "delta_rad": float(sol.delta_rad),
        "tip_m": np.asarray(sol.tip_position_m).tolist(),
        "tip_sps_m": [float(tip_b[0]), float(tip_b[1])],
        "L_s_m": [float(v) for v in L],
        "q_m": [float(v - L[3]) for v in L[:3]],
        "f_N": [float(v) for v in d.f_n],
        "phi_rad": [float(v) for v in d.phi_rad],
        "m_Nm": [float(v) for v in d.m_nm],
        "subsegments": [{"t": t + 1, "alpha_rad": float(s.alpha_rad), "f_N": [float(v) for v in s.f_n],
                         "phi_rad": [float(v) for v in s.phi_rad], "m_Nm": [float(v) for v in s.m_nm],
                         "L_s_m": [float(v) for v in s.length_m]} for t, s in enumerate(subs)],
    }


def _state(sol) -> dict:
    # SubsegmentSolution (unloaded) and LoadedSubsegment share these fields
    f, phi, m, L = sol.f_n, sol.phi_rad, sol.m_nm, sol.length_m
    tip = sol.tip_position_sps_m
    R = rotation_bds_from_sps(sol.delta_rad)
    return {
        "alpha_rad": [float(sol.alpha_rad)],
        "delta_rad": float(sol.delta_rad),
        "tip_m": (R @ np.asarray(tip)).tolist(),
        "tip_sps_m": [float(tip[0]), float(tip[1])],
        "L_s_m": [float(v) for v in L],
        "q_m": [float(v - L[3]) for v in L[:3]],
        "f_N": [float(v) for v in f],
        "phi_rad": [float(v) for v in phi],
        "m_Nm": [float(v) for v in m],
    }


def _table(columns: list[tuple[str, dict]], wrench, frame: str = "base") -> str:
    head = f"{'':<10}" + "".join(f"{name:>22}" for name, _ in columns)
    lines = [f"f_e = ({wrench.force_n[0]:g}, {wrench.force_n[1]:g}) N, m_e = {wrench.moment_nm:g} N m "
             f"({frame} frame); alpha: total bend; tip G_p in the proximal SPS; total lengths; mm", head]

    def row(label, values, fmt):
        lines.append(f"{label:<10}" + "".join(f"{v:>22{fmt}}" for v in values))

    row("alpha deg", [math.degrees(sum(c["alpha_rad"])) for _, c in columns], ".4f")
    row("delta deg", [math.degrees(c["delta_rad"]) for _, c in columns], ".4f")
    row("T_px", [c["tip_sps_m"][0] * 1e3 for _, c in columns], ".4f")
    row("T_py", [c["tip_sps_m"][1] * 1e3 for _, c in columns], ".4f")
    for j, nm in enumerate(_NAMES):
        row(f"L_s{nm}", [c["L_s_m"][j] * 1e3 for _, c in columns], ".4f")
    for j, nm in enumerate(_NAMES):
        row(f"f_{nm} N", [c["f_N"][j] for _, c in columns], ".4f")
    return "\n".join(lines)


def _curves(state: dict, geom, n: int = 60):
    """Backbone points (4 arrays (n, 2), SPS in-plane, m) by integrating the elastica from the base."""
    r = geom.pitch_radius_m
    EI = geom.EI
    out = []
    alpha = state["alpha_rad"][0]
    for j in range(4):
        f, phi, m, L = state["f_N"][j], state["phi_rad"][j], state["m_Nm"][j], state["L_s_m"][j]
        g = (f * math.cos(phi), f * math.sin(phi))
        base = np.zeros(2) if j == 3 else np.array([0.0, -r * math.cos(state["delta_rad"] + j * 2 * math.pi / 3)])
        chord = np.array(state["tip_sps_m"]) - base
        if j < 3:
            cdi = math.cos(state["delta_rad"] + j * 2 * math.pi / 3)
            chord = chord + np.array([-r * math.sin(alpha) * cdi, -r * math.cos(alpha) * cdi])
        k0 = (m + chord[0] * g[1] - chord[1] * g[0]) / EI[j]

        def rhs(s, y, g=g, e=EI[j]):
            return [math.cos(y[2]), math.sin(y[2]), y[3], -(math.cos(y[2]) * g[1] - math.sin(y[2]) * g[0]) / e]

        sol = solve_ivp(rhs, (0.0, L), [0.0, 0.0, 0.0, k0], t_eval=np.linspace(0, L, n), rtol=1e-10, atol=1e-13)
        out.append(base + sol.y[:2].T)
    return out


def _plot(columns, geom, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    styles = ["k-", "r--", "b-.", "g:"]
    for (name, st), ls in zip(columns, styles):
        for j, pts in enumerate(_curves(st, geom)):
            ax.plot(pts[:, 0] * 1e3, pts[:, 1] * 1e3, ls, lw=1.6 if j == 3 else 0.8, label=name if j == 3 else None)
    ax.set_xlabel("x_s, mm")
    ax.set_ylabel("y_s, mm")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("bending-plane projection (like the paper's Fig. 16)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _run(args, prog: str, work) -> int:
    ok, out = attempt(prog, lambda: work(args))
    if not ok:
        return out
    columns, wrench, geom, main = out
    if args.plot:
        try:
            _plot(columns, geom, args.plot)
        except OSError as exc:
            print(f"{prog}: error: cannot write plot {args.plot!r}: {exc.strerror}", file=sys.stderr)
            return EXIT_USAGE
    if args.json:
        rep = {"units": "SI (N, rad, N m, m); backbone order 1, 2, 3, p; tip_m in BDS, tip_sps_m in SPS",
               "force_N": list(wrench.force_n), "moment_Nm": wrench.moment_nm, "frame": args.wrench_frame}
        rep.update(main)
        for name, st in columns:
            rep[name.lower().replace(" ", "_")] = st
        print(json.dumps(rep))
    else:
        print(_table(columns, wrench, args.wrench_frame))
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def _cmd_deflect(args) -> int:
    def work(args):
        geom, res, wrench = _setup(args)
        if geom.n > 1:
            return _deflect_segment(args, geom, res, wrench)
        geom = geom.subsegment(1)
        if args.lengths_mm is not None:
            L = [v * 1e-3 for v in floats(args.lengths_mm, "--lengths-mm", (3,))]
            free = deflect(L, PlanarWrench(), geom)
            none = _state(free)
            start = free
        else:
            s0 = solve_subsegment(math.radians(args.alpha_deg), math.radians(args.delta_deg), geom, res)
            L, none, start = s0.length_m[:3], _state(s0), s0
        sol = deflect(L, wrench, geom, start=start)
        st = _state(sol)
        return [("No load", none), ("Deflected", st)], wrench, geom, st

    return _run(args, "cbr deflect", work)


def _cmd_restore(args) -> int:
    def work(args):
        geom, res, wrench = _setup(args)
        if geom.n > 1:
            return _restore_segment(args, geom, res, wrench)
        geom = geom.subsegment(1)
        s0 = solve_subsegment(math.radians(args.alpha_deg), math.radians(args.delta_deg), geom, res)
        dfl = deflect(s0.length_m[:3], wrench, geom, start=s0)
        sol = restore(s0.alpha_rad, s0.delta_rad, wrench, geom, res, args.target, unloaded=s0)
        st = _state(sol)
        label = {"orientation": "Orientation restored", "position": "Position restored",
                 "position-exact": "Position exact"}[args.target]
        return ([("No load", _state(s0)), ("Deflected", _state(dfl)), (label, st)],
                wrench, geom, st)

    return _run(args, "cbr restore", work)


def _deflect_segment(args, geom, res, wrench):
    S = solve_segment(math.radians(args.alpha_deg), math.radians(args.delta_deg), geom, res)
    none = S
    if args.lengths_mm is not None:
        L = [v * 1e-3 for v in floats(args.lengths_mm, "--lengths-mm", (3,))]
        none = deflect_segment(L, PlanarWrench(), geom, S, args.wrench_frame)
    else:
        L = S.backbone_lengths_m[:3]
    sol = deflect_segment(L, wrench, geom, none, args.wrench_frame)
    st = _segment_state(sol)
    return [("No load", _segment_state(none)), ("Deflected", st)], wrench, geom, st


def _restore_segment(args, geom, res, wrench):
    S = solve_segment(math.radians(args.alpha_deg), math.radians(args.delta_deg), geom, res)
    dfl = deflect_segment(S.backbone_lengths_m[:3], wrench, geom, S, args.wrench_frame)
    sol = restore_segment(S, wrench, args.target, res, args.wrench_frame)
    st = _segment_state(sol)
    label = {"orientation": "Orientation restored", "position-exact": "Position exact"}[args.target]
    return ([("No load", _segment_state(S)), ("Deflected", _segment_state(dfl)), (label, st)], wrench, geom, st)
