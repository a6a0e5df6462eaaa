"""Seed sweeps (``agents.sweep``, ``sreach-sweep``) with tiny budgets, real parts, no mocks.

- a serial sweep (CWH, PPO, shields none / auto, 2 seeds, 128 steps, 10 evaluation episodes,
  plus a configuration with a bad ``train`` keyword) writes the run folders, summary.json /
  summary.md with across-seed Student-t intervals, and both plots; the failing runs are
  reported with their error and the others finish;
- a rerun skips the finished runs (their files untouched) and retries only the failed ones;
- the same sweep on a real local Ray cluster (2 CPUs, loopback) gives the same summary, timing
  fields aside;
- a sweep interrupted by SIGINT (Ctrl-C) keeps its finished runs and the same command completes it;
- the command line: --help before the heavy imports, usage errors (exit 2, one line).
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from scipy import stats

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # a local Ray binds to 127.0.0.1 only

import ray  # noqa: E402

from agents.sweep import (  # noqa: E402
    ERROR_FILE,
    EVAL_FILE,
    SPEC_FILE,
    TIMING_KEYS,
    SweepConfig,
    is_complete,
    parse_seeds,
    summarize_sweep,
    sweep,
    sweep_grid,
    t_interval,
)
from sreach_cli import sweep as sweep_cli  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
ENV = "sreach_gym/CwhRendezvous-v0"
SEEDS = [0, 1]


def _configs():
    good = sweep_grid(ENV, "ppo", ["none", "auto"], timesteps=128, episodes=10)
    bad = SweepConfig(ENV, "ppo", None, timesteps=128, episodes=10, train_kwargs={"bogus_kwarg": 1})
    return good + [bad]


def _strip(obj):
    """The summary without its timing fields (they differ between two identical sweeps)."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sweep-serial"))
    seen = []
    summary = sweep(_configs(), SEEDS, out, progress=False, on_run=seen.append)
    return out, summary, seen




def _by_shield(summary):
    return {(c["config"]["shield"], bool(c["config"]["train_kwargs"])): c for c in summary["configurations"]}


def test_serial_sweep_writes_runs_summary_and_plots(serial):
    out, summary, seen = serial
    assert summary["runs_total"] == 6 and summary["runs_complete"] == 4 and summary["runs_failed"] == 2
    assert len(seen) == 6 and summary["invocation"]["executed"] == 6 and summary["invocation"]["skipped"] == 0
    for f in ("summary.json", "summary.md", "learning_curves.png", "safety_vs_return.png"):
        assert os.path.getsize(os.path.join(out, f)) > 0, f
    configs = _by_shield(summary)
    for shield in (None, "auto"):
        c = configs[(shield, False)]
        assert c["seeds"] == SEEDS and c["failed"] == [] and c["pending"] == []
        for r in c["runs"]:  # each run a folder like sreach-train's, plus the evaluation
            folder = os.path.join(out, r["run_dir"])
            assert is_complete(folder)
            names = os.listdir(folder)
            assert {"run.json", "model.zip", "vecnormalize.pkl", "episodes.csv", "progress.csv", EVAL_FILE} <= set(names)
            assert any(n.startswith("events.out.tfevents") for n in names)
            run = json.load(open(os.path.join(folder, "run.json")))
            assert run["format"] == 7 and run["seed"] == r["seed"] and run["total_timesteps"] == 128
            assert run["tensorboard_log"] == os.path.abspath(folder)  # not the staging folder
            with open(os.path.join(folder, "episodes.csv"), newline="") as f:
                eps = list(csv.DictReader(f))
            k = sum(float(e["episode_safe"]) == 0.0 for e in eps)  # the run.json count is the episodes' count
            assert run["training_episodes"] == len(eps) == r["training_episodes"] > 0
            assert run["training_violations"] == k == r["training_violations"]
            assert r["training_violation_rate"] == pytest.approx(k / len(eps))
            assert r["eval_episodes"] == 10 and 0.0 <= r["eval_safety"] <= 1.0
            if shield is None:
                assert r["training_violation_budget"] is None and r["training_guarantee_violated"] is None
                assert r["interventions_per_step"] is None and r["certificate_mean"] is None
            else:
                assert r["training_violation_budget"] == pytest.approx(0.2) and r["training_guarantee_violated"] is False
                assert r["certificate_mean"] == pytest.approx(0.8) and 0.0 <= r["interventions_per_step"] <= 1.0
        # the across-seed mean and its Student-t interval (clipped to [0, 1] for a rate)
        vals = [r["eval_return"] for r in c["runs"]]
        m = c["mean"]["eval_return"]
        half = stats.t.ppf(0.975, 1) * stats.tstd(vals) / math.sqrt(2)
        assert m["n"] == 2 and m["mean"] == pytest.approx(sum(vals) / 2)
        assert (m["ci_low"], m["ci_high"]) == pytest.approx((m["mean"] - half, m["mean"] + half))
        s = c["mean"]["eval_safety"]
        assert 0.0 <= s["ci_low"] <= s["mean"] <= s["ci_high"] <= 1.0
    assert configs[(None, False)]["mean"]["interventions_per_step"]["mean"] is None  # nothing intervenes
    text = open(os.path.join(out, "summary.md")).read()
    assert "Student-t" in text and "train viol." in text and "1 − α" in text
    assert json.load(open(os.path.join(out, "summary.json"))) == json.loads(json.dumps(summary, default=str))


def test_a_failing_run_is_reported_and_the_others_finish(serial):
    out, summary, seen = serial
    bad = _by_shield(summary)[(None, True)]
    assert bad["seeds"] == [] and bad["failed"] == SEEDS
    for r in bad["runs"]:
        assert r["status"] == "failed" and "bogus_kwarg" in r["error"]
        err = json.load(open(os.path.join(out, r["run_dir"], ERROR_FILE)))
        assert err["type"] == "TypeError" and "Traceback" in err["traceback"] and "bogus_kwarg" in err["traceback"]
    assert sorted(s["status"] for s in seen) == ["complete"] * 4 + ["failed"] * 2
    text = open(os.path.join(out, "summary.md")).read()
    assert "## Failed runs" in text and "bogus_kwarg" in text and ERROR_FILE in text
    assert not os.path.exists(os.path.join(out, ".staging"))


def test_a_rerun_skips_finished_runs_and_the_summary_is_rebuilt_from_the_folders(serial, capsys):
    out, summary, _ = serial
    stamps = {r["run_dir"]: os.stat(os.path.join(out, r["run_dir"], EVAL_FILE)).st_mtime_ns
              for c in summary["configurations"] for r in c["runs"] if r["status"] == "complete"}
    seen = []
    again = sweep(_configs(), SEEDS, out, progress=False, on_run=seen.append)
    assert sorted(s["name"].split("/")[0] for s in seen) == [_by_shield(summary)[(None, True)]["key"]] * 2  # the failed ones
    assert again["invocation"]["skipped"] == 4 and again["invocation"]["executed"] == 2
    assert stamps == {d: os.stat(os.path.join(out, d, EVAL_FILE)).st_mtime_ns for d in stamps}  # untouched
    assert _strip(again) == _strip(summary)
    assert _strip(summarize_sweep(out, write=False)) == _strip(summary)  # from the run folders alone
    assert sweep_cli.main(["--summary-only", "--out", out, "--no-plots"]) == 1  # failed runs: exit 1
    printed = capsys.readouterr().out
    assert "4 of 6 runs complete, 2 failed" in printed and "FAILED" in printed and "eval safety" in printed


def test_ray_sweep_gives_the_serial_summary(serial, ray_cluster, tmp_path):
    out, summary, _ = serial
    remote = sweep(_configs(), SEEDS, str(tmp_path), executor="ray", progress=False)
    assert remote["invocation"]["executor"] == "ray" and remote["runs_failed"] == 2
    assert _strip(remote) == _strip(summary)
    assert is_complete(str(tmp_path / _by_shield(remote)[("auto", False)]["runs"][0]["run_dir"]))


def test_an_interrupted_sweep_keeps_finished_runs_and_the_same_command_completes_it(tmp_path):
    out = str(tmp_path / "sweep")
    argv = ["--shield", "none", "--seeds", "0-5", "--timesteps", "64", "--episodes", "4", "--out", out,
            "--no-plots", "--no-progress"]
    key = sweep_grid(ENV, "ppo", "none", timesteps=64, episodes=4)[0].key
    proc = subprocess.Popen([sys.executable, "-m", "sreach_cli.sweep"] + argv, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    finished = []
    deadline = time.time() + 90
    while not finished and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
        finished = [s for s in range(6) if is_complete(os.path.join(out, key, f"seed{s}"))]
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    _, err = proc.communicate(timeout=60)
    assert finished, err[-2000:]
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "rerun the same command" in err
    kept = {s: os.stat(os.path.join(out, key, f"seed{s}", EVAL_FILE)).st_mtime_ns
            for s in range(6) if is_complete(os.path.join(out, key, f"seed{s}"))}
    assert set(finished) <= set(kept) and len(kept) < 6
    partial = json.load(open(os.path.join(out, "summary.json")))
    assert partial["runs_complete"] == len(kept) and partial["runs_pending"] == 6 - len(kept)
    assert "## Pending runs" in open(os.path.join(out, "summary.md")).read()
    assert sweep_cli.main(argv) == 0  # the same command completes it
    done = json.load(open(os.path.join(out, "summary.json")))
    assert done["runs_complete"] == 6 and done["runs_pending"] == 0 and done["invocation"]["skipped"] == len(kept)
    assert kept == {s: os.stat(os.path.join(out, key, f"seed{s}", EVAL_FILE)).st_mtime_ns for s in kept}
    assert all(json.load(open(os.path.join(out, key, f"seed{s}", SPEC_FILE)))["seed"] == s for s in range(6))


def test_t_interval_and_seed_lists():
    one = t_interval([0.7])
    assert one["mean"] == 0.7 and one["ci_low"] is None and one["n"] == 1  # one seed: the value, no interval
    three = t_interval([1.0, 2.0, None, 4.0, float("nan")])
    half = stats.t.ppf(0.975, 2) * stats.tstd([1, 2, 4]) / math.sqrt(3)
    assert three["n"] == 3 and (three["ci_low"], three["ci_high"]) == pytest.approx((7 / 3 - half, 7 / 3 + half))
    assert t_interval([0.9, 1.0], bounds=(0.0, 1.0))["ci_high"] == 1.0
    assert t_interval([])["mean"] is None
    import agents

    assert agents.run_sweep is sweep and agents.SweepConfig is SweepConfig  # the agents function
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("0,3,7") == [0, 3, 7] and parse_seeds("5,0-1") == [0, 1, 5]
    for bad in ("3-1", "a", "1,,2"):
        with pytest.raises(ValueError, match="seeds"):
            parse_seeds(bad)
    with pytest.raises(ValueError, match="needs a shield"):
        sweep_grid(ENV, "ppo", "none+aware")
    aware = sweep_grid(ENV, "ppo", "auto+aware")[0]
    assert aware.aware and (aware.intervention_penalty, aware.intervention_cost) == (1.0, 0.1)
    assert "aware" in aware.key and "shield-aware" in aware.label


def test_command_line_parses_before_the_heavy_imports_and_refuses_bad_input():
    code = ("import sys\nfrom sreach_cli import sweep\n"
            "try:\n    sweep.main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
            "print(sorted(m for m in ('torch', 'stable_baselines3', 'numpy', 'agents', 'ray') if m in sys.modules))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0 and proc.stdout.strip().splitlines()[-1] == "[]", proc.stderr[-2000:]
    text = open(os.path.join(ROOT, "pyproject.toml")).read()  # declared, and installed in the venv
    assert re.search(r'^sreach-sweep = "sreach_cli\.sweep:main"$', text, re.M)
    for cmd in ([os.path.join(os.path.dirname(sys.executable), "sreach-sweep"), "--help"],
                [sys.executable, os.path.join(ROOT, "scripts", "sweep.py"), "--help"]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert proc.returncode == 0 and "usage: sreach-sweep" in proc.stdout, proc.stderr[-1000:]
    cases = [(["--algo", "ppo,dqn"], "valid: ppo, sac, ppo-lagrangian"),
             (["--shield", "none,magic"], "valid: none, auto, chance-open, chance-affine"),
             (["--shield", "none+aware"], "unknown shield 'none+aware'"),
             (["--seeds", "5-2"], "expected a range like 0-9"),
             (["--intervention-cost", "0.2"], "only used by shield-aware entries"),
             (["--shield", "none", "--reset-budget", "plan"], "shield settings given with --shield none"),
             (["--workers", "2"], "only used with --ray"),
             (["--env", "sreach_gym/Nope-v0"], "unknown env id")]
    for argv, message in cases:
        proc = subprocess.run([sys.executable, "-m", "sreach_cli.sweep"] + argv, capture_output=True, text=True,
                              timeout=60, cwd=ROOT)
        assert proc.returncode == 2, (argv, proc.stderr[-500:])
        last = proc.stderr.strip().splitlines()[-1]
        assert message in last and "Traceback" not in proc.stderr, (argv, last)
