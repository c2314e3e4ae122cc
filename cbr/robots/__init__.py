"""The shipped robot descriptions (TOML) and base URDFs, as package data.

They are found through :mod:`importlib.resources`, so an installed wheel finds
them wherever it runs.  A robot is named by the ``name`` field of its file
(``xu-simaan-7.5mm``); :func:`resolve` turns a shipped name or a file path into
the path to read.  The loader and its validation: :mod:`cbr.description`.

>>> from cbr import robots
>>> "xu-simaan-7.5mm" in robots.shipped_robots()
True
"""

from __future__ import annotations

import functools
import tomllib
from importlib.resources import files
from pathlib import Path

from cbr.errors import ParameterError

__all__ = ["DEFAULT_ROBOT", "SHIPPED_BASES", "data_dir", "resolve", "shipped_base_urdf", "shipped_robots"]

#: The robot every command uses unless told otherwise: the paper's 7.5 mm single-segment robot.
DEFAULT_ROBOT = "xu-simaan-7.5mm"
#: Bases shipped in ``cbr/robots/base``: name -> (URDF file relative to :func:`data_dir`, attach frame).
SHIPPED_BASES = {"stage4": ("base/stage4.urdf", "cbr_mount"), "fixed": ("base/fixed.urdf", "cbr_mount")}


def data_dir() -> Path:
    """The directory holding the shipped files (a real directory: the package is installed unzipped)."""
    return Path(str(files(__name__)))


@functools.cache
def shipped_robots() -> dict[str, Path]:
    """Every shipped robot description: ``name -> path`` of its TOML file, sorted by name."""
    out = {}
    for p in sorted(data_dir().glob("*.toml")):
        with p.open("rb") as fh:
            name = tomllib.load(fh).get("name")
        if isinstance(name, str):
            out[name] = p
    return dict(sorted(out.items()))


def resolve(robot: str | Path) -> Path:
    """The file of ``robot``: a shipped robot's name, or a path to a description.

    A string that names a shipped robot wins over a file of that name in the
    working directory only when no such file exists.
    """
    if isinstance(robot, Path):
        return robot
    if not isinstance(robot, str) or not robot:
        raise ParameterError("robot", robot, "a shipped robot's name (" + ", ".join(shipped_robots())
                             + ") or the path of a robot description (.toml)")
    p = Path(robot)
    if robot in shipped_robots() and not p.exists():
        return shipped_robots()[robot]
    return p


def shipped_base_urdf(name: str = "stage4") -> tuple[Path, str]:
    """``(URDF path, attach frame)`` of a base shipped in ``cbr/robots/base``."""
    if name not in SHIPPED_BASES:
        raise ParameterError("base", name, "a shipped base: " + ", ".join(SHIPPED_BASES))
    rel, frame = SHIPPED_BASES[name]
    return data_dir() / rel, frame
