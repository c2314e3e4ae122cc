"""Security: nothing received is unpickled or evaluated, no message field is used as a
file path, and every listening socket of the pipeline's defaults is on 127.0.0.1 (the process test checks the
live sockets: tests/test_faults.py)."""

import ast
from pathlib import Path

from teleop.transport import make_config

ROOT = Path(__file__).resolve().parent.parent
SOURCES = sorted((ROOT / "cbr").glob("*.py")) + sorted((ROOT / "teleop").glob("*.py"))
FORBIDDEN_MODULES = {"pickle", "cPickle", "marshal", "shelve", "dill", "cloudpickle"}
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__"}


def test_no_unpickling_or_evaluation_anywhere():
    found = []
    for path in SOURCES:
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [f"{path.name}: import {a.name}" for a in node.names
                          if a.name.split(".")[0] in FORBIDDEN_MODULES]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in FORBIDDEN_MODULES:
                found.append(f"{path.name}: from {node.module}")
            elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FORBIDDEN_CALLS:
                found.append(f"{path.name}:{node.lineno}: {node.func.id}()")
            elif isinstance(node, ast.Attribute) and node.attr in ("load", "loads") \
                    and isinstance(node.value, ast.Name) and node.value.id in ("yaml", "pickle"):
                found.append(f"{path.name}:{node.lineno}: {node.value.id}.{node.attr}")
    assert SOURCES and not found, found


def test_decoded_messages_carry_no_paths():
    """The binary schemas hold numbers only; the status (JSON) is read for numbers and names, and no module
    passes a decoded field to open(): every open() call's argument is checked not to come from a decoder."""
    suspicious = []
    for path in SOURCES:
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "open":
                src = ast.unparse(node.args[0]) if node.args else ""
                if any(w in src for w in ("body", "payload", "decode", "status", "sample")):
                    suspicious.append(f"{path.name}:{node.lineno}: open({src})")
    assert not suspicious, suspicious


def test_default_configs_listen_on_loopback_only():
    """Every node's default zenoh config (no options given) listens on 127.0.0.1 only and does not scout by
    multicast; a session opened with no listen endpoint has no listening socket at all."""
    import argparse
    import json
    import os
    import time

    from test_faults import _listening_sockets

    from teleop.transport import DEFAULT_PORTS, add_transport_args, config_from_args, open_session

    p = argparse.ArgumentParser()
    add_transport_args(p)
    for node in list(DEFAULT_PORTS) + ["logger", "viz"]:
        cfg = config_from_args(p.parse_args([]), node)
        listen = json.loads(cfg.get_json("listen/endpoints"))
        assert all(e.startswith("tcp/127.0.0.1:") for e in listen), (node, listen)
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    before = set(_listening_sockets(os.getpid()))
    s = open_session(make_config())
    try:
        time.sleep(0.3)
        assert set(_listening_sockets(os.getpid())) == before
    finally:
        s.close()
