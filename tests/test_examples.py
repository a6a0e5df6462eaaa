"""Every script in ``examples/`` runs to completion (tiny budgets: ``--quick``)."""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
EXAMPLES = sorted(glob.glob(os.path.join(ROOT, "examples", "*.py")))
EXPECTED = {  # a line each example must print, and the files it must write
    "shielded_ppo.py": ("PPO behind the shield: safety", ()),
    "reach_set.py": ("vertices, area", ("reach_set.png",)),
    "forward_reachability.py": ("target capture: tau* =", ()),
    "own_system.py": ("CartEnv(my-cart): safe in", ()),
}


def test_examples_are_the_four_documented():
    assert sorted(os.path.basename(p) for p in EXAMPLES) == sorted(EXPECTED)


@pytest.mark.parametrize("path", EXAMPLES, ids=os.path.basename)
def test_example_runs(path, tmp_path):
    env = dict(os.environ, SREACH_EXAMPLES_OUT=str(tmp_path), MPLBACKEND="Agg")
    env.pop("SREACH_EXAMPLES_QUICK", None)  # --quick alone must make it quick
    proc = subprocess.run([sys.executable, path, "--quick"], cwd=str(tmp_path), env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line, files = EXPECTED[os.path.basename(path)]
    assert line in proc.stdout, proc.stdout[-2000:]
    for name in files:
        assert (tmp_path / name).stat().st_size > 5_000
    assert "guarantee violated: True" not in proc.stdout and "CERTIFICATE ABOVE" not in proc.stdout


def test_examples_refuse_unknown_arguments():
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "examples", "shielded_ppo.py"), "--quik"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "unrecognized arguments: --quik" in proc.stderr
