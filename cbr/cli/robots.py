"""``cbr kinematics``, ``cbr check`` and ``cbr robots``: robot descriptions, shipped or from a file."""

from __future__ import annotations

import argparse
import json
import math

import cbr.robots as shipped
from cbr.cli.common import angle_pairs, attempt
from cbr.description import load_description
from cbr.model.circular import THETA_0, bending_vector_from_psi, psi_from_bending_vector

__all__ = ["add_robot_commands"]

ROBOT_HELP = "a shipped robot's name (`cbr robots` lists them) or a robot description file (TOML)"


def add_robot_commands(sub) -> None:
    """Add ``kinematics``, ``check`` and ``robots`` to the subparsers ``sub`` of ``cbr``."""
    k = sub.add_parser("kinematics", help="q and tip pose of a robot description (circular or exact model)")
    k.add_argument("--robot", required=True, metavar="NAME|FILE", help=ROBOT_HELP)
    cfg = k.add_mutually_exclusive_group(required=True)
    cfg.add_argument("--config", action="append", metavar="THETA_L,DELTA",
                     help="one per segment, base first: tip angle theta_L (90 = straight) and delta, deg")
    cfg.add_argument("--bending-deg", action="append", metavar="TX,TY",
                     help="one per segment, base first: bending vector theta (cos delta, sin delta), deg")
    k.add_argument("--model", choices=("circular", "exact"), default="circular",
                   help="segment model (default circular)")
    k.add_argument("--plant", action="store_true",
                   help="use the description's plant parameters instead of the controller's")
    k.add_argument("--json", action="store_true", help="print one JSON object")
    k.set_defaults(func=_cmd_kinematics)
    c = sub.add_parser("check", help="validate a robot description and print a summary")
    c.add_argument("file", metavar="NAME|FILE", help=ROBOT_HELP)
    c.set_defaults(func=_cmd_check)
    r = sub.add_parser("robots", help="list the shipped robots")
    r.add_argument("--json", action="store_true", help="print one JSON object: name -> {file, segments, description}")
    r.set_defaults(func=_cmd_robots)


def _cmd_kinematics(args) -> int:
    def work():
        desc = load_description(args.robot)
        K = len(desc.segments)
        if args.bending_deg:
            b = [(math.radians(x), math.radians(y)) for x, y in angle_pairs(args.bending_deg, "--bending-deg")]
        else:
            psi = angle_pairs(args.config or [], "--config")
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
                     f"delta = {math.degrees(s['delta_rad']):.4f} deg, "
                     f"bend = {math.degrees(THETA_0 - s['theta_L_rad']):.4f} deg, "
                     f"q = [{q}] mm")
    lines.append("tip position (base frame) = [" + ", ".join(f"{x * 1e3:.4f}" for x in rep["tip_position_m"]) + "] mm")
    lines.append("tip rotation (base <- GCS) =")
    lines += ["  [" + ", ".join(f"{x: .6f}" for x in row) + "]" for row in rep["tip_rotation"]]
    for v in violations:
        lines.append(f"limit violated: {v}")
    print("\n".join(lines))
    return 0


def _cmd_check(args) -> int:
    ok, desc = attempt("cbr check", lambda: load_description(args.file))
    if not ok:
        return desc
    print(desc.summary())
    print(f"{args.file}: OK")
    return 0


def _cmd_robots(args) -> int:
    rows = {}
    for name, path in shipped.shipped_robots().items():
        d = load_description(path)
        rows[name] = {"file": str(path), "segments": len(d.segments), "description": d.description}
    if args.json:
        print(json.dumps(rows))
        return 0
    width = max(len(n) for n in rows)
    for name, r in rows.items():
        print(f"{name:<{width}}  {r['segments']} segment{'s' if r['segments'] != 1 else ' '}  {r['description']}")
    return 0
