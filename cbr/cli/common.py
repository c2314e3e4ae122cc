"""What every ``cbr`` command shares: value lists, the segment options, one-line errors.

Millimetres, degrees and GPa at this edge only; SI inside.  Library errors
become one line on stderr naming the option, and exit status 2
(:func:`attempt`).
"""

from __future__ import annotations

import argparse
import math
import sys

from cbr.errors import CbrError, ParameterError
from cbr.model.params import Resolution, Tube, mode1, mode2
from cbr.model.segment import SegmentGeometry

__all__ = ["EXIT_USAGE", "CLI_NAMES", "Parser", "add_model_options", "angle_pairs", "attempt", "build_segment",
           "check_cli_angles", "floats", "user_message"]

EXIT_USAGE = 2


class Parser(argparse.ArgumentParser):
    """Bad command-line input: one line on stderr and exit 2 (no usage dump, no traceback)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def floats(text: str, name: str, count: tuple[int, ...]) -> list[float]:
    """Comma-separated numbers with one of the allowed counts; ArgumentTypeError naming ``name`` otherwise."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if len(vals) not in count:
        allowed = " or ".join(str(c) for c in count)
        raise argparse.ArgumentTypeError(f"{name}: expected {allowed} values, got {len(vals)} ({text!r})")
    return vals


def add_model_options(p: argparse.ArgumentParser) -> None:
    """The segment (Table 1) and redundancy-resolution (Eq. 23) options of ``solve``, ``deflect`` and ``restore``."""
    g = p.add_argument_group("segment (defaults: the paper's Table 1 and Nomenclature)")
    g.add_argument("--alpha-deg", type=float, default=30.0,
                   help="bending angle of the distal subsegment, deg (default 30)")
    g.add_argument("--delta-deg", type=float, default=15.0, help="bending-plane angle delta, deg (default 15)")
    g.add_argument("--subsegments", type=int, default=1, help="number of subsegments n (default 1)")
    g.add_argument("--subsegment-length-mm", default="30",
                   help="primary length of each subsegment, mm: one value, or n values from the distal (t=1) one "
                        "(default 30)")
    g.add_argument("--pitch-radius-mm", type=float, default=3.0, help="pitch radius r, mm (default 3)")
    g.add_argument("--youngs-modulus-gpa", default="62", help="E, GPa: one value or 4 (backbones 1,2,3,p) (default 62)")
    g.add_argument("--outer-diameter-mm", default="0.889",
                   help="tube outer diameter, mm: one value or 4 (default 0.889)")
    g.add_argument("--inner-diameter-mm", default="0.762",
                   help="tube inner diameter, mm: one value or 4 (default 0.762)")
    r = p.add_argument_group("actuation-redundancy resolution (Eq. 23)")
    r.add_argument("--mode", choices=("1", "2"), default="1",
                   help="1: minimal primary force; 2: distributed loads, f_user = 5 N, W = diag(1/EI) (default 1)")
    r.add_argument("--f-user", default=None, help="f_user, N: 4 values (order 1,2,3,p); overrides --mode")
    r.add_argument("--weights", default=None, help="W: 4 diagonal values or 16 row-major values; overrides --mode")


def build_segment(args) -> tuple[SegmentGeometry, Resolution]:
    """The segment geometry and resolution of :func:`add_model_options`' options (SI)."""
    n = args.subsegments
    if n < 1:
        raise ParameterError("--subsegments", n, "an integer >= 1")
    lengths = floats(args.subsegment_length_mm, "--subsegment-length-mm", (1, n))
    if len(lengths) == 1:
        lengths = lengths * n

    def four(text, name):
        v = floats(text, name, (1, 4))
        return v * 4 if len(v) == 1 else v

    E = four(args.youngs_modulus_gpa, "--youngs-modulus-gpa")
    do = four(args.outer_diameter_mm, "--outer-diameter-mm")
    di = four(args.inner_diameter_mm, "--inner-diameter-mm")
    tubes = tuple(Tube(do[j] * 1e-3, di[j] * 1e-3, E[j] * 1e9) for j in range(4))
    geom = SegmentGeometry(tuple(v * 1e-3 for v in lengths), args.pitch_radius_mm * 1e-3, tubes)
    if args.f_user is not None or args.weights is not None:
        base = mode1() if args.mode == "1" else mode2(geom.subsegment(1))
        fu = floats(args.f_user, "--f-user", (4,)) if args.f_user else list(base.f_user)
        if args.weights:
            w = floats(args.weights, "--weights", (4, 16))
            if len(w) == 4:
                W = [[w[i] if i == j else 0.0 for j in range(4)] for i in range(4)]
            else:
                W = [w[4 * i:4 * i + 4] for i in range(4)]
        else:
            W = base.W.tolist()
        res = Resolution(tuple(fu), tuple(tuple(r) for r in W), "custom")
    else:
        res = mode1() if args.mode == "1" else mode2(geom.subsegment(1))
    return geom, res


def angle_pairs(values, name: str) -> list[tuple[float, float]]:
    """Each ``A,B`` of ``values`` as a pair of finite angles (deg)."""
    out = []
    for text in values:
        a, b = floats(text, name, (2,))
        if not (math.isfinite(a) and math.isfinite(b)):
            raise argparse.ArgumentTypeError(f"{name}: expected finite angles in deg, got {text!r}")
        out.append((a, b))
    return out


#: library parameter -> (CLI option, factor from SI to the option's unit)
CLI_NAMES = {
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


def check_cli_angles(args) -> None:
    """``--alpha-deg`` in (0, 180] and a finite ``--delta-deg``."""
    if not (math.isfinite(args.alpha_deg) and 0.0 < args.alpha_deg <= 180.0):
        raise ParameterError("--alpha-deg", args.alpha_deg, "0 < alpha <= 180 deg")
    if not math.isfinite(args.delta_deg):
        raise ParameterError("--delta-deg", args.delta_deg, "a finite angle in deg")


def user_message(exc) -> str:
    """A library ParameterError restated in the CLI's option names and units."""
    if isinstance(exc, ParameterError):
        base = exc.name.split("[")[0]
        if base in CLI_NAMES:
            opt, k = CLI_NAMES[base]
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
    try:
        return True, work()
    except argparse.ArgumentTypeError as exc:
        message = str(exc)
    except CbrError as exc:
        message = user_message(exc)
    print(f"{prog}: error: {message}", file=sys.stderr)
    return False, EXIT_USAGE
