"""How fast could a per-env shield let PPO train at best? Shielded PPO on CWH behind the
``ShieldWrapper`` against two *ceilings*: the same compiled kernels called from a lean loop with
nothing around them, and that loop plus the per-step contract every per-env shield owes its env
(the ``ShieldWrapper``'s ``info`` keys, plan objects, the state-continuity and applied-input
checks). All against unshielded PPO, in one run.

Usage::

    python benchmarks/bench_shield_ceiling.py                    # 3 repeats of 15000 steps
    python benchmarks/bench_shield_ceiling.py --repeats 6 --timesteps 20000

The question it answers (issue [M]: shielded PPO at >= 0.75x unshielded): is the rest of the
shield's cost in training its Python around the compiled calls (so a leaner per-env wrapper
would reach the target), or the per-env, per-step contract itself (so only a shield that
works on the whole ``VecEnv`` at once could)? Every configuration is built the same way — 4
``Monitor``-wrapped ``CwhRendezvous-v0`` envs in ``agents.envs``' ``DummyVecEnv`` (no deep copy
of the infos, as ``agents.train`` steps them), ``agents.training``'s PPO
settings, one torch thread, CPU, no callbacks — and runs in its own subprocess after an untimed
warm-up; configurations alternate within each repeat; the ratios are to the same repeat's
unshielded run.

**The two ceilings are not shields.** They make the decisions of the default shield's step
path for CWH (keep-slack override, the exact kernels of :mod:`safety_filters.shields.exact`:
the same solves per step: ``exact.accept``, then ``exact.decide``) but fall back to the
fallback plan where the shield would search the segment or take its LP path (decide's code 9,
rare), do no certificate bookkeeping beyond the budget, and are never used to
certify anything: they bound from below what any per-env implementation of those decisions
costs. Timings depend on the machine's load: compare the ratios within a run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import _versions  # (this folder: the shared subprocess machinery)

ROOT = Path(__file__).resolve().parents[1]
ENV = "sreach_gym/CwhRendezvous-v0"
N_ENVS = 4

#: name → what the configuration runs (see the module docstring)
CONFIGS = {
    "unshielded": "bare",
    "ShieldWrapper (default shield)": "wrapper",
    "ceiling: kernels only": "kernels",
    "ceiling: kernels + per-env contract": "contract",
}


def _kernel_loop_class():
    """The lean loop (a ``VecEnvWrapper`` over the bare envs), built on first use."""
    import numpy as np
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from safety_filters import ShieldWrapper
    from safety_filters.shields.plans import OpenLoopPlan
    from safety_filters.shields.step_rows import MIN_BUDGET, RISK_TIE_BREAK, SOLVER_ITERATIONS, kernels

    K = kernels()

    class KernelLoop(VecEnvWrapper):
        """The default CWH shield's step-path decisions from the compiled kernels alone."""

        def __init__(self, venv, contract: bool):
            super().__init__(venv)
            sh = ShieldWrapper(gym.make(ENV)).shield  # (its rows, start and settings; never stepped)
            self.contract = contract
            self.N, self.m, self.alpha, self.tol = sh.N, sh.m, sh.alpha, sh.match_tol
            self.w, self.eps = sh.weights, sh._box_scale2
            self.rows = [sh.step_rows(t) for t in range(self.N)]
            self.packed = [r.packed() for r in self.rows]
            self.rest = [r._rest()[2] for r in self.rows]
            self.start = sh._reset_start(0)
            self.ex = np.empty(self.m)  # (decide's executed input; not read here)
            n = venv.num_envs
            self.bases = [e.unwrapped for e in venv.envs]
            self.t, self.b, self.fb_risk = [0] * n, [0.0] * n, [0.0] * n
            self.d, self.c, self.x, self.plan = [None] * n, [None] * n, [None] * n, [None] * n
            self.chosen = [None] * n

        def _reset_env(self, i):
            r = self.rows[0]
            x = np.array(self.bases[i].state, dtype=float)
            c = K.offset(r.X, r.rhs, x, np.empty(r.rhs.size))
            d, R, _ = K.min_risk(r.A_w, c, r.sigma, r.tol, r.lo_w, r.hi_w, self.start.copy(), 0, 0.0, 60, r.model,
                                 r.det_margin)
            self.t[i], self.x[i], self.c[i], self.d[i], self.fb_risk[i] = 0, x, c, d, R
            self.b[i] = max(R, 1.0 - self.alpha)
            if not self.contract:
                return {"shield/reset_certificate": 1.0 - self.b[i]}
            self.plan[i] = OpenLoopPlan(d, self.m, 0)
            cert = 1.0 - self.b[i]
            return {"shield/certificate": cert, "shield/reset_certificate": cert, "shield/budget": self.b[i],
                    "shield/plan_risk": R, "shield/certified": True, "shield/status": "reset",
                    "shield/message": f"exact max-safety plan, Boole risk {R:.6g}", "shield/solve_ms": 0.0,
                    "shield/method": "chance-open", "shield/risk_model": "gaussian", "shield/model_exact": True}

        def reset(self):
            obs = self.venv.reset()
            for i in range(self.num_envs):
                self.venv.reset_infos[i].update(self._reset_env(i))
            return obs

        def _decide(self, i, u_raw):
            """(d, R, overridden) of the default shield's step path (keep-slack override)."""
            t, r, (P, D) = self.t[i], self.rows[self.t[i]], self.packed[self.t[i]]
            d_fb, b, fr, m = self.d[i], self.b[i], self.fb_risk[i], self.m
            out = np.empty(m + r.n_d + 1)
            code = K.accept(P, D, self.c[i], u_raw, d_fb, b, self.tol, out)
            if code == 0:
                return d_fb, fr, False
            if code == 1:
                return out[m:-1].copy(), float(out[-1]), False
            keep = fr < b and t < self.N - 1
            if keep and not fr > MIN_BUDGET or not b > MIN_BUDGET:
                return d_fb, fr, True  # (the shield's LP path or segment here)
            eps, rho = RISK_TIE_BREAK * self.eps, 1e-8 * self.eps
            code, d, R, _ = K.decide(P, D, self.rest[t], self.c[i], out, d_fb, b, fr, keep, self.w, eps, rho,
                                     SOLVER_ITERATIONS, self.tol, self.ex)
            if code == 5:
                return d, R, False  # admissible with a re-optimised remainder
            if code == 6:
                return d, R, True
            return d_fb, fr, True  # 7: the fallback kept; 9: the shield searches the segment here

        def step_async(self, actions):
            U = np.empty((self.num_envs, self.m))
            for i in range(self.num_envs):
                base = self.bases[i]
                if self.contract and (base.t != self.t[i] or base.state_view.tolist() != self.x[i].tolist()):
                    raise RuntimeError("the env moved behind the loop's back")
                u_raw = np.asarray(actions[i], dtype=np.float64)
                d, R, overridden = self._decide(i, u_raw)
                U[i] = d[: self.m]
                self.chosen[i] = (d, R, overridden, u_raw)
            self._inputs = U
            self.venv.step_async(U)

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            for i in range(self.num_envs):
                d, R, overridden, u_raw = self.chosen[i]
                info, base = infos[i], self.bases[i]
                if self.contract:
                    if not dones[i] and base.last_input.tolist() != self._inputs[i].tolist():
                        raise RuntimeError("the env applied another input")
                    plan = self.plan[i].with_free(d)
                    u = self._inputs[i].copy()
                    info.update({"shield/step_budget": self.b[i], "shield/plan_risk": R, "shield/slack": self.b[i] - R,
                                 "shield/intervened": overridden, "shield/proposed_action": u_raw,
                                 "shield/executed_action": u, "shield/status": "projected", "shield/solver": "exact",
                                 "shield/solve_ms": 0.0, "shield/certified": True,
                                 "shield/reset_certificate": 1.0 - self.b[i]})
                else:
                    info["shield/intervened"] = overridden
                if dones[i]:  # (the auto-reset has happened: the new episode's plan)
                    self.venv.reset_infos[i].update(self._reset_env(i))
                    continue
                t1 = self.t[i] + 1
                r, (P, D) = self.rows[t1], self.packed[t1]
                x, c, rest = np.empty(r.X.shape[1]), np.empty(r.rhs.size), d[self.m:].copy()
                risk = K.offset_risk(P, D, base.state_view, rest, x, c)
                slack = self.b[i] - R
                self.t[i], self.x[i], self.c[i], self.d[i], self.fb_risk[i] = t1, x, c, rest, risk
                self.b[i] = slack + risk
                if self.contract:
                    self.plan[i] = plan.shift()
                    info.update({"shield/budget": self.b[i], "shield/certificate": max(0.0, 1.0 - self.b[i]),
                                 "shield/observe_ms": 0.0})
            return obs, rewards, dones, infos

    return KernelLoop


def _vec_env(kind: str):
    import gymnasium as gym
    import sreach_gym  # noqa: F401  (registers the envs)
    from stable_baselines3.common.monitor import Monitor

    from agents.envs import fresh_info_dummy_vec_env
    from safety_filters import ShieldWrapper

    def factory(i):
        def make():
            env = gym.make(ENV)
            if kind == "wrapper":
                env = ShieldWrapper(env)
            env = Monitor(env)
            env.reset(seed=i)
            return env
        return make

    venv = fresh_info_dummy_vec_env()([factory(i) for i in range(N_ENVS)])
    venv.seed(0)
    if kind in ("kernels", "contract"):
        return _kernel_loop_class()(venv, contract=kind == "contract")
    return venv


def _run(kind: str, timesteps: int) -> float:
    """Steps per second of one PPO training (this process's code)."""
    import torch
    from stable_baselines3 import PPO

    from agents.training import _default_kwargs

    torch.set_num_threads(1)
    venv = _vec_env(kind)
    model = PPO("MlpPolicy", venv, seed=0, verbose=0, device="cpu",
                **_default_kwargs("ppo", timesteps, N_ENVS, kind != "bare", False))
    t0 = time.perf_counter()
    model.learn(timesteps)
    rate = timesteps / (time.perf_counter() - t0)
    venv.close()
    return rate


def _measure(kind: str, timesteps: int) -> float:
    """A warm-up run (imports, torch's first calls, compiled kernels), then the timed one."""
    import warnings

    warnings.simplefilter("ignore")
    _run(kind, 1024)
    return _run(kind, timesteps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="repeats of every configuration (default 3)")
    ap.add_argument("--timesteps", type=int, default=15000, help="PPO steps per run (default 15000)")
    args = ap.parse_args()
    from tqdm import tqdm

    rates = {name: [] for name in CONFIGS}
    jobs = [(rep, name) for rep in range(args.repeats) for name in CONFIGS]
    for rep, name in tqdm(jobs, desc="bench_shield_ceiling"):
        proc = _versions.start(ROOT, "bench_shield_ceiling", "_measure(%r, %d)" % (CONFIGS[name], args.timesteps),
                               OMP_NUM_THREADS="1")
        rates[name].append(_versions.collect(proc, name))
    print(f"\nShielded PPO on {ENV} ({N_ENVS} envs, {args.repeats} repeat(s) of {args.timesteps} steps)")
    print(f"{'configuration':38s} {'steps/s':>9s} {'ratio':>7s} {'range':>11s}")
    for name in CONFIGS:
        ratios = [x / b for x, b in zip(rates[name], rates["unshielded"])]
        spread = "" if name == "unshielded" else f"{min(ratios):.2f}-{max(ratios):.2f}"
        print(f"{name:38s} {statistics.median(rates[name]):9.1f} {statistics.median(ratios):7.2f} {spread:>11s}")


if __name__ == "__main__":
    main()
