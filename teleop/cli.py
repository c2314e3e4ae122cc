"""Command line of the telemanipulation pipeline: ``teleop master|slave|plant|record|session|viz``.

Every node is ``run_<node>(zenoh_config, key_prefix, options, stop)``; the
options of each come from its ``add_<node>_args`` / ``options_from_args``
plus the shared transport options (:func:`teleop.transport.add_transport_args`).
Errors print one line on stderr and exit with status 2; SIGINT stops a node
cleanly (status 0).  When a node exits it prints one line
``TELEOP_RESULT {json}`` on stdout (used by ``teleop session``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

__all__ = ["main"]


def _result(d: dict) -> None:
    from teleop.results import print_result
    print_result(d)


class _Parser(argparse.ArgumentParser):
    """Bad command-line input: one line on stderr and exit 2 (no usage dump, no traceback)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    from cbr.robots import DEFAULT_ROBOT
    from teleop.nodes import master, plant, slave
    from teleop.transport import add_transport_args
    p = _Parser(prog="teleop", description="master-slave telemanipulation over zenoh")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    pm = sub.add_parser("master", help="operator input device at 500 Hz")
    master.add_master_args(pm)
    add_transport_args(pm)
    ps = sub.add_parser("slave", help="slave controller at 1 kHz")
    slave.add_slave_args(ps)
    add_transport_args(ps)
    pp = sub.add_parser("plant", help="simulated robot (exact model) at 1 kHz, tracker at 60 Hz")
    plant.add_plant_args(pp)
    add_transport_args(pp)
    pr = sub.add_parser("record", help="write every topic of a robot to an MCAP file")
    pr.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE")
    pr.add_argument("--out", metavar="PATH.mcap",
                    help="default recordings/<YYYYmmdd-HHMMSS>_<robot>.mcap")
    pr.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                    help="a session parameter for the recording's 'session' metadata record (repeatable)")
    add_transport_args(pr)
    pi = sub.add_parser("inspect", help="topics, counts, rates, duration and metadata of a recording")
    pi.add_argument("file", metavar="FILE.mcap")
    pi.add_argument("--json", action="store_true", help="print one JSON object")
    pl = sub.add_parser("replay", help="republish a recording on zenoh with its recorded timing, or --resimulate")
    pl.add_argument("file", metavar="FILE.mcap")
    pl.add_argument("--rate", type=float, default=1.0, help="x the recorded speed (default 1)")
    pl.add_argument("--loop", action="store_true", help="start again at the end (until SIGINT or q)")
    pl.add_argument("--start", type=float, default=0.0, metavar="S",
                    help="from this offset after the first message (s)")
    pl.add_argument("--end", type=float, default=None, metavar="S", help="up to this offset (s; default the end)")
    pl.add_argument("--topics", action="append", default=[], metavar="GLOB",
                    help="only topics matching (after cbr/<robot>/, or whole keys; repeatable, comma-separated)")
    pl.add_argument("--wait-subscriber", type=float, default=5.0, metavar="S",
                    help="wait this long for a subscriber before the first message (default 5 s; 0: no wait)")
    pl.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    pl.add_argument("--viz", action="store_true", help="also draw the replayed messages in meshcat (teleop.viz)")
    pl.add_argument("--resimulate", action="store_true",
                    help="what-if: drive a live slave and plant with the recorded master stream, compare tracking")
    pl.add_argument("--robot", default=None, metavar="FILE", help="--resimulate with this robot (default the recorded)")
    pl.add_argument("--uncalibrated", action="store_true", help="--resimulate with the uncalibrated controller")
    pl.add_argument("--record", metavar="PATH.mcap", help="--resimulate: record the new run")
    pl.add_argument("--json", metavar="PATH", help="write the result as JSON")
    add_transport_args(pl)
    pc = sub.add_parser("recover", help="rewrite a truncated recording (a killed logger) into a complete one")
    pc.add_argument("file", metavar="FILE.mcap")
    pc.add_argument("-o", "--out", metavar="OUT.mcap", help="default FILE's stem + .recovered.mcap")
    pc.add_argument("--json", action="store_true", help="print one JSON object")
    pe = sub.add_parser("session", help="master, slave and plant as processes; prints a summary")
    pe.add_argument("--seconds", type=float, default=10.0)
    pe.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE")
    pe.add_argument("--master", default="circle", metavar="circle|figure8|keyboard|FILE.csv|TRIAL.mcap")
    pe.add_argument("--uncalibrated", action="store_true")
    pe.add_argument("--record", metavar="PATH.mcap", nargs="?", const="",
                    help="record every topic to this MCAP file (no PATH: recordings/<date>_<robot>.mcap)")
    pe.add_argument("--summary-json", metavar="PATH", help="write the summary as JSON")
    pe.add_argument("--tip-force-n", metavar="FX,FY,FZ",
                    help="the plant carries this constant tip force (N, segment 0's BDS; one-segment robots)")
    pe.add_argument("--compensate", choices=("orientation", "position"), default=None,
                    help="the slave estimates the tip load and restores the tip's orientation or position online")
    pe.add_argument("--viz", action="store_true",
                    help="also run `teleop viz` (meshcat on 127.0.0.1) as a process; control does not wait for it")
    from teleop.viz import add_viz_args
    pv = sub.add_parser("viz", help="meshcat scene of the robot (127.0.0.1), drawn from the topics at >= 30 Hz")
    add_viz_args(pv)
    add_transport_args(pv)
    return p


def _emit(text: str) -> None:
    """Print to stdout; a reader that stops early (``teleop inspect FILE | head``) is not an error."""
    import os
    try:
        print(text, flush=True)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit


def _replay(a: argparse.Namespace, stop) -> None:
    """``teleop replay``: republish (``run_replay``) or ``--resimulate``; errors raise (``main`` prints one line)."""
    from teleop.errors import ConfigError
    from teleop.tools.replay import ReplayOptions, format_resimulation, resimulate, run_replay
    from teleop.transport import config_from_args
    if a.resimulate:
        r = resimulate(a.file, stop, a.robot, a.uncalibrated, a.record)
        print(format_resimulation(r))
    else:
        topics = [g.strip() for arg in a.topics for g in arg.split(",") if g.strip()]
        o = ReplayOptions(rate=a.rate, loop=a.loop, start_s=a.start, end_s=a.end, topics=topics,
                          progress=False if a.no_progress else None, wait_subscriber_s=a.wait_subscriber)
        viz = None
        if a.viz:  # meshcat in a process of its own, subscribed to this replay (it never takes our GIL)
            o.wait_subscriber_s = max(o.wait_subscriber_s, 30.0)  # its start-up (meshcat, Pinocchio) takes seconds
            from teleop.tools.replay import viz_process
            from teleop.transport import free_port, loopback_endpoint
            port = free_port()
            a.listen = (a.listen or []) + [loopback_endpoint(port)]
            viz = viz_process(a.robot, a.file, port)
            viz.when_ready(lambda url: print(f"teleop replay: viewer at {url}", file=sys.stderr, flush=True))
        try:
            r = run_replay(config_from_args(a, "replay"), a.file, o, stop)
        finally:
            if viz is not None:
                viz.stop()
        te = r["timing_error_us"]
        print(f"replayed {r['messages']} messages ({r['loops']} passes) in {r['wall_s']:.3f} s; timing error "
              f"p50 / p99 / max {te['p50'] or 0:.0f} / {te['p99'] or 0:.0f} / {te['max'] or 0:.0f} us, "
              f"{r['late_over_1ms']} over 1 ms")
    if a.json:
        try:
            with open(a.json, "w") as fh:
                json.dump(r, fh, indent=2, default=str)
        except OSError as exc:
            raise ConfigError(f"--json {a.json!r}: {exc.strerror}") from None


def main(argv: list[str] | None = None) -> int:
    # SIGINT / SIGTERM handlers first (before numpy, Pinocchio, zenoh: up to seconds of imports on a loaded
    # machine): a node interrupted while starting starts with its stop flag set and exits with status 0
    early = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: early.set())
    from teleop.clock import StopFlag, realtime_setup
    stop = StopFlag()
    if early.is_set():
        stop.set()
    from cbr.errors import CbrError
    p = _parser()
    a = p.parse_args(argv)
    from teleop.transport import config_from_args
    if a.command == "inspect":
        from teleop.tools.inspect import format_inspection, inspect_recording
        try:
            info = inspect_recording(a.file)
        except CbrError as exc:
            print(f"teleop inspect: error: {exc}", file=sys.stderr)
            return 2
        _emit(json.dumps(info) if a.json else format_inspection(info))
        return 0
    if a.command == "recover":
        from teleop.tools.recover import format_recovery, recover_recording
        try:
            r = recover_recording(a.file, a.out)
        except CbrError as exc:
            print(f"teleop recover: error: {exc}", file=sys.stderr)
            return 2
        _emit(json.dumps(r) if a.json else format_recovery(r))
        return 0
    realtime_setup({"record": "logger"}.get(a.command, a.command))
    try:
        if a.command == "replay":
            _replay(a, stop)
        elif a.command == "master":
            from teleop.nodes.master import options_from_args, run_master
            o = options_from_args(a)
            _result(run_master(config_from_args(a, "master"), None, o, stop))
        elif a.command == "slave":
            from teleop.nodes.slave import options_from_args, run_slave
            o = options_from_args(a)
            _result(run_slave(config_from_args(a, "slave"), None, o, stop))
        elif a.command == "plant":
            from teleop.nodes.plant import options_from_args, run_plant
            o = options_from_args(a)
            _result(run_plant(config_from_args(a, "plant"), None, o, stop))
        elif a.command == "record":
            from teleop.nodes.recorder import run_recorder
            session_params = dict(m.split("=", 1) if "=" in m else (m, "") for m in a.meta)
            if a.out is not None and not a.out.strip():
                print("teleop record: error: --out '': expected a file path", file=sys.stderr)
                return 2
            from teleop.nodes.recorder import READY_LINE
            _result(run_recorder(config_from_args(a, "logger"), None, a.robot, a.out, stop, session_params,
                                 on_ready=lambda: print(READY_LINE, flush=True)))
        elif a.command == "viz":
            from teleop.viz import options_from_args, run_viz
            o = options_from_args(a)
            _result(run_viz(config_from_args(a, "viz"), None, o, stop))
        elif a.command == "session":
            from teleop.session import SessionOptions, format_summary, run_session
            if not (0 < a.seconds <= 86400):
                print(f"teleop session: error: --seconds {a.seconds}: expected 0 < seconds <= 86400", file=sys.stderr)
                return 2
            if a.master == "keyboard":
                print("teleop session: error: --master keyboard needs the master in this terminal; run "
                      "`teleop master --master keyboard` next to `teleop session`'s slave and plant", file=sys.stderr)
                return 2
            if a.record == "":
                import cbr
                from teleop.nodes.recorder import default_recording_path
                a.record = str(default_recording_path(cbr.load_description(a.robot).name))
            o = SessionOptions(seconds=a.seconds, robot_file=a.robot, master=a.master, uncalibrated=a.uncalibrated,
                               record=a.record, summary_json=a.summary_json, viz=a.viz, tip_force_n=a.tip_force_n,
                               compensate=a.compensate)
            s = run_session(o, stop)
            print(format_summary(s))
            if a.summary_json:
                with open(a.summary_json, "w") as fh:
                    json.dump(s.to_dict(), fh, indent=2, default=str)
            bad = [n for n, c in s.exit_codes.items() if c != 0]
            if bad:
                print(f"teleop session: {', '.join(bad)} exited with errors", file=sys.stderr)
                return 1
    except CbrError as exc:
        print(f"teleop {a.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
