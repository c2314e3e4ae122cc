"""Command line: ``cbr solve`` (exact kinestatics of one segment).

Millimetres, degrees and GPa at this edge only; SI inside.  Library errors
become one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

EXIT_USAGE = 2


def _floats(text: str, name: str, count: tuple[int, ...]) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if len(vals) not in count:
        allowed = " or ".join(str(c) for c in count)
        raise argparse.ArgumentTypeError(f"{name}: expected {allowed} values, got {len(vals)} ({text!r})")
    return vals


def _add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("segment (defaults: the paper's Table 1 and Nomenclature)")
    g.add_argument("--alpha-deg", type=float, default=30.0, help="bending angle of the distal subsegment, deg (default 30)")
    g.add_argument("--delta-deg", type=float, default=15.0, help="bending-plane angle delta, deg (default 15)")
    g.add_argument("--subsegments", type=int, default=1, help="number of subsegments n (default 1)")
    g.add_argument("--subsegment-length-mm", default="30",
                   help="primary length of each subsegment, mm: one value, or n values from the distal (t=1) one (default 30)")
    g.add_argument("--pitch-radius-mm", type=float, default=3.0, help="pitch radius r, mm (default 3)")
    g.add_argument("--youngs-modulus-gpa", default="62", help="E, GPa: one value or 4 (backbones 1,2,3,p) (default 62)")
    g.add_argument("--outer-diameter-mm", default="0.889", help="tube outer diameter, mm: one value or 4 (default 0.889)")
    g.add_argument("--inner-diameter-mm", default="0.762", help="tube inner diameter, mm: one value or 4 (default 0.762)")
    r = p.add_argument_group("actuation-redundancy resolution (Eq. 23)")
    r.add_argument("--mode", choices=("1", "2"), default="1",
                   help="1: minimal primary force; 2: distributed loads, f_user = 5 N, W = diag(1/EI) (default 1)")
    r.add_argument("--f-user", default=None, help="f_user, N: 4 values (order 1,2,3,p); overrides --mode")
    r.add_argument("--weights", default=None, help="W: 4 diagonal values or 16 row-major values; overrides --mode")


def _build(args):
    from cbr.model.params import Resolution, Tube, mode1, mode2
    from cbr.model.segment import SegmentGeometry

    n = args.subsegments
    if n < 1:
        from cbr.errors import ParameterError

        raise ParameterError("--subsegments", n, "an integer >= 1")
    lengths = _floats(args.subsegment_length_mm, "--subsegment-length-mm", (1, n))
    if len(lengths) == 1:
        lengths = lengths * n

    def four(text, name):
        v = _floats(text, name, (1, 4))
        return v * 4 if len(v) == 1 else v

    E = four(args.youngs_modulus_gpa, "--youngs-modulus-gpa")
    do = four(args.outer_diameter_mm, "--outer-diameter-mm")
    di = four(args.inner_diameter_mm, "--inner-diameter-mm")
    tubes = tuple(Tube(do[j] * 1e-3, di[j] * 1e-3, E[j] * 1e9) for j in range(4))
    geom = SegmentGeometry(tuple(v * 1e-3 for v in lengths), args.pitch_radius_mm * 1e-3, tubes)
    if args.f_user is not None or args.weights is not None:
        base = mode1() if args.mode == "1" else mode2(geom.subsegment(1))
        fu = _floats(args.f_user, "--f-user", (4,)) if args.f_user else list(base.f_user)
        if args.weights:
            w = _floats(args.weights, "--weights", (4, 16))
            W = [[w[i] if i == j else 0.0 for j in range(4)] for i in range(4)] if len(w) == 4 else [w[4 * i:4 * i + 4] for i in range(4)]
        else:
            W = base.W.tolist()
        res = Resolution(tuple(fu), tuple(tuple(r) for r in W), "custom")
    else:
        res = mode1() if args.mode == "1" else mode2(geom.subsegment(1))
    return geom, res


def _report(sol, res) -> dict:
    import numpy as np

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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from cbr.model.segment import rotation_bds_from_sps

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
    _ = rotation_bds_from_sps  # frames documented there
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


#: library parameter -> (CLI option, factor from SI to the option's unit)
_CLI_NAMES = {
    "alpha_rad": ("--alpha-deg", 180.0 / math.pi),
    "delta_rad": ("--delta-deg", 180.0 / math.pi),
    "pitch_radius_m": ("--pitch-radius-mm", 1e3),
    "length_m": ("--subsegment-length-mm", 1e3),
    "outer_diameter_m": ("--outer-diameter-mm", 1e3),
    "inner_diameter_m": ("--inner-diameter-mm", 1e3),
    "youngs_modulus_pa": ("--youngs-modulus-gpa", 1e-9),
    "f_user_n": ("--f-user", 1.0),
    "subsegment_lengths_m": ("--subsegment-length-mm", 1e3),
    "weights": ("--weights", 1.0),
}


def _check_cli_angles(args) -> None:
    from cbr.errors import ParameterError

    if not (math.isfinite(args.alpha_deg) and 0.0 < args.alpha_deg <= 180.0):
        raise ParameterError("--alpha-deg", args.alpha_deg, "0 < alpha <= 180 deg")
    if not math.isfinite(args.delta_deg):
        raise ParameterError("--delta-deg", args.delta_deg, "a finite angle in deg")


def _user_message(exc) -> str:
    """A library ParameterError restated in the CLI's option names and units."""
    from cbr.errors import ParameterError

    if isinstance(exc, ParameterError):
        base = exc.name.split("[")[0]
        if base in _CLI_NAMES:
            opt, k = _CLI_NAMES[base]
            try:
                shown = f"{float(exc.value) * k:.6g}"
            except (TypeError, ValueError):
                shown = repr(exc.value)
            return f"{opt} = {shown} is not allowed ({exc.name} = {exc.value!r}; expected {exc.allowed})"
    return str(exc)


def attempt(prog: str, work):
    """Run ``work()``; bad input or a library error becomes one line on stderr.

    Returns ``(True, result)`` or ``(False, EXIT_USAGE)``: every command's
    single place for turning errors into the CLI's contract (no traceback, exit 2).
    """
    from cbr.errors import CbrError

    try:
        return True, work()
    except argparse.ArgumentTypeError as exc:
        message = str(exc)
    except CbrError as exc:
        message = _user_message(exc)
    print(f"{prog}: error: {message}", file=sys.stderr)
    return False, EXIT_USAGE


def _cmd_solve(args) -> int:
    from cbr.model.segment import solve_segment

    def work():
        _check_cli_angles(args)
        geom, res = _build(args)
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


def _angle_pairs(values, name: str) -> list[tuple[float, float]]:
    out = []
    for text in values:
        a, b = _floats(text, name, (2,))
        if not (math.isfinite(a) and math.isfinite(b)):
            raise argparse.ArgumentTypeError(f"{name}: expected finite angles in deg, got {text!r}")
        out.append((a, b))
    return out


def _cmd_kinematics(args) -> int:
    from cbr.description import load_description
    from cbr.model.circular import THETA_0, bending_vector_from_psi, psi_from_bending_vector

    def work():
        desc = load_description(args.robot)
        K = len(desc.segments)
        if args.bending_deg:
            b = [(math.radians(x), math.radians(y)) for x, y in _angle_pairs(args.bending_deg, "--bending-deg")]
        else:
            psi = _angle_pairs(args.config or [], "--config")
            for tl, _ in psi:
                if tl > 90.0:
                    raise argparse.ArgumentTypeError(f"--config: theta_L = {tl:g} deg > 90 deg (90 is straight)")
            b = [bending_vector_from_psi(math.radians(tl), math.radians(d)) for tl, d in psi]
        if len(b) != K:
            raise argparse.ArgumentTypeError(
                f"{desc.name} has {K} segment{'s' if K != 1 else ''}; give {K} --config THETA_L,DELTA "
                f"(or --bending-deg TX,TY) values, got {len(b)}")
        robot = desc.build(args.model, plant=args.plant)
        return desc, b, robot.kinematics(b, jacobian=False), robot.limit_violations(b)

    ok, out = attempt("cbr kinematics", work)
    if not ok:
        return out
    desc, b, kin, violations = out
    T = kin.tip_pose
    segs = []
    for k, (u, v) in enumerate(b):
        tl, d = psi_from_bending_vector(u, v)
        segs.append({"name": desc.segments[k].name, "theta_L_rad": tl, "delta_rad": d,
                     "bending_vector_rad": [u, v], "q_m": kin.q_m[k].tolist()})
    rep = {
        "units": "SI (m, rad); frame: robot base (segment 0's BDS); q_i = L_i - L including pass-through",
        "robot": desc.name,
        "model": args.model,
        "plant": bool(args.plant),
        "segments": segs,
        "q_m": kin.q_m.tolist(),
        "tip_position_m": T[:3, 3].tolist(),
        "tip_rotation": T[:3, :3].tolist(),
        "limit_violations": [str(v) for v in violations],
    }
    if args.json:
        print(json.dumps(rep))
        return 0
    lines = [f"{desc.name} ({args.model} model{', plant' if args.plant else ''})"]
    for k, s in enumerate(segs):
        q = ", ".join(f"{x * 1e3:.4f}" for x in s["q_m"])
        lines.append(f"segments[{k}] {s['name']}: theta_L = {math.degrees(s['theta_L_rad']):.4f} deg, "
                     f"delta = {math.degrees(s['delta_rad']):.4f} deg, bend = {math.degrees(THETA_0 - s['theta_L_rad']):.4f} deg, "
                     f"q = [{q}] mm")
    lines.append("tip position (base frame) = [" + ", ".join(f"{x * 1e3:.4f}" for x in rep["tip_position_m"]) + "] mm")
    lines.append("tip rotation (base <- GCS) =")
    lines += ["  [" + ", ".join(f"{x: .6f}" for x in row) + "]" for row in rep["tip_rotation"]]
    for v in violations:
        lines.append(f"limit violated: {v}")
    print("\n".join(lines))
    return 0


def _cmd_check(args) -> int:
    from cbr.description import load_description

    ok, desc = attempt("cbr check", lambda: load_description(args.file))
    if not ok:
        return desc
    print(desc.summary())
    print(f"{args.file}: OK")
    return 0


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no traceback
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="cbr", description="Kinestatics of multi-backbone continuum robots (Xu & Simaan 2010)")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser("solve", help="exact elliptic-integral solution of one segment (Tables 3-4)")
    _add_model_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="draw the backbones against circular arcs")
    p.set_defaults(func=_cmd_solve)
    k = sub.add_parser("kinematics", help="q and tip pose of a robot description (circular or exact model)")
    k.add_argument("--robot", required=True, metavar="FILE", help="robot description (TOML, robots/)")
    cfg = k.add_mutually_exclusive_group(required=True)
    cfg.add_argument("--config", action="append", metavar="THETA_L,DELTA",
                     help="one per segment, base first: tip angle theta_L (90 = straight) and delta, deg")
    cfg.add_argument("--bending-deg", action="append", metavar="TX,TY",
                     help="one per segment, base first: bending vector theta (cos delta, sin delta), deg")
    k.add_argument("--model", choices=("circular", "exact"), default="circular", help="segment model (default circular)")
    k.add_argument("--plant", action="store_true", help="use the description's plant parameters instead of the controller's")
    k.add_argument("--json", action="store_true", help="print one JSON object")
    k.set_defaults(func=_cmd_kinematics)
    c = sub.add_parser("check", help="validate a robot description and print a summary")
    c.add_argument("file", metavar="FILE", help="robot description (TOML)")
    c.set_defaults(func=_cmd_check)
    from cbr.cli.loads import add_load_commands  # deflect, restore (paper Sec. 5)

    add_load_commands(sub)
    from cbr.cli.calibrate import add_calibrate_command  # Eq. 38 from recorded trials (imports teleop lazily)

    add_calibrate_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
