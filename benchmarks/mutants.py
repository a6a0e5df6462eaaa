"""Mutation check of the marked soundness tests: do they fail when a certificate is wrong?

Each *mutant* is a deliberately broken version of the library (a patch applied at import by
this module acting as a pytest plugin). For each mutant the tool

1. shows that it really produces a false certificate — a number called a lower bound that an
   independent Monte Carlo refutes: the CWH chance-open certificate from the standard test
   point against an independent simulation of the dynamics with the true noise law, and the
   chance-open shield on ``tests/soundness.py``'s terminal-ceiling problem (Boole's bound is
   attained there by a full-push agent) whose episode violation rate exceeds the claimed risk
   at one-sided level 1e-3;
2. runs the tests marked ``shield_soundness`` or ``certificate`` under it, and prints how many
   of each marker fail ("catch" it).

Usage::

    python benchmarks/mutants.py                        # every mutant, demonstrations + table
    python benchmarks/mutants.py --mutants false-tails reset-budget+25%
    python benchmarks/mutants.py --skip-demo            # the table only
    SREACH_MUTANT=false-tails python -m pytest tests -m certificate -p mutants   # by hand
                                                        # (with benchmarks/ on PYTHONPATH)

Targets (issue [P] 2): every ``shield_soundness`` case catches every shield mutant; at least
75 % of the marked cases catch the false-tail mutant. The unmutated library must pass every
marked case (the first row).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict

import numpy as np

ENV_VAR = "SREACH_MUTANT"
REPORT_VAR = "SREACH_MUTANT_REPORT"
ROOT = Path(__file__).resolve().parents[1]
MARKERS = ("shield_soundness", "certificate")


# ============================================================================================
# the mutants
# ============================================================================================
def _reset_budget_inflated():
    """b_0 = 1.25 × (what it should be) inside the shield; the reported certificate unchanged."""
    from safety_filters.shields.base import Shield

    orig = Shield.reset

    def reset(self, x0, t=0):
        info = orig(self, x0, t)
        self.budget *= 1.25
        return info

    Shield.reset = reset


def _slack_uncarried():
    """The budget is not carried: every step gets the whole reset budget again."""
    from safety_filters.shields.base import Shield

    orig = Shield.observe

    def observe(self, x_next):
        info = orig(self, x_next)
        if self.reset_risk is not None:
            self.budget = max(self.budget, self.reset_risk)
            info["shield/budget"] = self.budget
        return info

    Shield.observe = observe


def _verification_skipped():
    """The proposal followed by the fallback's remainder is accepted without its exact check
    (its exact risk is still reported, as the shield reports it)."""
    from safety_filters.shields.base import Shield, ShieldStatus

    orig = Shield._choose

    def _choose(self, u_prop, fb, budget, fb_risk, exhausted):
        if not exhausted:
            cand = self.refine(self.t, self.x, self.clip(fb.with_first(u_prop)))
            return cand, ShieldStatus.ACCEPTED, self.risk(self.t, self.x, cand), "exact"
        return orig(self, u_prop, fb, budget, fb_risk, exhausted)

    Shield._choose = _choose
    orig_rows = Shield._choose_rows

    def _choose_rows(self, rows, u_prop, fb, budget, fb_risk, *lists):  # the compiled step path
        d = np.array(fb.free, dtype=float)
        d[: self.m] = u_prop
        if max(abs(a - b) for a, b in zip(u_prop.tolist(), fb.free[: self.m].tolist())) > self.match_tol:
            return fb.with_free(d, owned=True), ShieldStatus.ACCEPTED, rows.risk(self._row_offset(rows, self.x), d), ""
        return orig_rows(self, rows, u_prop, fb, budget, fb_risk, *lists)

    Shield._choose_rows = _choose_rows

    def _decide(self, rows, fb, cand, u_rl, t_start):  # the one-call decision (StepRows.decide)
        return self._direct(fb, 1, cand, u_rl, t_start)  # accept's direct candidate, its risk above b_t

    Shield._decide = _decide


def _tails_low():
    """Every Gaussian tail in reach/chance.py at 0.6× (exact risks, a-posteriori allocations)."""
    from safety_filters.reach import chance

    true_ndtr = chance.ndtr
    chance.ndtr = lambda z: 0.6 * true_ndtr(z)


def _pwa_low():
    """The PWA quantile ℓ⁺ 0.25 lower (no longer above Φ⁻¹(1 − ·): LP bounds too high)."""
    from safety_filters.reach import chance

    knots = chance._pwa_knots

    def low(accuracy, n_rows, max_delta):
        q = knots(accuracy, n_rows, max_delta)
        icpt = np.array(q.intercepts) - 0.25
        icpt.setflags(write=False)
        return chance.PWAQuantile(q.slopes, icpt, q.knots, q.accuracy, q.delta_lb, q.max_delta)

    chance._pwa_knots = low


def _false_tails():
    """The audit's false certificate: tails at 0.6× and the PWA quantile 0.25 lower."""
    _tails_low()
    _pwa_low()


def _covariance_half():
    """The certifier's model has half the disturbance covariance (the env keeps the true one)."""
    from sreach_gym.models.problem import ProblemData

    orig = ProblemData._disturbance_factor

    class _Half:
        def __init__(self, dist):
            self._d = dist

        def __getattr__(self, k):
            return getattr(self._d, k)

        @property
        def sqrt_cov(self):
            return np.sqrt(0.5) * np.asarray(self._d.sqrt_cov)

    def factor(self, dist):
        return orig(self, None if dist is None else _Half(dist))

    ProblemData._disturbance_factor = factor


def _belief_covariance_ignored():
    """The belief shield certifies from x̂_t as if it were the state (P_t = 0 in every row; the
    Kalman mean is still used)."""
    from safety_filters.shields.chance_open import ChanceOpenShield

    ChanceOpenShield.tail_problem = lambda self, t: self.problem.tail_problem(t)
    ChanceOpenShield.data = lambda self, t: self.problem.compile().tail(t)
    ChanceOpenShield.present_risk = lambda self, t, x: 0.0


@dataclass(frozen=True)
class Mutant:
    kind: str  # "shield" (the budget bookkeeping) or "certificate" (the numbers certificates come from)
    apply: Callable[[], None]

    @property
    def doc(self) -> str:
        return (self.apply.__doc__ or "").strip().splitlines()[0]


MUTANTS: Dict[str, Mutant] = {
    "reset-budget+25%": Mutant("shield", _reset_budget_inflated),
    "slack-uncarried": Mutant("shield", _slack_uncarried),
    "verification-skipped": Mutant("shield", _verification_skipped),
    "belief-covariance-ignored": Mutant("shield", _belief_covariance_ignored),
    "false-tails": Mutant("certificate", _false_tails),
    "tails-0.6x": Mutant("certificate", _tails_low),
    "covariance-half": Mutant("certificate", _covariance_half),
}
# Not a mutant: the PWA quantile 0.25 lower alone (``_pwa_low``) yields no false certificate —
# chance-open's bound is recomputed a posteriori as 1 − Σ max(PWA allocation, exact tail)
# (``pwa_risk``) and the shields verify exact tails, so it only changes which plans are found.


# ============================================================================================
# the pytest plugin (``-p mutants``)
# ============================================================================================
class _Recorder:
    """Outcome and markers of every marked test, written to $SREACH_MUTANT_REPORT at the end."""

    def __init__(self):
        self.markers, self.outcomes = {}, {}

    def pytest_collection_modifyitems(self, session, config, items):
        if os.environ.get("SREACH_MUTANT_SELECTED"):  # selected by -k: one pseudo-marker
            self.markers = {it.nodeid: ["selected"] for it in items}
            return
        self.markers = {it.nodeid: [m for m in MARKERS if it.get_closest_marker(m)] for it in items}

    def pytest_runtest_logreport(self, report):
        if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
            self.outcomes[report.nodeid] = "passed" if report.passed else ("skipped" if report.skipped else "failed")

    def pytest_sessionfinish(self, session, exitstatus):
        path = os.environ.get(REPORT_VAR)
        if path:
            out = {nid: {"markers": self.markers.get(nid, []), "outcome": o} for nid, o in self.outcomes.items()}
            Path(path).write_text(json.dumps(out, indent=1))


def pytest_configure(config):
    """``pytest -p mutants``: apply $SREACH_MUTANT (before the tests import the library's
    functions: every patch replaces a module global or a class attribute, looked up at call
    time) and record the outcomes."""
    name = os.environ.get(ENV_VAR)
    if name:
        if name not in MUTANTS:
            raise ValueError(f"{ENV_VAR}: expected one of {sorted(MUTANTS)}, got {name!r}")
        MUTANTS[name].apply()
    config.pluginmanager.register(_Recorder(), "mutant-recorder")


# ============================================================================================
# the tool
# ============================================================================================
def run_marked(mutant, markexpr: str, timeout: int = 3600, root: Path = ROOT, keyword=None) -> dict:
    """nodeid → {"markers", "outcome"} of the marked tests under ``mutant`` (None: unmutated),
    of the checkout ``root`` (its library and its tests; this module is the plugin). With
    ``keyword`` the tests are selected by ``pytest -k`` instead of markers (a checkout from
    before the markers) and reported under the marker ``"selected"``."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=os.pathsep.join(
            [str(ROOT / "benchmarks"), str(root)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        env.pop(ENV_VAR, None)
        if mutant is not None:
            env[ENV_VAR] = mutant
        env[REPORT_VAR] = str(report)
        if keyword is not None:
            env["SREACH_MUTANT_SELECTED"] = "1"
        select = ["-k", keyword] if keyword is not None else ["-m", markexpr]
        cmd = [sys.executable, "-m", "pytest", str(root / "tests"), *select, "-p", "mutants", "-q",
               "-p", "no:cacheprovider", "-W", "ignore"]
        subprocess.run(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       timeout=timeout)
        return json.loads(report.read_text()) if report.exists() else {}


def _independent_mc(problem, x0, U, n: int, seed: int) -> float:
    """P{X ∈ tube} under open-loop U by plain simulation of x⁺ = A x + B u + F w with the
    disturbance's own mean and covariance (numpy Cholesky; nothing of the certifier's data)."""
    rng = np.random.default_rng(seed)
    sys_ = problem.system
    dist = sys_.disturbance
    mu, cov = np.asarray(dist.mean, float), np.asarray(dist.cov, float)
    Lc = np.linalg.cholesky(cov + 1e-300 * np.eye(cov.shape[0]))
    x = np.tile(np.asarray(x0, float), (n, 1))
    ok = np.ones(n, dtype=bool)
    m = problem.input_dim
    U = np.asarray(U, float).reshape(-1, m)
    for t in range(problem.horizon):
        w = mu + rng.standard_normal((n, mu.size)) @ Lc.T
        x = x @ sys_.state_matrix(t).T + U[t] @ sys_.input_matrix(t).T + w @ sys_.disturbance_matrix(t).T
        T = problem.tube[t + 1]
        ok &= np.all(x @ T.A.T <= T.b, axis=1)
    return float(np.mean(ok))


def demonstrate(name: str, episodes: int) -> str:
    """Run in a subprocess with the mutant applied: evidence that it yields a false certificate."""
    code = f"import sys; sys.path[:0] = [{str(ROOT / 'benchmarks')!r}, {str(ROOT)!r}]; import mutants; " \
           f"print(mutants._demo_in_process({name!r}, {episodes}))"
    env = dict(os.environ, MPLBACKEND="Agg")
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], cwd=ROOT, env=env, capture_output=True,
                         text=True)
    return (out.stdout.strip().splitlines() or [out.stderr.strip()[-300:]])[-1]


def _demo_in_process(name: str, episodes: int) -> str:
    """Both demonstrations under the mutant: the CWH chance-open certificate against an
    independent Monte Carlo, and a shield on the terminal-ceiling problem (module docstring)."""
    MUTANTS[name].apply()
    from safety_filters.reach import sreach_point
    from sreach_gym.models import problems

    prob = problems.cwh()
    x0 = np.array([-0.75, -0.75, 0.0, 0.0])
    r = sreach_point(prob, x0, "chance-open")
    n = 200_000
    mc = _independent_mc(prob, x0, r.controller.d, n, seed=0)
    se = np.sqrt(mc * (1 - mc) / n)
    point = r.probability > mc + 3.09 * se
    sys.path.insert(0, str(ROOT / "tests"))
    from soundness import cp_lower, run_shielded, terminal_ceiling_problem

    from safety_filters import ShieldWrapper
    from sreach_gym.envs.base import ReachEnv
    from agents.policies import constant_policy

    env = ShieldWrapper(ReachEnv(terminal_ceiling_problem()), method="chance-open", alpha=0.8)
    run = run_shielded(env, constant_policy, episodes, seed=11)
    lo = cp_lower(run.violations, episodes)
    shield = lo > run.claimed_risk
    verdict = "FALSE CERTIFICATE" if point or shield else "no false certificate found"
    return (f"{verdict}: CWH chance-open bound {r.probability:.4f} vs independent MC {mc:.4f} ± {se:.4f} "
            f"(n={n}){' REFUTED' if point else ''}; terminal-ceiling shield (full push, alpha 0.8) "
            f"{run.violations}/{episodes} violations, CP lower {lo:.4f} vs claimed risk {run.claimed_risk:.4f}"
            f"{' REFUTED' if shield else ''}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mutants", nargs="*", choices=list(MUTANTS), default=list(MUTANTS))
    ap.add_argument("--skip-demo", action="store_true", help="skip the false-certificate demonstrations")
    ap.add_argument("--demo-episodes", type=int, default=2000)
    ap.add_argument("--markers", default=" or ".join(MARKERS), help="pytest -m expression of the cases")
    ap.add_argument("--skip-baseline", action="store_true", help="do not run the unmutated library first")
    ap.add_argument("--root", type=Path, default=ROOT, help="the checkout to test (its library and tests)")
    ap.add_argument("--select-k", default=None,
                    help="select the cases with pytest -k instead of markers (e.g. for a checkout from before "
                         "the markers: 'sound or certif or monte')")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    if not args.skip_demo:
        print("Each mutant produces a false certificate:")
        for name in tqdm(args.mutants, desc="demonstrations", leave=False):
            print(f"  {name:22s} [{MUTANTS[name].kind}] {MUTANTS[name].doc}\n  {'':22s} -> {demonstrate(name, args.demo_episodes)}",
                  flush=True)
    rows = {}
    names = ([] if args.skip_baseline else [None]) + list(args.mutants)
    for name in tqdm(names, desc="mutants", leave=False):
        t0 = time.perf_counter()
        rows[name] = (run_marked(name, args.markers, root=args.root.resolve(), keyword=args.select_k),
                      time.perf_counter() - t0)
    groups = ("selected",) if args.select_k else MARKERS
    what = f"-k {args.select_k!r}" if args.select_k else f"markers: {args.markers}"
    print(f"\nMarked cases failing under each mutant ('caught'); {what}; checkout {args.root}")
    print(f"{'mutant':24s} {'kind':12s} " + " ".join(f"{m:>18s}" for m in groups) + f" {'all':>12s} {'s':>6s}")
    for name, (res, secs) in rows.items():
        cells = []
        for m in groups + ("all",):
            sel = [v for v in res.values() if m == "all" or m in v["markers"]]
            caught = sum(v["outcome"] != "passed" for v in sel)
            cells.append(f"{caught}/{len(sel)}" + (f" ({100 * caught / len(sel):.0f} %)" if sel else ""))
        label = "(unmutated)" if name is None else name
        kind = "-" if name is None else MUTANTS[name].kind
        print(f"{label:24s} {kind:12s} " + " ".join(f"{c:>18s}" for c in cells[:-1]) + f" {cells[-1]:>12s} {secs:6.0f}")
    print("\nCases that miss a mutant (passed under it) / that fail unmutated:")
    for name, (res, _) in rows.items():
        bad = sorted(nid for nid, v in res.items() if (v["outcome"] == "passed") == (name is not None))
        if bad:
            print(f"  {'(unmutated)' if name is None else name}: " + ", ".join(b.split("::", 1)[1] for b in bad))


if __name__ == "__main__":
    main()
