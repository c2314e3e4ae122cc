"""Live compensation under a tip load: pairs of real sessions, without and with compensation.

Each pair runs ``teleop session --seconds S --tip-force-n F`` twice, the second time with
``--compensate TARGET``, and reads ``tip_load.error_rms`` (true tip against the unloaded tip of the
uncompensated command) from the summaries. Prints per pair: the RMS orientation and position errors,
their ratios, the truth's solves and longest gap, the compensator's steps and step time, the slave's
period error p99; then the medians. Target: a ratio >= 5 (orientation, or position).

Run:  python bench/bench_compensation_live.py [--pairs 4] [--seconds 10] [--target orientation|position]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def session(seconds: float, force: str, compensate: str | None, out: Path) -> dict:
    cmd = [sys.executable, "-m", "teleop.cli", "session", "--seconds", str(seconds), "--tip-force-n", force,
           "--summary-json", str(out)]
    if compensate:
        cmd += ["--compensate", compensate]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--force-n", default="0.5,0,0", help="FX,FY,FZ in segment 0's BDS")
    ap.add_argument("--target", choices=("orientation", "position"), default="orientation")
    args = ap.parse_args()
    ratios_a, ratios_p = [], []
    print(f"{'pair':>4} {'plain deg':>10} {'comp deg':>9} {'ratio':>6} {'plain mm':>9} {'comp mm':>8} {'ratio':>6}"
          f" {'truth solves/gap ms':>20} {'comp steps/ms':>14} {'p99 us':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.pairs):
            plain = session(args.seconds, args.force_n, None, Path(tmp) / "plain.json")
            comp = session(args.seconds, args.force_n, args.target, Path(tmp) / "comp.json")
            ep, ec = plain["tip_load"]["error_rms"], comp["tip_load"]["error_rms"]
            ra, rp = ep["angle_rad"] / ec["angle_rad"], ep["position_m"] / ec["position_m"]
            ratios_a.append(ra)
            ratios_p.append(rp)
            tr, c = comp["tip_load"]["truth"], comp["tip_load"]["compensation"]
            print(f"{k + 1:>4} {math.degrees(ep['angle_rad']):>10.4f} {math.degrees(ec['angle_rad']):>9.4f} {ra:>6.2f}"
                  f" {ep['position_m'] * 1e3:>9.4f} {ec['position_m'] * 1e3:>8.4f} {rp:>6.2f}"
                  f" {tr['solves']:>11}/{tr['longest_gap_ms']:>6.0f} {c['steps']:>8}/{c['step_ms_p50']['wall']:>5.1f}"
                  f" {comp['period_error_us']['p99']:>7.0f}")
    print(f"median ratio: orientation {statistics.median(ratios_a):.2f}x, position {statistics.median(ratios_p):.2f}x"
          f" ({args.target} compensation, {args.pairs} pairs of {args.seconds:g} s)")


if __name__ == "__main__":
    main()
