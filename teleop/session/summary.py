"""The session summary: what ``teleop session`` prints (:func:`format_summary`) and writes as JSON.

:class:`SessionSummary` is one frozen dataclass per section; :meth:`SessionSummary.to_dict` is the
``--summary-json`` object (its keys are the field names, in field order; ``tip_load``, ``record`` and
``viz`` only when present).  What other processes report passes through as they report it: the slave's
loop statistics (``compute_us``, ``work_us``, ``wake_lateness_us``, ``latency_breakdown_us``), its counters
and compensation status, the plant's tip-load truth, the logger's result and the viewer's summary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from teleop.viz import format_viz_summary

__all__ = ["SessionSummary", "PeriodError", "LoopCounts", "Latency", "TipTracking", "PoseRms", "Messages",
           "SlaveReport", "TipLoadReport", "format_summary"]

_NAN = float("nan")


def _rms(v: list[float]) -> float:
    return float(math.sqrt(np.mean(np.square(v)))) if v else _NAN


def _pct_us(v: list[int], p: float) -> float:
    return float(np.percentile(np.asarray(v) / 1e3, p)) if v else _NAN


def _plain(v):
    """A summary value as JSON-ready plain data: dataclasses as dicts (their fields in order)."""
    if hasattr(v, "__dataclass_fields__"):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)}
    return v


@dataclass(frozen=True)
class PeriodError:
    """The slave loop's period error (us); None: not reported."""

    p50: float | None = None
    p99: float | None = None
    max: float | None = None

    @classmethod
    def from_loop(cls, loop: dict) -> PeriodError:
        pe = loop.get("period_error_us") or {}
        return cls(pe.get("p50"), pe.get("p99"), pe.get("max"))


@dataclass(frozen=True)
class LoopCounts:
    """The slave loop's ticks, rebases, holds and real-time placement (None: not reported)."""

    ticks: int | None = None
    rebases: int | None = None
    holds: int | None = None
    realtime: dict | None = None

    @classmethod
    def from_loop(cls, loop: dict) -> LoopCounts:
        return cls(loop.get("ticks"), loop.get("rebases"), loop.get("holds"), loop.get("realtime"))


@dataclass(frozen=True)
class Latency:
    """Master-to-command latency (us; NaN without samples) over ``n`` samples."""

    p50: float
    p99: float
    max: float
    n: int

    @classmethod
    def of_ns(cls, latency_ns: list[int]) -> Latency:
        return cls(_pct_us(latency_ns, 50), _pct_us(latency_ns, 99), _pct_us(latency_ns, 100), len(latency_ns))


@dataclass(frozen=True)
class TipTracking:
    """RMS of the true tip against the target while following (m, rad; NaN without samples)."""

    position_m: float
    angle_rad: float
    bending_angle_rad: float
    samples: int

    @classmethod
    def of(cls, err_p: list[float], err_a: list[float], err_bend: list[float]) -> TipTracking:
        return cls(_rms(err_p), _rms(err_a), _rms(err_bend), len(err_p))


@dataclass(frozen=True)
class PoseRms:
    """RMS position (m) and orientation (rad) error over ``samples`` (NaN without samples)."""

    position_m: float
    angle_rad: float
    samples: int

    @classmethod
    def of(cls, err_p: list[float], err_a: list[float]) -> PoseRms:
        return cls(_rms(err_p), _rms(err_a), len(err_p))


@dataclass(frozen=True)
class Messages:
    """Counts: published by the nodes, received, invalid (nodes and monitor), dropped (sequence gaps)."""

    published: int
    published_by_node: dict[str, int]
    received_by_monitor: int
    invalid: int
    invalid_by_reason_monitor: dict[str, int]
    dropped: int
    dropped_by_topic: dict[str, int]


@dataclass(frozen=True)
class SlaveReport:
    """The slave's states in the order seen, and its counters (as its status reports them)."""

    states: list[str]
    counters: dict


@dataclass(frozen=True)
class TipLoadReport:
    """The tip load: its true force (N, BDS), the compensation target (None: none), the tip's error RMS
    against the unloaded tip of the uncompensated command, the slave's compensation status and the
    plant's truth statistics (as they report them)."""

    force_true_bds_n: list[float]
    compensate: str | None
    error_rms: PoseRms
    compensation: dict
    truth: dict


@dataclass(frozen=True)
class SessionSummary:
    """One session's figures (see the module docstring); :meth:`to_dict` for JSON."""

    robot: str
    seconds: float
    master: str
    calibrated: bool
    loop_rate_hz: float
    period_error_us: PeriodError
    periods_over_2ms_fraction: float | None
    compute_us: dict | None
    work_us: dict | None
    wake_lateness_us: dict | None
    latency_breakdown_us: dict | None
    loop: LoopCounts
    latency_us: Latency
    tracking_rms: TipTracking
    tracking_rms_tracker: PoseRms
    messages: Messages
    slave: SlaveReport
    stop_s: dict[str, float]
    exit_codes: dict[str, int | None]
    tip_load: TipLoadReport | None = None
    record: dict | None = None  # the logger's result ({} when it reported none)
    viz: dict | None = None  # the viewer's summary (teleop.viz)

    def to_dict(self) -> dict:
        """The ``--summary-json`` object: every field by name, ``tip_load`` / ``record`` / ``viz`` when present."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in ("tip_load", "record", "viz"):
                continue
            out[f.name] = _plain(v)
        return out


def format_summary(s: SessionSummary) -> str:
    """The summary as aligned text rows (what ``teleop session`` prints)."""
    def f(v, scale=1.0, fmt="{:.1f}"):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v * scale)

    pe, la, tr, tt, m = s.period_error_us, s.latency_us, s.tracking_rms, s.tracking_rms_tracker, s.messages
    deg = 180 / math.pi
    rows = [
        ("robot", s.robot + (" (calibrated)" if s.calibrated else " (UNCALIBRATED controller)")),
        ("slave loop rate", f(s.loop_rate_hz, fmt="{:.2f}") + " Hz"),
        ("period error p50 / p99 / max", f"{f(pe.p50)} / {f(pe.p99)} / {f(pe.max)} us"),
        ("master-to-command latency p50 / p99", f"{f(la.p50)} / {f(la.p99)} us  ({la.n} samples)"),
        ("tracking RMS vs target (true tip)", f"{f(tr.position_m, 1e3, '{:.3f}')} mm, "
                                              f"{f(tr.angle_rad, deg, '{:.2f}')} deg orientation, "
                                              f"{f(tr.bending_angle_rad, deg, '{:.2f}')} deg bending"),
        ("tracking RMS vs target (tracker)", f"{f(tt.position_m, 1e3, '{:.3f}')} mm, "
                                             f"{f(tt.angle_rad, deg, '{:.2f}')} deg"),
        ("messages published / invalid / dropped", f"{m.published} / {m.invalid} / {m.dropped}"),
        ("slave states", " -> ".join(s.slave.states)),
    ]
    if s.tip_load is not None:
        tl = s.tip_load
        er = tl.error_rms
        comp = tl.compensation or {}
        rows.append(("tip load (true force, BDS)", ", ".join(f"{v:.3f}" for v in tl.force_true_bds_n) + " N"))
        rows.append((f"load error RMS ({tl.compensate or 'no'} compensation)",
                     f"{f(er.position_m, 1e3, '{:.4f}')} mm, {f(er.angle_rad, deg, '{:.4f}')} deg "
                     f"({er.samples} samples; true tip vs the unloaded tip of the uncompensated command)"))
        if comp:
            rows.append(("compensator steps / errors / refused", f"{comp.get('steps')} / {comp.get('errors')} / "
                                                                 f"{comp.get('refused')}"))
    if s.viz is not None:
        rows.append(("viewer (teleop viz)", format_viz_summary(s.viz)))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)
