"""``cbr solve``: the exact elliptic-integral solution of one segment (paper Tables 3-4)."""

from __future__ import annotations

import json
import math
import sys

import numpy as np

from cbr.cli.common import EXIT_USAGE, add_model_options, attempt, build_segment, check_cli_angles
from cbr.model.segment import solve_segment

__all__ = ["add_solve_command"]


def add_solve_command(sub) -> None:
    """Add ``solve`` to the subparsers ``sub`` of ``cbr``."""
    p = sub.add_parser("solve", help="exact elliptic-integral solution of one segment (Tables 3-4)")
    add_model_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="draw the backbones against circular arcs")
    p.set_defaults(func=_cmd_solve)


def _report(sol, res) -> dict:
    d = sol.subsegments[0]
    return {
        "units": "SI (N, rad, N m, m); vectors in backbone order 1, 2, 3, p; frame BDS",
        "resolution": res.name,
        "alpha_rad": float(d.alpha_rad),
        "alpha_per_subsegment_rad": sol.alpha_rad.tolist(),
        "delta_rad": float(sol.delta_rad),
        "theta_L_rad": sol.theta_l_rad,
        "f_N": d.f_n.tolist(),
        "phi_rad": d.phi_rad.tolist(),
        "m_Nm": d.m_nm.tolist(),
        "L_s_m": d.length_m.tolist(),
        "L_m": sol.backbone_lengths_m.tolist(),
        "q_m": sol.q_m.tolist(),
        "tau_N": sol.tau_n.tolist(),
        "tip_m": sol.tip_position_m.tolist(),
        "tip_rotation": sol.tip_rotation.tolist(),
        "turning_points": [bool(v) for v in np.any([s.turning for s in sol.subsegments], axis=0)],
        "subsegments": [
            {
                "t": t + 1,
                "alpha_rad": float(s.alpha_rad),
                "f_N": s.f_n.tolist(),
                "phi_rad": s.phi_rad.tolist(),
                "m_Nm": s.m_nm.tolist(),
                "L_s_m": s.length_m.tolist(),
                "max_constraint_residual": float(np.abs(s.full_residual).max()),
                "iterations": int(s.iterations),
            }
            for t, s in enumerate(sol.subsegments)
        ],
    }


def _table(rep: dict) -> str:
    names = ["1", "2", "3", "p"]
    lines = [
        f"Subsegment t = 1 (distal), alpha = {math.degrees(rep['alpha_rad']):.4g} deg, "
        f"delta = {math.degrees(rep['delta_rad']):.4g} deg, {rep['resolution']}",
        f"{'Unit: N':<18}{'Unit: rad':<20}{'Unit: mN m':<22}{'Unit: mm':<18}",
    ]
    for j, nm in enumerate(names):
        lines.append(
            f"f_{nm} = {rep['f_N'][j]:<11.3f} phi_{nm} = {rep['phi_rad'][j]:<11.4f} "
            f"m_{nm} = {rep['m_Nm'][j] * 1e3:<13.3f} L_s{nm} = {rep['L_s_m'][j] * 1e3:.3f}"
        )
    q = ", ".join(f"{v * 1e3:.4f}" for v in rep["q_m"])
    tau = ", ".join(f"{v:.3f}" for v in rep["tau_N"])
    tip = ", ".join(f"{v * 1e3:.4f}" for v in rep["tip_m"])
    lines += [
        "",
        f"theta_L = {math.degrees(rep['theta_L_rad']):.4f} deg   q = [{q}] mm   tau = [{tau}] N",
        f"tip (BDS) = [{tip}] mm",
    ]
    turning = [names[j] for j, v in enumerate(rep["turning_points"]) if v]
    if turning:
        lines.append("turning points (theta' = 0 inside) on backbones: " + ", ".join(turning))
    worst = max(s["max_constraint_residual"] for s in rep["subsegments"])
    lines.append(f"max |constraint residual| (Eqs. 1, 12, 24) = {worst:.2e}")
    return "\n".join(lines)


def _plot(sol, path: str) -> None:
    import matplotlib  # 0.3-0.5 s to import: only when a plot is asked for

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exact = sol.backbone_curves(61)
    arcs = sol.backbone_curves(61, circular=True)
    # project on the bending plane: x_1 (bending direction) and z_b
    d = sol.delta_rad
    x1 = np.array([math.cos(d), -math.sin(d), 0.0])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    colors = ["tab:red", "tab:green", "tab:blue", "k"]
    names = ["backbone 1", "backbone 2", "backbone 3", "primary"]
    for ax, zoom in zip(axes, (False, True)):
        for j in range(4):
            ax.plot(exact[j] @ x1 * 1e3, exact[j][:, 2] * 1e3, color=colors[j], lw=1.6, label=names[j] + " (elliptic)")
            ax.plot(arcs[j] @ x1 * 1e3, arcs[j][:, 2] * 1e3, color=colors[j], lw=0.9, ls="--",
                    label="circular arc" if j == 3 else None)
        ax.set_xlabel("x_1 (bending direction), mm")
        ax.set_ylabel("z_b, mm")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        if zoom:
            tip = sol.tip_position_m * 1e3
            ax.set_xlim(tip @ x1 - 4, tip @ x1 + 4)
            ax.set_ylim(tip[2] - 4, tip[2] + 2)
            ax.set_title("near the end disk")
        else:
            ax.legend(fontsize=7, loc="upper left")
            ax.set_title(f"alpha = {math.degrees(sol.alpha_rad[0]):.1f} deg per subsegment, n = {sol.geometry.n}")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _cmd_solve(args) -> int:
    def work():
        check_cli_angles(args)
        geom, res = build_segment(args)
        return solve_segment(math.radians(args.alpha_deg), math.radians(args.delta_deg), geom, res), res

    ok, out = attempt("cbr solve", work)
    if not ok:
        return out
    sol, res = out
    rep = _report(sol, res)
    if args.plot:
        try:
            _plot(sol, args.plot)
        except OSError as exc:
            print(f"cbr solve: error: cannot write plot {args.plot!r}: {exc.strerror}", file=sys.stderr)
            return EXIT_USAGE
    if args.json:
        print(json.dumps(rep))
    else:
        print(_table(rep))
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0
