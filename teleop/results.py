"""The one machine-readable line a node prints on stdout when it exits: ``TELEOP_RESULT {json}``.

``teleop session`` starts each node as a process and reads its result from
this line (:func:`parse_result`); a node writes it with :func:`print_result`.
"""

from __future__ import annotations

import json
from typing import Iterable

__all__ = ["RESULT_PREFIX", "format_result", "parse_result", "print_result"]

RESULT_PREFIX = "TELEOP_RESULT "


def format_result(d: dict) -> str:
    """The result line of ``d`` (values JSON cannot hold are written as strings); adds ``published_total``."""
    pub = d.get("published", {})
    d["published_total"] = sum(pub.values()) if isinstance(pub, dict) else int(pub)
    return RESULT_PREFIX + json.dumps(d, default=str)


def print_result(d: dict) -> None:
    """Print the result line of ``d`` on stdout."""
    print(format_result(d), flush=True)


def parse_result(lines: str | Iterable[str]) -> dict:
    """The last result line among ``lines`` (a text or its lines) as a dict; {} when there is none or it is damaged."""
    seq = lines.splitlines() if isinstance(lines, str) else list(lines)
    for line in reversed(seq):
        if line.startswith(RESULT_PREFIX):
            try:
                return json.loads(line[len(RESULT_PREFIX):])
            except ValueError:
                return {}
    return {}
