"""Zenoh sessions for the nodes: configuration, key expressions, the one publish path.

Defaults (no router to install): peer mode, multicast scouting **off**, every
socket bound to ``127.0.0.1``.  Standalone nodes find each other through
fixed loopback ports (``DEFAULT_PORTS``): each node listens on its own port
and connects to the others' (zenoh retries a connection until the peer
appears).  ``--listen`` / ``--connect`` replace those endpoints (e.g. a
router's ``tcp/10.0.0.2:7447``, which is also how another address than
127.0.0.1 is named), and ``--zenoh-config FILE`` starts from a standard zenoh
JSON5 configuration file (its own ``mode``, endpoints, scouting ... are kept
unless an option overrides them).

Key expressions are ``cbr/<robot>/<topic>`` (``key_prefix``); a logger
subscribes to ``cbr/<robot>/**``.  Every message a node sends goes through
:meth:`Node.publish`, which counts it per topic and calls the node's taps (a
hook for in-process recording).
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import threading
import time
from pathlib import Path
from typing import Callable, Iterable

import zenoh

from teleop.errors import ConfigError, TransportError

__all__ = [
    "DEFAULT_PORTS",
    "LOOPBACK",
    "TOPIC_MASTER",
    "TOPIC_Q_CMD",
    "TOPIC_BASE_CMD",
    "TOPIC_STATUS",
    "TOPIC_STATE",
    "TOPIC_TRACKER",
    "TOPIC_LOAD",
    "TOPICS",
    "key_prefix",
    "free_port",
    "loopback_endpoint",
    "make_config",
    "open_session",
    "add_transport_args",
    "config_from_args",
    "Node",
    "Inbox",
    "INBOX_CAPACITY",
]

LOOPBACK = "127.0.0.1"
#: Loopback ports of standalone nodes (each listens on its own and connects to the others).
DEFAULT_PORTS = {"master": 7451, "slave": 7452, "plant": 7453, "monitor": 7454}

TOPIC_MASTER = "master/pose"
TOPIC_Q_CMD = "slave/q_cmd"
TOPIC_BASE_CMD = "slave/base_cmd"
TOPIC_STATUS = "slave/status"
TOPIC_STATE = "plant/state"
TOPIC_TRACKER = "plant/tracker"
TOPIC_LOAD = "plant/load"  # only with a simulated tip load (teleop plant --tip-force-n / --contact-plane-mm)
TOPICS = (TOPIC_MASTER, TOPIC_Q_CMD, TOPIC_BASE_CMD, TOPIC_STATUS, TOPIC_STATE, TOPIC_TRACKER, TOPIC_LOAD)

_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|unixsock-stream)/.+$")


def key_prefix(robot_name: str) -> str:
    """``cbr/<robot>`` with characters outside ``[A-Za-z0-9_.-]`` replaced by ``_``."""
    return "cbr/" + re.sub(r"[^A-Za-z0-9_.\-]", "_", robot_name)


def free_port() -> int:
    """A currently free TCP port on 127.0.0.1 (tests and ``teleop session``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    return f"tcp/{LOOPBACK}:{int(port)}"


def _check_endpoints(name: str, endpoints: Iterable[str]) -> list[str]:
    out = []
    for e in endpoints:
        if not isinstance(e, str) or not _ENDPOINT.match(e):
            raise ConfigError(f"{name} endpoint {e!r}: expected <proto>/<address>:<port>, e.g. tcp/127.0.0.1:7447")
        out.append(e)
    return out


def make_config(listen: Iterable[str] | None = None, connect: Iterable[str] | None = None,
                config_file: str | Path | None = None) -> zenoh.Config:
    """A zenoh config: peer mode, multicast scouting off, the given endpoints (see the module docstring).

    With ``config_file`` the file is the starting point and only the given
    endpoints are overridden.
    """
    try:
        if config_file is not None:
            p = Path(config_file)
            if not p.is_file():
                raise ConfigError(f"zenoh config file {str(p)!r} does not exist")
            cfg = zenoh.Config.from_file(str(p))
        else:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", json.dumps("peer"))
            cfg.insert_json5("scouting/multicast/enabled", "false")
            # low-latency unicast transport (no batching pipeline, no QoS priorities, which the nodes do
            # not use): ~35 us less one-way on loopback; a peer or router without it negotiates the
            # normal transport, so mixed deployments still connect
            cfg.insert_json5("transport/unicast/lowlatency", "true")
            cfg.insert_json5("transport/unicast/qos/enabled", "false")
            if listen is None:
                listen = []
            if connect is None:
                connect = []
        if listen is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(_check_endpoints("listen", listen)))
        if connect is not None:
            cfg.insert_json5("connect/endpoints", json.dumps(_check_endpoints("connect", connect)))
    except ConfigError:
        raise
    except zenoh.ZError as exc:
        raise ConfigError(f"invalid zenoh configuration: {exc}") from None
    return cfg


def open_session(cfg: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot open a zenoh session: {exc}") from None


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    """The options every node shares (like zenoh-python's examples)."""
    g = parser.add_argument_group("transport (zenoh)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable); default tcp/127.0.0.1:<the node's port>")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to (repeatable), e.g. a zenoh router; "
                        "default the other nodes' loopback ports")
    g.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 configuration file to start from")


def config_from_args(args: argparse.Namespace, node: str) -> zenoh.Config:
    """The node's zenoh config from the shared options; defaults are the loopback ports of DEFAULT_PORTS."""
    listen, connect = args.listen, args.connect
    if args.zenoh_config is None:
        if listen is None:
            listen = [loopback_endpoint(DEFAULT_PORTS[node])] if node in DEFAULT_PORTS else []
        if connect is None:
            connect = [loopback_endpoint(p) for n, p in DEFAULT_PORTS.items() if n != node]
    return make_config(listen, connect, args.zenoh_config)


#: Default ring size of an :class:`Inbox` (samples): seconds of any topic here at its drain rate.
INBOX_CAPACITY = 8192


class Inbox:
    """A subscriber whose samples wait in zenoh's ring buffer until a node's own thread drains them.

    A Python callback costs a thread wake-up and a GIL hand-over per sample (zenoh-python runs
    callbacks on a thread of its own): at 1-3 kHz on two cores that is the largest CPU cost of a
    node and it preempts the 1 kHz loops.  Draining a ring from the loop (or a low-rate poll) costs
    about 1 us per sample, no wake-ups.  The ring never blocks zenoh: when full, the oldest samples
    are dropped (``capacity`` must cover the traffic between two drains; drops show as sequence gaps).
    Arrival order is kept across every key the subscription matches.
    """

    def __init__(self, subscriber: zenoh.Subscriber, with_keys: bool):
        self._sub = subscriber
        self._with_keys = with_keys

    def drain(self, limit: int = 1 << 30) -> list:
        """Every waiting sample (at most ``limit``), oldest first: payloads, or ``(key, payload)`` pairs."""
        out = []
        recv = self._sub.try_recv
        keys = self._with_keys
        while len(out) < limit:
            smp = recv()
            if smp is None:
                break
            out.append((str(smp.key_expr), smp.payload.to_bytes()) if keys else smp.payload.to_bytes())
        return out


class Node:
    """A node's zenoh session, its key prefix and its publishers; the one path every message takes out."""

    def __init__(self, session: zenoh.Session, prefix: str, name: str):
        self.session, self.prefix, self.name = session, prefix, name
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self.published: dict[str, int] = {}
        #: Called as ``tap(key, payload)`` after every publish (recording hook).
        self.taps: list[Callable[[str, bytes], None]] = []
        self._closed = threading.Event()

    def key(self, topic: str) -> str:
        return f"{self.prefix}/{topic}"

    def declare(self, topic: str, express: bool = True, drop: bool = True) -> None:
        """Declare the publisher of ``topic`` (low-latency ``express``; drop rather than block when congested)."""
        cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
        self._publishers[topic] = self.session.declare_publisher(self.key(topic), express=express,
                                                                 congestion_control=cc)
        self.published.setdefault(topic, 0)

    def wait_matched(self, topic: str, timeout_s: float, stop=None) -> bool:
        """Wait until ``topic``'s publisher has a matching subscriber (or the timeout / stop)."""
        pub = self._publishers[topic]
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end and not (stop is not None and stop.is_set()):
            if pub.matching_status.matching:
                return True
            time.sleep(0.01)
        return False

    def publish(self, topic: str, payload: bytes) -> None:
        pub = self._publishers.get(topic)
        if pub is None:
            self.declare(topic)
            pub = self._publishers[topic]
        pub.put(payload)
        self.published[topic] += 1
        for tap in self.taps:
            tap(self.key(topic), payload)

    def publish_reliable(self, topic: str, payload: bytes) -> None:
        """Publish one message that waits for room rather than being dropped (a node's final status), outside
        the declared publisher: zenoh's messages of one priority share a pipeline, so a blocking publisher
        used in a loop would let one slow subscriber stall every other message of the node."""
        self.session.put(self.key(topic), payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self.published[topic] = self.published.get(topic, 0) + 1
        for tap in self.taps:
            tap(self.key(topic), payload)

    def subscribe(self, topic: str, callback: Callable[[bytes, int], None]) -> None:
        """``callback(payload, t_receive_ns)`` from zenoh's thread for every sample on ``topic`` (may be a wildcard)."""
        def _cb(sample: zenoh.Sample) -> None:
            callback(sample.payload.to_bytes(), time.monotonic_ns())

        self._subscribers.append(self.session.declare_subscriber(self.key(topic), _cb))

    def subscribe_keys(self, topic: str, callback: Callable[[str, bytes, int], None]) -> None:
        """As :meth:`subscribe` with the sample's key expression: ``callback(key, payload, t_receive_ns)``."""
        def _cb(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic_ns())

        self._subscribers.append(self.session.declare_subscriber(self.key(topic), _cb))

    def inbox(self, topic: str, capacity: int = INBOX_CAPACITY, with_keys: bool = False) -> Inbox:
        """Subscribe ``topic`` (may be a wildcard) into a ring buffer drained by :meth:`Inbox.drain`."""
        sub = self.session.declare_subscriber(self.key(topic), zenoh.handlers.RingChannel(int(capacity)))
        self._subscribers.append(sub)
        return Inbox(sub, with_keys)

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        for s in self._subscribers:
            s.undeclare()
        for p in self._publishers.values():
            p.undeclare()
        self.session.close()
