"""Command line: ``cbr calibrate`` (paper Eq. 38 fitted from recorded trials; Fig. 12).

Registered by :func:`cbr.cli.build_parser` through :func:`add_calibrate_command`.  This is the
application layer: it reads recordings through the ``cbr.calibration_readers`` entry points
(:func:`recording_reader`; the pipeline registers :mod:`teleop.recording.samples`), so that ``cbr`` and
:mod:`cbr.model.calibration` (the fit, numpy/scipy only) never depend on the telemanipulation package.
While a recording is read, a progress bar (tqdm) is drawn on stderr when it is a terminal, unless
``--no-progress``.

Degrees at this edge (``--min-bend-deg``, ``theta_lc_deg`` in the JSON), SI inside.  Bad input (a
missing or unreadable file, no tracker data, too few or degenerate samples, a segment that does not
exist, fitted values outside physical bounds when writing): one line on stderr, exit status 2.

``--write FILE`` writes the robot description with every fitted segment's ``[segments.calibration]``
replaced by the **constrained** fit (``o = 0``, see :mod:`cbr.model.calibration`: the only kind that
:class:`cbr.model.circular.Calibration` accepts); a free fit whose offset is significantly non-zero is a
warning on stderr and in the JSON, not a refusal.  The plant's true calibration is kept: a segment
without ``kappa`` in ``[segments.plant]`` gets one with the old (effective) values, so a simulated
session with the new file runs against the same plant.  The template is ``--robot`` or else the
description stored in the first recording; a base URDF path is rewritten relative to the new file.
``FILE`` must not exist, unless ``--in-place``, which rewrites ``FILE`` itself (then the template).
The description is edited with tomlkit (:func:`rewrite_calibration`: comments and layout kept); the
new text is validated (:func:`cbr.description.parse_robot`) before it is written (atomically).
"""

from __future__ import annotations

import json
import math
import os
import sys
import tomllib
from importlib.metadata import entry_points
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

import cbr.robots as robots
from cbr.cli.common import attempt
from cbr.description import RobotFileError, load_description, parse_robot
from cbr.errors import ParameterError
from cbr.model.calibration import CalibrationDataError, fit_calibration
from cbr.model.circular import THETA_0

#: Entry-point group of the recording readers ``cbr calibrate`` uses (see :func:`recording_reader`).
READER_GROUP = "cbr.calibration_readers"

__all__ = ["add_calibrate_command", "rewrite_calibration"]


def add_calibrate_command(sub) -> None:
    """Add the ``calibrate`` subcommand to the subparsers ``sub`` of ``cbr``."""
    p = sub.add_parser("calibrate", help="fit the Eq. (38) calibration (kappa, theta_Lc) from recorded trials")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings (teleop session --record)")
    p.add_argument("--robot", metavar="FILE", default=None,
                   help="robot description (default: the one stored in the first recording)")
    p.add_argument("--segment", type=int, default=None, metavar="K",
                   help="fit only segments[K] (0 = proximal; default: every segment)")
    p.add_argument("--source", choices=("auto", "tracker", "plant_state"), default="auto",
                   help="measured bends: the tracker's tip (one segment) or the plant's true bends (simulation); "
                        "auto: tracker for one segment, plant_state otherwise (flagged)")
    p.add_argument("--desired", choices=("applied", "commanded"), default="applied",
                   help="desired bend from the actuation reached at the measurement (default) or the slave's command")
    p.add_argument("--robust", action="store_true", help="robust fit against outliers (scipy least_squares loss)")
    p.add_argument("--loss", choices=("huber", "soft_l1"), default="huber", help="robust loss (default huber)")
    p.add_argument("--confidence", type=float, default=0.95, help="confidence level of the intervals (default 0.95)")
    p.add_argument("--min-bend-deg", type=float, default=2.0,
                   help="reject samples whose desired bend is below this (near straight), deg (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--write", metavar="FILE", default=None, help="write the robot description with the fitted values")
    p.add_argument("--in-place", action="store_true", help="with --write: rewrite FILE itself (it must exist)")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="measured against desired theta_L (Fig. 12)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=_cmd_calibrate)


class _Progress:
    """Reading progress, one bar per recording on stderr (tqdm), drawn only when stderr is a terminal
    (``enabled`` False: never); cleared when done."""

    def __init__(self, enabled: bool):
        self.disable = None if enabled else True  # tqdm: None turns the bar off when stderr is not a terminal
        self._bar: tqdm | None = None
        self._path: str | None = None

    def __call__(self, path: str, fraction: float) -> None:
        if self.disable:
            return
        if path != self._path:
            self.close()
            self._path = path
            self._bar = tqdm(total=Path(path).stat().st_size, desc=f"reading {Path(path).name}", unit="B",
                             unit_scale=True, leave=False, file=sys.stderr, disable=self.disable)
        bar = self._bar
        n = int(fraction * bar.total)
        if n > bar.n:
            bar.update(n - bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        self._path = None


def _deg(x: float) -> float:
    return math.degrees(x)


def _segment_report(k: int, name: str, f) -> dict:
    free = None
    if f.free is not None:
        free = {"kappa": f.free.kappa, "kappa_ci": list(f.free.kappa_ci),
                "theta_lc_deg": _deg(f.free.theta_lc_rad), "theta_lc_ci_deg": [_deg(v) for v in f.free.theta_lc_ci_rad],
                "offset_deg": _deg(f.free.offset_rad), "offset_ci_deg": [_deg(v) for v in f.free.offset_ci_rad],
                "residual_rms_deg": _deg(f.free.residual_rms_rad)}
    return {
        "segment": k, "name": name,
        "kappa": f.kappa, "kappa_ci": list(f.kappa_ci),
        "theta_lc_deg": _deg(f.theta_lc_rad), "theta_lc_ci_deg": [_deg(v) for v in f.theta_lc_ci_rad],
        "fit": "constrained: theta_Lc = (kappa - 1) * 90 deg (Eq. 39 gives q = 0 at straight)",
        "residual_rms_deg": _deg(f.residual_rms_rad), "residual_max_abs_deg": _deg(f.residual_max_abs_rad),
        "samples_used": f.n_used, "samples_rejected": f.n_rejected, "rejected": f.rejected,
        "samples_effective": f.n_effective, "downweighted": f.n_downweighted,
        "direction_sectors_visited": f.direction_sectors[0], "direction_sectors": f.direction_sectors[1],
        "robust": f.robust, "confidence": f.confidence,
        "free": free, "free_skipped": f.free_skipped, "warning": f.offset_warning,
        "coverage_warning": (f"the samples cover {f.direction_sectors[0]} of {f.direction_sectors[1]} bending "
                             "directions (10 deg sectors): a direction-dependent error is averaged over those only")
        if 0 < f.direction_sectors[0] < f.direction_sectors[1] // 2 else None,
    }


def _text(rep: dict) -> str:
    lines = [f"{', '.join(rep['recordings'])}: {rep['duration_s']:.1f} s, {rep['tracker_messages']} tracker samples, "
             f"measured: {rep['source']}"
             + (f", skipped {', '.join(f'{k} {v}' for k, v in rep['skipped'].items())}" if rep["skipped"] else "")]
    if rep["source"] == "plant_state":
        lines.append("  NOTE: measured bends are the plant's true bends (simulation only): " + rep["source_note"])
    c = int(round(100 * rep["segments"][0]["confidence"])) if rep["segments"] else 95
    for s in rep["segments"]:
        rej = ", ".join(f"{k} {v}" for k, v in s["rejected"].items() if v) or "none"
        lines += [
            f"segments[{s['segment']}] {s['name']}: {s['samples_used']} samples used, {s['samples_rejected']} rejected "
            f"({rej}), effective {s['samples_effective']:.0f}, directions {s['direction_sectors_visited']}/"
            f"{s['direction_sectors']} sectors" + (f", robust {s['robust']} ({s['downweighted']} down-weighted)"
                                                                 if s["robust"] else ""),
            f"  kappa        = {s['kappa']:.5f}  [{s['kappa_ci'][0]:.5f}, {s['kappa_ci'][1]:.5f}] ({c} %)",
            f"  theta_Lc     = {s['theta_lc_deg']:.3f} deg  [{s['theta_lc_ci_deg'][0]:.3f}, "
            f"{s['theta_lc_ci_deg'][1]:.3f}]  (constrained: (kappa - 1) * 90 deg)",
            f"  residual     = {s['residual_rms_deg']:.3f} deg RMS, {s['residual_max_abs_deg']:.3f} deg max "
            "(measured bend)",
        ]
        fr = s["free"]
        if fr is not None:
            lines.append(f"  free Eq. 38  : kappa = {fr['kappa']:.5f} [{fr['kappa_ci'][0]:.5f}, "
                         f"{fr['kappa_ci'][1]:.5f}], "
                         f"theta_Lc = {fr['theta_lc_deg']:.3f} deg [{fr['theta_lc_ci_deg'][0]:.3f}, "
                         f"{fr['theta_lc_ci_deg'][1]:.3f}], "
                         f"o = {fr['offset_deg']:.3f} deg [{fr['offset_ci_deg'][0]:.3f}, {fr['offset_ci_deg'][1]:.3f}]")
        else:
            lines.append(f"  free Eq. 38  : skipped ({s['free_skipped']})")
        for w in (s["warning"], s["coverage_warning"]):
            if w:
                lines.append(f"  WARNING: {w}")
    return "\n".join(lines)


def _plot(path: str, fits: list[tuple[int, str, object]]) -> None:
    # here, not at the top: matplotlib.pyplot takes 0.7-3 s to import (python -X importtime), and every
    # `cbr` command imports this module; only --plot needs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(fits), figsize=(6.0 * len(fits), 5.2), squeeze=False)
    for ax, (k, name, f) in zip(axes[0], fits):
        dl = np.degrees(THETA_0 - f.desired_rad)  # desired theta_L (Eq. 36 input), deg
        ml = np.degrees(THETA_0 - f.measured_rad)
        ax.plot(dl, ml, ".", ms=2.5, alpha=0.5, color="tab:blue", label=f"samples ({f.n_used})")
        xs = np.linspace(0.0, float(f.desired_rad.max()) * 1.05, 100)  # desired bends, rad
        yl = np.degrees(THETA_0 - f.predicted_measured(xs))
        band = np.degrees(f.predicted_band(xs))
        xl = np.degrees(THETA_0 - xs)
        ax.plot(xl, yl, color="tab:red", lw=1.6,
                label=f"Eq. 38: kappa = {f.kappa:.4f}, theta_Lc = {math.degrees(f.theta_lc_rad):.2f} deg")
        ax.fill_between(xl, yl - band, yl + band, color="tab:red", alpha=0.25,
                        label=f"{100 * f.confidence:.0f} % confidence band")
        if f.free is not None:
            yf = np.degrees(THETA_0 - (xs + f.free.offset_rad) / f.free.kappa)
            ax.plot(xl, yf, "--", color="tab:green", lw=1.0,
                    label=f"free fit: kappa = {f.free.kappa:.4f}, "
                          f"theta_Lc = {math.degrees(f.free.theta_lc_rad):.2f} deg")
        ax.plot(xl, xl, ":", color="k", lw=1.0, label="Eq. 36 (actual = desired)")
        ax.set_xlabel("desired theta_L (Eq. 36 input), deg")
        ax.set_ylabel("actual theta_L (measured), deg")
        ax.set_title(f"segments[{k}] {name}: residual {math.degrees(f.residual_rms_rad):.3f} deg RMS")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def rewrite_calibration(text: str, fitted: dict[int, tuple[float, float]], plant: dict[int, tuple[float, float]],
                        note: str, urdf_path: str | None = None) -> str:
    """The TOML ``text`` with ``[segments.calibration]`` of segment k set to ``fitted[k] = (kappa,
    theta_lc_deg)`` (6 and 4 decimals, commented with ``note``); a segment k whose ``[segments.plant]``
    has no ``kappa`` gets ``plant[k]`` there (a new table when it has none); ``urdf_path`` replaces
    ``[base].urdf`` (its comment kept).

    Edited with tomlkit, which keeps everything else as it was: comments, layout, key order, number
    formats (a robot description is a document people write and comment, not only data).  Raises
    ValueError when ``text`` has no ``segments[k]`` of a fitted k; the caller validates the result.
    """
    # here, not at the top: tomlkit takes ~25 ms to import (python -X importtime), and every `cbr` command
    # imports this module; only --write needs it
    import tomlkit

    def fitted_value(digits: str):
        item = tomlkit.value(digits)  # written as given (the digits kept), commented with the note
        item.comment(note)
        item.trivia.comment_ws = "  "
        return item

    doc = tomlkit.parse(text)
    segments = doc.get("segments", [])
    for k, (kappa, theta_lc_deg) in sorted(fitted.items()):
        if not 0 <= k < len(segments):
            raise ValueError(f"the description has no segments[{k}] to write the fit into")
        seg = segments[k]
        if "calibration" not in seg:
            seg["calibration"] = tomlkit.table()
        seg["calibration"]["kappa"] = fitted_value(f"{kappa:.6f}")
        seg["calibration"]["theta_lc_deg"] = fitted_value(f"{theta_lc_deg:.4f}")
        if "kappa" not in seg.get("plant", {}):
            if "plant" not in seg:
                table = tomlkit.table()
                table.comment("the simulated plant's true calibration, kept (it defaulted to the calibration "
                              "before the fit)")
                table.trivia.comment_ws = "  "
                seg["plant"] = table
            seg["plant"]["kappa"], seg["plant"]["theta_lc_deg"] = plant[k]
    base = doc.get("base")
    if urdf_path is not None and base is not None and "urdf" in base:
        item = tomlkit.item(urdf_path)
        item.trivia.comment_ws, item.trivia.comment = base["urdf"].trivia.comment_ws, base["urdf"].trivia.comment
        base["urdf"] = item
    return tomlkit.dumps(doc)


def _write_description(args, desc, rec, fits: dict[int, object], note: str) -> str:
    out = Path(args.write)
    if args.in_place:
        if not out.is_file():
            raise ParameterError("--write", str(out), "an existing robot description with --in-place")
        template, template_dir = out.read_text(), out.resolve().parent
    else:
        if out.exists():
            raise ParameterError("--write", str(out), "a new file (it exists; add --in-place to rewrite it)")
        if args.robot:
            src = robots.resolve(args.robot)
            template, template_dir = src.read_text(), src.resolve().parent
        else:
            robot_md = rec.metadata.get("robot", {})
            template = robot_md.get("description_toml", "")
            # the recording keeps the description's path as the session was given it (often relative to
            # the repository): look for its directory from here, then from the repository of this package
            rel = robots.resolve(robot_md.get("file", "."))
            cands = [rel.resolve().parent, (Path(__file__).resolve().parents[2] / rel).parent]
            template_dir = next((c for c in cands if c.is_dir()), cands[0])
    fitted = {}
    for k, f in fits.items():
        cal = f.calibration()  # refuses values outside physical bounds
        fitted[k] = (cal.kappa, math.degrees(cal.theta_lc_rad))
    plant = {k: (s.plant_calibration.kappa, math.degrees(s.plant_calibration.theta_lc_rad))
             for k, s in enumerate(desc.segments)}
    data = tomllib.loads(template)
    urdf = None
    if isinstance(data.get("base"), dict) and isinstance(data["base"].get("urdf"), str):
        src = (template_dir / data["base"]["urdf"]).resolve()
        if src.is_file():
            try:
                urdf = os.path.relpath(src, out.resolve().parent)
            except ValueError:
                urdf = str(src)
    text = rewrite_calibration(template, fitted, plant, note, urdf)
    try:
        parse_robot(tomllib.loads(text), str(out))
    except (RobotFileError, tomllib.TOMLDecodeError, ValueError) as exc:
        raise ParameterError("--write", str(out), f"a valid robot description after the rewrite ({exc}); "
                             "pass the description with --robot FILE") from None
    tmp = out.with_name(out.name + ".tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, out)
    except OSError as exc:
        raise ParameterError("--write", str(out), f"a writable path ({exc.strerror})") from None
    return str(out)


def recording_reader(paths) -> Callable:
    """The reader of these recordings: the ``cbr.calibration_readers`` entry point named by their suffix.

    A reader is ``read(paths, robot, source, desired, progress) -> (RecordingSamples, RobotDescription)``
    (:class:`cbr.model.calibration.RecordingSamples`); the pipeline registers ``mcap``
    (``teleop.recording.samples.read_calibration_samples``).  The model library reads no recording
    format itself.
    """
    readers = {ep.name: ep for ep in entry_points(group=READER_GROUP)}
    suffixes = {Path(p).suffix.lstrip(".").lower() for p in paths}
    if len(suffixes) != 1 or next(iter(suffixes)) not in readers:
        raise ParameterError("FILE", list(paths), "recordings of one format with a registered reader ("
                             + (", ".join(f".{n}" for n in sorted(readers)) or f"none: no {READER_GROUP} entry point"
                                + "; is the package installed?") + ")")
    return readers[next(iter(suffixes))].load()


def _cmd_calibrate(args) -> int:
    progress = _Progress(not args.no_progress)

    def work():
        if not (0.0 < args.confidence < 1.0):
            raise ParameterError("--confidence", args.confidence, "0 < confidence < 1")
        if not (math.isfinite(args.min_bend_deg) and 0.0 <= args.min_bend_deg < 90.0):
            raise ParameterError("--min-bend-deg", args.min_bend_deg, "0 <= angle < 90 deg")
        if args.in_place and not args.write:
            raise ParameterError("--in-place", True, "only with --write FILE")
        for f in args.files:
            if not Path(f).is_file():
                raise ParameterError("FILE.mcap", f, "an existing recording")
        robot = load_description(args.robot) if args.robot else None
        try:
            rec, desc = recording_reader(args.files)(args.files, robot, args.source, args.desired, progress)
        finally:
            progress.close()
        K = rec.n_segments
        if args.segment is not None and not (0 <= args.segment < K):
            raise ParameterError("--segment", args.segment,
                                 f"a segment of {desc.name}: 0" + (f"..{K - 1}" if K > 1 else "") + f" ({K} segment"
                                 + ("s)" if K != 1 else ")"))
        ks = [args.segment] if args.segment is not None else list(range(K))
        fits = {}
        for k in ks:
            s = rec.segments[k]
            try:
                fits[k] = fit_calibration(s.desired_rad, s.measured_rad, args.loss if args.robust else None,
                                          args.confidence, math.radians(args.min_bend_deg), s.direction_rad)
            except CalibrationDataError as exc:
                raise CalibrationDataError(f"segments[{k}]: {exc}", exc.reason, exc.n_used, exc.rejected,
                                           exc.range_rad, exc.value) from None
        written = None
        if args.write:
            note = f"fitted by cbr calibrate from {', '.join(Path(p).name for p in args.files)}"
            written = _write_description(args, desc, rec, fits, note)
        if args.plot:
            try:
                _plot(args.plot, [(k, desc.segments[k].name, f) for k, f in fits.items()])
            except OSError as exc:
                raise ParameterError("--plot", args.plot, f"a writable PNG path ({exc.strerror})") from None
        return rec, desc, fits, written

    ok, out = attempt("cbr calibrate", work)
    if not ok:
        return out
    rec, desc, fits, written = out
    segs = [_segment_report(k, desc.segments[k].name, f) for k, f in fits.items()]
    rep = {
        "units": "kappa dimensionless; angles in deg; theta_L = 90 deg - bend (straight = 90 deg)",
        "recordings": rec.paths, "robot": desc.name, "duration_s": rec.duration_s,
        "tracker_messages": rec.tracker_messages, "skipped": rec.skipped, "source": rec.source,
        "source_note": ("the tracker measures only the tip of a multi-segment robot; per-segment bends are the "
                        "plant's true ones (simulation only)") if rec.source == "plant_state" else None,
        "segments": segs, "written": written, "plot": args.plot,
    }
    if len(segs) == 1:
        for key in ("kappa", "kappa_ci", "theta_lc_deg", "theta_lc_ci_deg", "residual_rms_deg", "samples_used",
                    "samples_rejected", "warning"):
            rep[key] = segs[0][key]
    for s in segs:
        if s["warning"]:
            print(f"cbr calibrate: warning: segments[{s['segment']}]: {s['warning']}", file=sys.stderr)
    if rec.source == "plant_state":
        print("cbr calibrate: warning: measured bends from plant/state (simulation truth): " + rep["source_note"],
              file=sys.stderr)
    if args.json:
        print(json.dumps(rep))
    else:
        print(_text(rep))
        if written:
            print(f"wrote {written}")
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0
