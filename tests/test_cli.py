"""The command-line layer: console commands, fast --help, argument validation, run folders.

The acceptance path of issue 13 runs the installed console scripts (``.venv/bin/sreach-*``,
installed by ``make venv``): ``sreach-train`` writes TensorBoard events and a small
``model.zip``; ``sreach-evaluate --policy RUN_DIR --json`` reuses the run's env, env kwargs
and shield and says so.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import zipfile

import pytest

from sreach_cli import benchmark as benchmark_cli
from sreach_cli import evaluate as evaluate_cli
from sreach_cli import plot as plot_cli
from sreach_cli import train as train_cli
from sreach_cli import verify as verify_cli

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
BIN = os.path.dirname(sys.executable)
ENV = "sreach_gym/CwhRendezvous-v0"
COMMANDS = ("demo", "train", "evaluate", "plot", "verify", "benchmark", "sweep")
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
    # the training-time safety line: k of n episodes, the mean b_0 (P2: a few starts uncertified), within it
    assert re.search(r"safety during training: \d+ of \d+ episodes left the tube \(0\.\d+\), budget 0\.\d+ "
                     r"\(the shield's mean b_0\): within it", proc.stdout), proc.stdout
    return d


def test_train_writes_tensorboard_and_a_small_model(run_dir):
    events = [f for f in os.listdir(run_dir) if f.startswith("events.out.tfevents")]
    assert events, os.listdir(run_dir)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("shield/certificate", "shield/budget", "shield/intervention_rate", "shield/solve_ms",
                "safety/safety_rate", "safety/episode_return", "rollout/ep_rew_mean",
                "safety/training_violation_rate"):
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


# ------------------------------------------------------------------ issue [P]: a new user's rough edges
def _usage_error(main, argv, capsys) -> str:
    """The one-line message of an argparse-style usage error (exit status 2)."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    return err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, message", [
    (["--problem-kwargs", '{"n": 2}'], "sreach-verify: error: --problem-kwargs: cwh: unknown keyword(s) ['n']; "
                                        "valid keywords: ['celestial_mass', 'chief_mass', 'dim', "),
    (["--problem-kwargs", '{"horizn": 9}'], "(did you mean 'horizon'?)"),
    (["--problem-kwargs", '{"variant": "P9"}'], "--problem-kwargs: cwh: variant: expected 'P1' or 'P2', got 'P9'"),
    (["--init-set", '{"5": 0}'], "--init-set: index 5 is outside the state; expected state indices 0..3 of cwh-4d-P1"),
    (["--init-set", '{"vx": 0}'], "--init-set: key 'vx' is not a state index"),
    (["--init-set", '{"2": "fast"}'], "--init-set: the value of index 2 must be a finite number, got 'fast'"),
    (["--problem", "double-integrator", "--alpha", "0.4"], "--method chance-open: alpha: chance-open needs alpha >= 0.5"),
    (["--dims", "0", "7"], "--dims: expected two distinct state indices 0..3 of cwh-4d-P1, got [0, 7]"),
])
def test_verify_bad_problem_arguments_are_usage_errors_naming_the_valid_ones(argv, message, capsys, tmp_path):
    assert message in _usage_error(verify_cli.main, argv + ["--out", str(tmp_path)], capsys)
    assert not list(tmp_path.iterdir())  # nothing computed, nothing written


def test_verify_explains_an_empty_set_and_its_help_example_is_not_empty(tmp_path, capsys):
    common = ["--problem", "chain", "--method", "lag-under", "--alpha", "0.8", "--out", str(tmp_path)]
    assert verify_cli.main(common + ["--problem-kwargs", '{"n": 2}']) == 0
    out = capsys.readouterr().out
    assert "EMPTY SET: lag-under: empty at step t = 2 of N = 5: " in out, out
    summary = json.loads((tmp_path / "chain_lag-under.json").read_text())
    assert summary["status"] == "empty" and summary["message"].startswith("lag-under: empty at step t = 2")
    example = next(line.split("sreach-verify ", 1)[1] for line in verify_cli.__doc__.splitlines()
                   if "lag-under --alpha 0.8" in line and "noise_var" in line)  # the help's example
    import shlex

    assert verify_cli.main(shlex.split(example) + ["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "EMPTY SET" not in out and json.loads((tmp_path / "chain_lag-under.json").read_text())["vertices"] > 0
    assert "seconds                  " in out and "seconds                  0." in out  # rounded for display


@pytest.mark.parametrize("main, argv, message", [
    (train_cli.main, ["--env-kwargs", '{"variant": "P9"}'],
     "sreach-train: error: --env-kwargs: sreach_gym/CwhRendezvous-v0: variant: expected 'P1' or 'P2', got 'P9'"),
    (train_cli.main, ["--env-kwargs", '{"foo": 1}'],
     "sreach-train: error: --env-kwargs: sreach_gym/CwhRendezvous-v0: unknown keyword(s) ['foo']; valid keywords: "),
    (evaluate_cli.main, ["--env-kwargs", '{"foo": 1}'],
     "--env-kwargs: sreach_gym/CwhRendezvous-v0: unknown keyword(s) ['foo']; valid keywords: "),
    (evaluate_cli.main, ["--env", "sreach_gym/ChainOfIntegrators-v0", "--env-kwargs", '{"n": 3}'],
     "--env-kwargs: sreach_gym/ChainOfIntegrators-v0: unknown keyword(s) ['n']; valid keywords: ["),
])
def test_bad_env_kwargs_are_usage_errors_that_name_the_env(main, argv, message, capsys):
    line = _usage_error(main, argv + ["--log-dir", "/nonexistent/x"] if main is train_cli.main else argv, capsys)
    assert message in line and "ReachEnv" not in line and "was raised from the environment creator" not in line


def test_certified_policy_runs_alone_and_numbers_are_rounded_for_display(capsys):
    parser = evaluate_cli.build_parser()
    setup = evaluate_cli.resolve_setup(parser, parser.parse_args(["--policy", "certified"]))
    assert setup["shield"] is None and setup["sources"]["shield"] == "default for --policy certified"
    behind = evaluate_cli.resolve_setup(parser, parser.parse_args(["--policy", "certified", "--shield", "chance-open"]))
    assert behind["shield"] == {"method": "chance-open"}
    assert "--policy certified runs without a shield" in _usage_error(
        evaluate_cli.main, ["--policy", "certified", "--alpha", "0.9"], capsys)
    assert evaluate_cli.main(["--policy", "certified", "--episodes", "5", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "shield     none  [default for --policy certified]" in out
    values = {line.split()[0]: line.split(None, 1)[1] for line in out.splitlines() if line.startswith("certificate_")}
    assert all(len(v.split(".")[-1]) <= 4 for v in values.values()), values  # 4 decimals at most
    assert evaluate_cli.shown(0.7999999999999999) == 0.8 and evaluate_cli.shown({"a": 0.19999999999999996}) == {"a": 0.2}


def test_plot_keeps_one_row_per_evaluation_with_short_labels(tmp_path):
    """Re-evaluating replaces a row (no duplicates), labels carry the run folder's name (not an
    absolute path) and the algorithm (PPO-Lagrangian, not PPO), unshielded runs get no empty
    interventions panel, and λ is drawn (issue [P])."""
    from sreach_cli import plots

    def record(policy, det=True, seed=0, rate=0.5):
        return {"env_id": ENV, "env_kwargs": {}, "policy": policy, "shield": "none", "shield_settings": None,
                "deterministic": det, "episodes": 10, "seed": seed, "confidence": 0.95, "safety_rate": rate,
                "safety_ci_low": max(0.0, rate - 0.2), "safety_ci_high": min(1.0, rate + 0.2),
                "certificate_mean": None, "guarantee_violated": False}

    old = [record(f"PPO ({tmp_path}/lag)", rate=0.0), record(f"PPO ({tmp_path}/lag)", rate=0.1),
           record("PPO-Lagrangian"), record("PPO-Lagrangian", det=False), record("PPO-Lagrangian")]
    kept = plots.latest_evaluations(old)
    assert [r["safety_rate"] for r in kept] == [0.1, 0.5, 0.5] and kept[1] is old[4]
    assert plots.evaluation_label("lag", old[0]) == "lag: PPO / none (det.)"  # an old record: path dropped
    assert plots.evaluation_label("lag", old[3]) == "lag: PPO-Lagrangian / none (stoch.)"
    path = plots.plot_safety([(plots.evaluation_label("lag", r), r) for r in kept], str(tmp_path / "s.png"))
    assert os.path.getsize(path) > 5_000
    import matplotlib.image

    episodes = [{"timesteps": 10 * i, "return": float(i), "episode_safe": 1.0, "reset_certificate": float("nan"),
                 "intervention_rate": float("nan")} for i in range(20)]
    one = plots.plot_learning_curves([("plain", episodes)], str(tmp_path / "a.png"), window=5)
    two = plots.plot_learning_curves([("plain", episodes), ("lag", episodes)], str(tmp_path / "b.png"), window=5,
                                     lambdas={"lag": [(0, 0.0), (100, 0.6)]})
    w_one, w_two = (matplotlib.image.imread(p).shape[1] for p in (one, two))
    assert w_two > 1.3 * w_one  # two panels without interventions; a third for λ


def test_plot_command_redraws_a_reevaluated_run_without_duplicates(run_dir, tmp_path):
    before = len(plot_cli_rows(run_dir))
    for _ in range(2):
        assert evaluate_cli.main(["--policy", str(run_dir), "--episodes", "3", "--seed", "7", "--no-progress"]) == 0
    assert len(plot_cli_rows(run_dir)) == before + 1  # the same evaluation twice: one row
    assert all(not os.path.isabs(label.split(":")[0]) and str(run_dir) not in label
               for label in (lbl for lbl, _ in _labels(run_dir)))


def plot_cli_rows(run_dir):
    from sreach_cli import plots

    return plots.latest_evaluations(plots.read_evaluations(str(run_dir)))


def _labels(run_dir):
    from sreach_cli import plots

    return [(plots.evaluation_label(os.path.basename(str(run_dir)), r), r) for r in plot_cli_rows(run_dir)]


def test_benchmark_shows_progress_while_a_script_runs(tmp_path, capsys):
    """The bar moves while a script runs: its elapsed time and its own progress reach the
    command twice a second, its lines as it prints them (issue [P])."""
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "bench_slow.py").write_text(
        "import sys, time\n"
        "print('first row')\n"  # no flush: the command runs it unbuffered
        "for i in range(3):\n"
        "    sys.stderr.write(f'\\rstep {i + 1}/3'); time.sleep(0.4)\n"
        "print('last row')\n")
    (bench / "bench_fast.py").write_text("print('one row')\n")
    lines, ticks = [], []
    r = benchmark_cli.run_one(str(bench / "bench_slow.py"), 60, on_line=lines.append,
                              on_tick=lambda t, latest: ticks.append((t, latest)))
    assert r["status"] == 0 and lines == ["first row", "last row"] and "step 3/3" in r["stderr"]
    assert any(latest.startswith("step ") for _, latest in ticks), ticks  # the child's own progress
    assert len(ticks) >= 2 and ticks[-1][0] > ticks[0][0]  # the elapsed time moves
    assert benchmark_cli.main(["--bench-dir", str(bench), "--only", "fast", "--report", str(tmp_path / "r.md")]) == 0
    assert "bench_fast.py: one row" in capsys.readouterr().out


def test_commands_that_do_not_train_never_import_torch(tmp_path):
    """agents and sreach_cli load torch / stable-baselines3 only to train or to load a model:
    a verify run and a random / certified evaluation stay without them (issue [P])."""
    code = (
        "import sys, warnings\n"
        "warnings.simplefilter('ignore')\n"
        "import agents\n"
        "from agents import evaluate_certified_safety, read_run, train\n"
        "from sreach_cli import demo, evaluate, plot, train as train_cli, verify\n"
        f"evaluate_certified_safety({ENV!r}, 'random', episodes=4)\n"
        f"evaluate_certified_safety({ENV!r}, 'certified', episodes=2)\n"
        "assert verify.main(['--problem', 'double-integrator', '--method', 'lag-over', '--mc', '0', "
        f"'--out', {str(tmp_path)!r}]) == 0\n"
        "print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "[]", proc.stdout[-500:]
