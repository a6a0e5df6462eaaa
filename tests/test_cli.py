"""The command-line layer: console commands, fast --help, argument validation, run folders.

The acceptance path of issue 13 runs the installed console scripts (``.venv/bin/sreach-*``,
installed by ``make venv``): ``sreach-train`` writes TensorBoard events and a small
``model.zip``; ``sreach-evaluate --policy RUN_DIR --json`` reuses the run's env, env kwargs
and shield and says so.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile

import pytest

from sreach_cli import evaluate as evaluate_cli
from sreach_cli import plot as plot_cli
from sreach_cli import train as train_cli

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
BIN = os.path.dirname(sys.executable)
ENV = "sreach_gym/CwhRendezvous-v0"
COMMANDS = ("demo", "train", "evaluate", "plot", "verify", "benchmark")
HEAVY = ("torch", "stable_baselines3", "sreach_gym", "safety_filters", "agents", "numpy")


def _command(name: str) -> str:
    path = os.path.join(BIN, f"sreach-{name}")
    assert os.path.exists(path), f"console script {path} missing: run `make venv` (pip install -e .)"
    return path


def test_help_parses_before_importing_the_heavy_stack():
    """--help of every command exits 0 without importing numpy, torch, SB3 or the packages."""
    code = (
        "import importlib, sys\n"
        f"for name in {COMMANDS!r}:\n"
        "    mod = importlib.import_module('sreach_cli.' + name)\n"
        "    try:\n"
        "        mod.main(['--help'])\n"
        "    except SystemExit as e:\n"
        "        assert e.code == 0, (name, e.code)\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "[]", proc.stdout[-500:]


@pytest.mark.parametrize("name", COMMANDS)
def test_console_scripts_and_script_wrappers_answer_help(name):
    for cmd in ([_command(name), "--help"], [sys.executable, os.path.join(ROOT, "scripts", f"{name}.py"), "--help"]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert proc.returncode == 0, (cmd, proc.stderr[-1000:])
        assert "usage:" in proc.stdout


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes: expected a positive integer, got 0"),
    (["--alpha", "1.5"], "--alpha: expected a number in (0, 1), got 1.5"),
    (["--env", "NoSuchEnv-v0"], "--env: unknown env id 'NoSuchEnv-v0'"),
    (["--env-kwargs", "[1, 2]"], "--env-kwargs: expected a JSON object"),
    (["--policy", "no/such/run"], "--policy: expected 'random', 'certified' or a run folder"),
    (["--shield", "none", "--alpha", "0.9"], "--alpha: shield settings given with --shield none"),
    (["--workers", "2"], "--workers: only used with --ray"),
])
def test_evaluate_bad_arguments_are_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        evaluate_cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: sreach-evaluate" in err and message in err, err


@pytest.mark.parametrize("argv, message", [
    (["--timesteps", "-5"], "--timesteps: expected a positive integer, got -5"),
    (["--env", "sreach_gym/CwhRendezvou-v0"], "did you mean sreach_gym/CwhRendezvous-v0"),
    (["--shield", "chance-closed"], "invalid choice: 'chance-closed'"),
])
def test_train_bad_arguments_are_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        train_cli.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_train_and_evaluate_share_defaults():
    train_args = train_cli.build_parser().parse_args([])
    eval_parser = evaluate_cli.build_parser()
    assert train_args.env == "sreach_gym/CwhRendezvous-v0" and train_args.shield == "chance-open"
    assert train_args.seed == eval_parser.parse_args([]).seed == 0
    # evaluate leaves env and shield open (the run's, else the same defaults)
    args = eval_parser.parse_args([])
    setup = evaluate_cli.resolve_setup(eval_parser, args)
    assert setup["env_id"] == train_args.env and setup["shield"] == {"method": train_args.shield}
    assert setup["sources"] == {"env_id": "default", "env_kwargs": "default", "shield": "default"}
    assert args.deterministic is True and eval_parser.parse_args(["--stochastic"]).deterministic is False
    for text in (train_cli.__doc__, evaluate_cli.__doc__):
        assert "chance-open" in text and "sreach_gym/CwhRendezvous-v0" in text


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """``sreach-train`` (the console script) for 2048 steps on CWH variant P2."""
    d = tmp_path_factory.mktemp("cli") / "run"
    cmd = [_command("train"), "--env", ENV, "--timesteps", "2048", "--log-dir", str(d),
           "--env-kwargs", '{"variant": "P2"}', "--no-progress", "--plot"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=str(d.parent))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"sreach-evaluate --policy {d}" in proc.stdout
    return d


def test_train_writes_tensorboard_and_a_small_model(run_dir):
    events = [f for f in os.listdir(run_dir) if f.startswith("events.out.tfevents")]
    assert events, os.listdir(run_dir)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("shield/certificate", "shield/budget", "shield/intervention_rate", "shield/solve_ms",
                "safety/safety_rate", "safety/episode_return", "rollout/ep_rew_mean"):
        assert tag in tags, (tag, sorted(tags))
    model = run_dir / "model.zip"
    assert model.stat().st_size < 500_000, model.stat().st_size
    with zipfile.ZipFile(model) as z:
        data = json.loads(z.read("data"))
    assert "shield_metrics" not in data
    run = json.loads((run_dir / "run.json").read_text())
    assert run["env_id"] == ENV and run["env_kwargs"] == {"variant": "P2"} and run["algo"] == "ppo"
    assert run["seed"] == 0 and run["shield"]["method"] == "chance-open" and "alpha" in run["shield"]
    assert run["device"] in ("cpu", "cuda") and run["training_actions"] == "stochastic"
    assert (run_dir / "learning_curves.png").stat().st_size > 10_000


def test_evaluate_run_dir_uses_run_json(run_dir):
    proc = subprocess.run([_command("evaluate"), "--policy", str(run_dir), "--episodes", "50", "--json"],
                          capture_output=True, text=True, timeout=300, cwd=str(run_dir))
    assert proc.returncode == 0, proc.stderr[-3000:]
    d = json.loads(proc.stdout)
    assert d["env_id"] == ENV and d["env_kwargs"] == {"variant": "P2"}
    assert d["sources"] == {"env_id": "run.json", "env_kwargs": "run.json", "shield": "run.json"}
    run = json.loads((run_dir / "run.json").read_text())
    assert d["shield_settings"] == run["shield"] and d["deterministic"] is True and d["episodes"] == 50
    assert d["certificate_mean"] is not None and not d["guarantee_violated"]
    assert "env kwargs {\"variant\": \"P2\"}  [run.json]" in proc.stderr  # says what it used
    assert len((run_dir / "evaluations.jsonl").read_text().splitlines()) >= 1


def test_evaluate_refuses_an_env_the_model_does_not_fit(run_dir, capsys):
    with pytest.raises(SystemExit) as exc:
        evaluate_cli.main(["--policy", str(run_dir), "--env", "sreach_gym/ChainOfIntegrators-v0", "--episodes", "5"])
    assert exc.value.code == 2
    assert "the model expects observations of shape" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore:ShieldWrapper.*the start is not certified")  # P2 starts: expected
def test_plot_command_draws_learning_curves_and_safety(run_dir, tmp_path):
    assert evaluate_cli.main(["--policy", str(run_dir), "--episodes", "10", "--stochastic", "--no-progress",
                              "--plot", str(tmp_path / "row.png")]) == 0
    assert (tmp_path / "row.png").stat().st_size > 5_000
    assert plot_cli.main([str(run_dir), "--out", str(tmp_path)]) == 0
    for name in ("learning_curves.png", "safety.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    rows = [json.loads(line) for line in (run_dir / "evaluations.jsonl").read_text().splitlines()]
    assert [r["deterministic"] for r in rows][-1] is False
