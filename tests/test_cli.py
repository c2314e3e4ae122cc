"""`cbr solve` as a user runs it: a real subprocess through the installed console script."""

import json
import math
import os
import shutil
import subprocess
import sys

import pytest
from test_subsegment import TABLE3, TABLE4

CBR = shutil.which("cbr") or os.path.join(os.path.dirname(sys.executable), "cbr")


def run(*args, check=True):
    proc = subprocess.run([CBR, *args], capture_output=True, text=True, timeout=120)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_json_mode1_has_the_fields_and_table3():
    rep = json.loads(run("solve", "--json").stdout)
    for key in ("f_N", "phi_rad", "m_Nm", "L_s_m"):
        assert len(rep[key]) == 4
    assert len(rep["q_m"]) == 3 and len(rep["tip_m"]) == 3
    assert rep["alpha_rad"] == pytest.approx(math.radians(30))
    assert [round(v, 3) for v in rep["f_N"]] == TABLE3["f"]
    assert [round(v * 1e3, 3) for v in rep["L_s_m"]] == TABLE3["L"]


def test_table_mode2_prints_table4_values():
    out = run("solve", "--mode", "2").stdout
    for j, name in enumerate(["1", "2", "3", "p"]):
        assert f"f_{name} = {TABLE4['f'][j]:.3f}" in out
        assert f"L_s{name} = {TABLE4['L'][j]:.3f}" in out


def test_options_change_the_model(tmp_path):
    base = json.loads(run("solve", "--json").stdout)
    other = json.loads(run("solve", "--json", "--alpha-deg", "25", "--delta-deg", "100",
                           "--subsegments", "2", "--subsegment-length-mm", "25,27",
                           "--pitch-radius-mm", "2.5", "--youngs-modulus-gpa", "60,62,64,66",
                           "--outer-diameter-mm", "0.9", "--inner-diameter-mm", "0.6",
                           "--f-user", "4,4,4,6", "--weights", "1,1,1,2").stdout)
    assert len(other["subsegments"]) == 2
    assert other["alpha_per_subsegment_rad"][0] == pytest.approx(math.radians(25))
    assert other["f_N"] != base["f_N"]
    assert max(s["max_constraint_residual"] for s in other["subsegments"]) < 1e-10


def test_plot_is_written(tmp_path):
    path = tmp_path / "shape.png"
    run("solve", "--plot", str(path))
    assert path.stat().st_size > 10_000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args, word",
    [
        (["--alpha-deg", "-5"], "--alpha-deg"),
        (["--alpha-deg", "nan"], "--alpha-deg"),
        (["--inner-diameter-mm", "1.0"], "--inner-diameter-mm"),
        (["--pitch-radius-mm", "0"], "--pitch-radius-mm"),
        (["--youngs-modulus-gpa", "-1"], "--youngs-modulus-gpa"),
        (["--weights", "1,2"], "--weights"),
        (["--weights", "-1,0,0,0"], "--weights"),
        (["--subsegments", "2", "--subsegment-length-mm", "20,-1"], "--subsegment-length-mm"),
        (["--alpha-deg", "85"], "folds"),
        (["--no-such-option"], "unrecognized"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, word):
    proc = run("solve", *args, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert word in lines[0]
    assert "Traceback" not in proc.stderr
