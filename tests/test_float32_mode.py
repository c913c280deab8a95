"""The float32 job of the suite: the tests marked ``float32_core`` (the cell solver, the
tangent and its predictor, the stability cases, the FE2 coupling, the rve floors) run
again in a subprocess under ``TAICHI_GEM_PRECISION=float32`` and must pass there; a test
may skip only through ``float64_only(reason)``, with its reason. CI runs the README's test
command, which runs this. The whole suite in float32, by hand:
``TAICHI_GEM_PRECISION=float32 .venv/bin/python -m pytest -q`` (docs/cell_solver.md,
"What float32 guarantees")."""

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from conftest import F64

ROOT = Path(__file__).resolve().parents[1]
LIMIT_S = 300  # the job's wall-time limit (about 45 s alone on two cores)


@pytest.mark.skipif(not F64, reason="the float32 job of the float64 suite: under "
                    "TAICHI_GEM_PRECISION=float32 the whole suite runs in float32 itself")
def test_the_float32_core_passes_in_float32(tmp_path):
    report = tmp_path / "float32.xml"
    env = dict(os.environ, TAICHI_GEM_PRECISION="float32")
    # -m float32_core selects neither this test nor anything else that starts the job
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "float32_core", "-p", "no:cacheprovider",
           f"--junitxml={report}", str(ROOT / "tests")]
    try:
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=LIMIT_S)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"the float32 job ran past {LIMIT_S} s:\n{(e.stdout or '')[-3000:]}")
    tail = (r.stdout + r.stderr)[-6000:]
    assert r.returncode == 0, f"the float32 job failed (exit {r.returncode}):\n{tail}"
    suite = ET.parse(report).getroot().find("testsuite")
    assert int(suite.get("tests")) >= 50 and int(suite.get("failures")) == 0 \
        and int(suite.get("errors")) == 0, (suite.attrib, tail)
    skips = [(case.get("name"), skip.get("message", ""))
             for case in suite.iter("testcase") for skip in case.iter("skipped")]
    unexplained = [s for s in skips if not s[1].startswith("float64 only: ")]
    assert not unexplained, f"float32 skips without a float64_only reason: {unexplained}"
