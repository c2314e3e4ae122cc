"""The built wheel, installed into a fresh virtual environment outside the checkout, runs its own main job.

Nothing here may reach the checkout: the commands run in a temporary directory with a clean
environment (no PYTHONPATH), so robot descriptions, base URDFs and entry points must come from the
installed package data.  Dependencies come from the registry pip is configured with (its cache makes
the second install fast).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Generous: a cold pip cache downloads numpy, scipy, pin, zenoh, meshcat, mcap and matplotlib.
INSTALL_TIMEOUT_S = 900
COMMAND_TIMEOUT_S = 180


def run(cmd, cwd, env, timeout=COMMAND_TIMEOUT_S) -> subprocess.CompletedProcess:
    """Run ``cmd`` in its own process group; the whole group is killed on a timeout or an interrupt."""
    p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
    except BaseException:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        raise
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(bin directory of a fresh venv holding the wheel, a working directory outside the checkout, env)."""
    tmp = tmp_path_factory.mktemp("install")
    assert ROOT not in tmp.parents
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    wheels = tmp / "wheels"
    r = run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(ROOT)], tmp, env,
            INSTALL_TIMEOUT_S)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = wheels.glob("cbr-*.whl")
    venv = tmp / "venv"
    r = run([sys.executable, "-m", "venv", str(venv)], tmp, env)
    assert r.returncode == 0, r.stderr
    r = run([str(venv / "bin" / "pip"), "install", "-q", str(wheel)], tmp, env, INSTALL_TIMEOUT_S)
    assert r.returncode == 0, r.stderr[-2000:]
    work = tmp / "elsewhere"
    work.mkdir()
    return venv / "bin", work, env


def test_the_package_is_not_imported_from_the_checkout(installed):
    bin_, work, env = installed
    r = run([str(bin_ / "python"), "-c", "import cbr, teleop; print(cbr.__file__); print(teleop.__file__)"], work, env)
    assert r.returncode == 0, r.stderr
    for line in r.stdout.split():
        assert ROOT not in Path(line).parents and "site-packages" in line, line
    # cbr calibrate finds the pipeline's MCAP reader through the installed entry point
    r = run([str(bin_ / "python"), "-c", "from cbr.cli.calibrate import recording_reader; "
             "print(recording_reader(['a.mcap']).__module__)"], work, env)
    assert r.returncode == 0 and r.stdout.strip() == "teleop.recording.samples", r.stderr


def test_cbr_solve_and_kinematics_from_another_directory(installed):
    bin_, work, env = installed
    r = run([str(bin_ / "cbr"), "solve", "--json"], work, env)
    assert r.returncode == 0, r.stderr
    assert abs(json.loads(r.stdout)["f_N"][0] - 12.144) < 1e-3  # Table 3
    r = run([str(bin_ / "cbr"), "kinematics", "--robot", "xu-simaan-7.5mm", "--config", "60,15", "--json"], work, env)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["robot"] == "xu-simaan-7.5mm" and len(rep["q_m"]) == 1
    r = run([str(bin_ / "cbr"), "robots", "--json"], work, env)
    assert r.returncode == 0, r.stderr
    assert set(json.loads(r.stdout)) == {"xu-simaan-7.5mm", "simaan-4.2mm", "two-segment-4.2mm"}


def test_teleop_session_records_and_inspect_reads_it(installed):
    bin_, work, env = installed
    r = run([str(bin_ / "teleop"), "session", "--seconds", "3", "--record", "x.mcap"], work, env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (work / "x.mcap").is_file()
    r = run([str(bin_ / "teleop"), "inspect", "x.mcap", "--json"], work, env)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    counts = {k.rsplit("/", 2)[-2] + "/" + k.rsplit("/", 1)[-1]: v["count"] for k, v in info["topics"].items()}
    assert info["summary"] is True and counts["master/pose"] > 1000 and counts["plant/state"] > 2000, counts
