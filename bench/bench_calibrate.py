"""Speed of calibration fitting from a recording (budget: a 60 s recording in <= 2 s).

    python bench/bench_calibrate.py [--recording FILE.mcap] [--seconds 60] [--repeat 5]

Without ``--recording`` it first records a real uncalibrated session of ``--seconds`` (``teleop session
--uncalibrated --record``, all its topics, derived channels included) into the temporary directory and
reuses it on later runs.  Prints medians (ms): reading the recording into samples
(:func:`teleop.recording.samples.read_calibration_samples`), the fit (:func:`cbr.model.calibration.fit_calibration`,
ordinary and robust), and the whole ``cbr calibrate FILE --json`` command as a user runs it (a new
process: interpreter start and imports included).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import median_ms  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=None, help="an existing recording (default: record a session)")
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the session recorded (default 60)")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    from cbr.model.calibration import fit_calibration
    from teleop.recording.samples import read_calibration_samples

    path = (Path(a.recording) if a.recording
            else Path(tempfile.gettempdir()) / f"cbr-bench-calibrate-{a.seconds:g}s.mcap")
    if not path.is_file():
        print(f"recording a {a.seconds:g} s uncalibrated session into {path} ...", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "teleop.cli", "session", "--seconds", str(a.seconds), "--uncalibrated",
                        "--record", str(path)], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    rec, _ = read_calibration_samples([path])
    s = rec.segments[0]
    print(f"recording {path}: {path.stat().st_size / 1e6:.1f} MB, {rec.duration_s:.1f} s, "
          f"{rec.tracker_messages} tracker samples")
    t_read = median_ms(lambda: read_calibration_samples([path]), a.repeat)
    t_fit = median_ms(lambda: fit_calibration(s.desired_rad, s.measured_rad), a.repeat)
    t_rob = median_ms(lambda: fit_calibration(s.desired_rad, s.measured_rad, robust="huber"), a.repeat)
    f = fit_calibration(s.desired_rad, s.measured_rad)

    def cli():
        subprocess.run([sys.executable, "-m", "cbr.cli", "calibrate", str(path), "--json"], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL, env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1"))

    cli()  # warm the OS file cache and the bytecode
    import resource

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t_cli = median_ms(cli, a.repeat)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_cli = 1e3 * ((r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)) / a.repeat
    print(f"fit: kappa = {f.kappa:.5f}, theta_Lc = {math.degrees(f.theta_lc_rad):.3f} deg, {f.n_used} samples")
    print(f"{'step':<52}{'median ms':>10}")
    print(f"{'read the recording into samples':<52}{t_read:>10.1f}")
    print(f"{'fit (ordinary least squares, both fits)':<52}{t_fit:>10.2f}")
    print(f"{'fit (robust, huber)':<52}{t_rob:>10.2f}")
    print(f"{'cbr calibrate FILE --json (new process), wall':<52}{t_cli:>10.1f}   budget 2000")
    print(f"{'  the same, CPU time (user + sys, mean)':<52}{cpu_cli:>10.1f}")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (wall times grow with it)")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"(bench took {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
