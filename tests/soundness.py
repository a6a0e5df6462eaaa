r"""The statistics behind the marked soundness tests (``shield_soundness``, ``certificate``).

A soundness test must be able to fail: a shield that overspends its budget, or a certificate
computed with wrong tails, has to make it fail with high probability. Two checks per shield
run, both of consequences of the argument in :mod:`safety_filters.shields.base`:

1. **The episode guarantee** (what users are promised): the violation rate's Clopper–Pearson
   lower end at one-sided level :data:`LEVEL` is ≤ the claimed risk 1 − certificate (the
   mean of the episodes' b_0).
2. **The budget martingale** (what the proof shows, and what a broken shield breaks even when
   no agent spends its budget): Y_t = b_t + Σ_{s≤t} c_s, c_s the number of tube rows violated
   at s, is a martingale (a supermartingale for the obstacle shield's re-linearisation) with
   Y_t ≥ 0, so at the stopping time τ (the first violation, a resolved input row of a
   feedback plan, or the end of the episode) E[Y_τ] ≤ b_0 exactly — with equality for the
   chance-open and chance-affine shields. The check: mean(Y_τ) ≤ mean(b_0) + z·SE (z the
   one-sided normal quantile of :data:`LEVEL`, SE the sample standard error), min b_t ≥ 0,
   and every step's plan risk ≤ its step budget.

A shield that gives itself (1 + ε) b_0 while reporting the certificate 1 − b_0 moves
E[Y_τ] to (1 + ε) b_0 whatever the agent does; the power of check 2 against ε = 0.25 is
:meth:`ShieldRun.martingale_power` (normal approximation with the run's own standard
error), and each case asserts it is at least :data:`MIN_POWER`. Check 1 has power only where
the agent turns budget into violations (its power, assuming the violation rate scales with
the budget, is :meth:`ShieldRun.episode_power`).

Every case also runs its *unshielded twin* (the same env, policy and seeds without the
shield) and asserts that it violates beyond the claim (:func:`assert_can_fail`): a case
whose agent is harmless without a shield tests nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, List

import numpy as np
from scipy import stats

from sreach_gym.models import binomial_interval

__all__ = ["LEVEL", "Z_LEVEL", "MIN_POWER", "ShieldRun", "run_shielded", "run_counted", "run_unshielded", "shield_failures",
           "terminal_ceiling_problem",
           "assert_shield_sound", "assert_can_fail", "assert_mc_lower_bound", "assert_close_to_reference"]

#: One-sided error probability of every statistical check in the marked tests (per check).
LEVEL = 1e-3
#: Its normal quantile (3.09).
Z_LEVEL = float(stats.norm.isf(LEVEL))
#: Least power a shield case must have against a shield that overspends by 25 % (asserted).
MIN_POWER = 0.9


def cp_lower(k: int, n: int, level: float = LEVEL) -> float:
    """One-sided Clopper–Pearson lower confidence bound of a binomial rate at ``level``."""
    return binomial_interval(k, n, confidence=1.0 - 2.0 * level)[0]


def _constraint_rows_violated(info) -> int:
    cv = info.get("constraint_values")
    return 0 if cv is None else int(np.count_nonzero(np.asarray(cv) > 0.0))


def _shield_of(env):
    return env.get_wrapper_attr("shield")


@dataclass
class ShieldRun:
    """Outcome of ``episodes`` shielded episodes (:func:`run_shielded`)."""

    label: str
    episodes: int
    violations: int
    b0: np.ndarray  # reset budget (1 − reset certificate) per episode
    y_stop: np.ndarray  # Y at the stopping time per episode (module docstring)
    min_budget: float
    max_overspend: float  # max over steps of plan risk − step budget (≤ 0 for a sound shield)
    steps: int
    interventions: int
    extra: dict = field(default_factory=dict)

    @property
    def claimed_risk(self) -> float:
        return float(np.mean(self.b0))

    @property
    def rate(self) -> float:
        return self.violations / self.episodes

    @property
    def rate_lower(self) -> float:
        return cp_lower(self.violations, self.episodes)

    @property
    def y_mean(self) -> float:
        return float(np.mean(self.y_stop))

    @property
    def y_se(self) -> float:
        return float(np.std(self.y_stop - self.b0, ddof=1) / np.sqrt(self.episodes))

    def martingale_power(self, overspend: float = 0.25) -> float:
        """P{check 2 fails} for a shield whose budget martingale starts at (1 + overspend) b_0."""
        se = max(self.y_se, 1e-12)
        return float(stats.norm.cdf(overspend * self.claimed_risk / se - Z_LEVEL))

    def episode_power(self, overspend: float = 0.25) -> float:
        """P{check 1 fails} if the violation rate grew by the factor 1 + overspend (exact binomial)."""
        n, b = self.episodes, self.claimed_risk
        ks = np.arange(n + 1)
        lows = np.array([cp_lower(int(k), n) for k in ks[ks > b * n]]) if np.any(ks > b * n) else np.array([])
        crit = ks[ks > b * n][np.argmax(lows > b)] if np.any(lows > b) else n + 1
        p = min(1.0, (1.0 + overspend) * max(self.rate, 1.0 / n))
        return float(stats.binom.sf(crit - 1, n, p))

    def summary(self) -> str:
        return (f"{self.label}: {self.violations}/{self.episodes} violations (rate {self.rate:.4f}, CP lower "
                f"{self.rate_lower:.4f}) vs claimed risk {self.claimed_risk:.4f}; E[Y_tau] {self.y_mean:.4f} ± "
                f"{self.y_se:.4f}; min b_t {self.min_budget:.3g}; max overspend {self.max_overspend:.3g}; "
                f"interventions/step {self.interventions / max(self.steps, 1):.3f}; power vs +25 %: martingale "
                f"{self.martingale_power():.3f}, episodes {self.episode_power():.3f}")


class _Tally:
    """What both runners record of each step: the executed input in U, the largest overspend,
    the least budget, steps and interventions."""

    def __init__(self, shield):
        self.lo, self.hi = shield.u_lo, shield.u_hi
        self.min_b, self.over, self.steps, self.interventions = np.inf, -np.inf, 0, 0

    def step(self, info) -> None:
        u = info["shield/executed_action"]
        assert np.all(np.isfinite(u)) and np.all(u >= self.lo) and np.all(u <= self.hi), u
        self.over = max(self.over, info["shield/plan_risk"] - info["shield/step_budget"])
        self.min_b = min(self.min_b, info["shield/budget"])
        self.steps += 1
        self.interventions += int(info["shield/intervened"])

    def run(self, label, episodes, violations, b0, ys) -> ShieldRun:
        return ShieldRun(label, episodes, violations, np.array(b0), np.array(ys, dtype=float), float(self.min_b),
                         float(self.over), self.steps, self.interventions)


def run_shielded(env, policy: Callable, episodes: int, seed: int, label: str = "", reset_options=None) -> ShieldRun:
    """Run ``episodes`` episodes of a ``ShieldWrapper`` env under ``policy(env, rng)``.

    Episode i resets with seed ``seed * 100003 + i``; the proposals draw from one generator
    seeded with ``seed``. Y_τ is recorded at the first step where a tube row is violated (the
    env's ``info["constraint_values"] > 0``: tube rows, and the obstacle env's touching
    obstacles) or where a feedback plan's next first input leaves U (a resolved input row,
    already counted in b_{t+1}), else at the end of the episode.
    """
    rng = np.random.default_rng(seed)
    shield = _shield_of(env)
    tally = _Tally(shield)
    lo, hi = shield.u_lo, shield.u_hi
    n_viol, b0, ys = 0, [], []
    for ep in range(episodes):
        _, info = env.reset(seed=seed * 100003 + ep, options=reset_options)
        b0.append(info["shield/budget"])
        assert info["shield/reset_certificate"] == max(0.0, 1.0 - info["shield/budget"])
        y, done = None, False
        while not done:
            _, _, term, trunc, info = env.step(policy(env, rng))
            tally.step(info)
            done = term or trunc
            if y is None:
                c = _constraint_rows_violated(info)
                nxt = shield.plan.first_input() if shield.t < shield.N else None
                input_event = nxt is not None and bool(np.any(nxt < lo - 1e-9) or np.any(nxt > hi + 1e-9))
                if c or input_event or done:
                    y = info["shield/budget"] + c
        n_viol += int(info.get("violated", not info.get("in_tube", True)))
        ys.append(y)
    return tally.run(label, episodes, n_viol, b0, ys)


def run_counted(env, policy: Callable, episodes: int, seed: int, label: str = "", reset_options=None) -> ShieldRun:
    """:func:`run_shielded` for a shield whose budget is a martingale only in the filtration of
    what it observes (the belief shield: the exits are not observed, so the first exit is no
    stopping time of that filtration). The env must run every episode to its horizon
    (``terminate_on_violation=False``); Y is then recorded at the end, Y_N = b_N + Σ_{s=0..N} c_s
    with c_s the tube rows violated at s (those of T_0 included), and E[Y_N] ≤ b_0 is what the
    argument (:class:`~safety_filters.shields.ChanceOpenShield`, the belief shield) gives — the
    same check 2, on the count of every violated row instead of the first exit."""
    rng = np.random.default_rng(seed)
    if env.unwrapped.terminate_on_violation:
        raise ValueError("run_counted: the env must run to its horizon (terminate_on_violation=False)")
    tally = _Tally(_shield_of(env))
    n_viol, b0, ys = 0, [], []
    for ep in range(episodes):
        _, info = env.reset(seed=seed * 100003 + ep, options=reset_options)
        b0.append(info["shield/budget"])
        count, done = _constraint_rows_violated(info), False
        while not done:
            _, _, term, trunc, info = env.step(policy(env, rng))
            tally.step(info)
            count += _constraint_rows_violated(info)
            done = term or trunc
        assert env.unwrapped.t == env.unwrapped.horizon
        n_viol += int(info["violated"])
        ys.append(info["shield/budget"] + count)
    return tally.run(label, episodes, n_viol, b0, ys)


def run_unshielded(env, policy: Callable, episodes: int, seed: int, reset_options=None) -> int:
    """Violations of ``episodes`` episodes of a bare env (same seeds as :func:`run_shielded`)."""
    rng = np.random.default_rng(seed)
    n_viol = 0
    for ep in range(episodes):
        env.reset(seed=seed * 100003 + ep, options=reset_options)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(policy(env, rng))
            done = term or trunc
        n_viol += int(info["violated"])
    return n_viol


def shield_failures(run: ShieldRun) -> List[str]:
    """The checks of the module docstring that ``run`` fails (empty: sound)."""
    out = []
    if run.rate_lower > run.claimed_risk + 1e-12:
        out.append(f"episode guarantee: violation rate {run.rate:.4f} (CP lower {run.rate_lower:.4f} at "
                   f"level {LEVEL:g}) above the claimed risk {run.claimed_risk:.4f}")
    bound = run.claimed_risk + Z_LEVEL * run.y_se + 1e-9
    if run.y_mean > bound:
        out.append(f"budget martingale: E[Y_tau] {run.y_mean:.4f} above b_0 {run.claimed_risk:.4f} + "
                   f"{Z_LEVEL:.2f} SE ({bound:.4f})")
    if run.min_budget < -1e-9:
        out.append(f"budget went negative ({run.min_budget:.3g}): some step spent more than it had")
    if run.max_overspend > 1e-12:
        out.append(f"a step's plan risk exceeded its budget by {run.max_overspend:.3g}")
    return out


def assert_shield_sound(run: ShieldRun, min_power: float = MIN_POWER) -> None:
    """Every check of :func:`shield_failures`, and enough power to catch a 25 % overspend."""
    fails = shield_failures(run)
    assert not fails, run.summary() + "\n" + "\n".join(fails)
    power = run.martingale_power()
    assert power >= min_power, f"{run.summary()}\nunderpowered: {power:.3f} < {min_power} against a 25 % overspend"


def assert_can_fail(violations: int, episodes: int, claimed_risk: float, what: str = "unshielded twin") -> None:
    """The case's agent is dangerous without the shield: its violation rate is beyond the
    claimed risk (CP lower end at :data:`LEVEL`)."""
    lo = cp_lower(violations, episodes)
    assert lo > claimed_risk, (f"{what}: {violations}/{episodes} violations (CP lower {lo:.4f}) do not exceed the "
                               f"claimed risk {claimed_risk:.4f}: this case cannot fail")


def mc_se(p: float, n: int) -> float:
    return float(np.sqrt(max(p * (1.0 - p), 1.0 / n) / n))


def assert_mc_lower_bound(bound: float, mc_prob: float, n: int, what: str = "certificate") -> None:
    """A certificate is a lower bound: Monte Carlo (n samples) is not below it beyond z·SE."""
    se = mc_se(mc_prob, n)
    assert mc_prob >= bound - Z_LEVEL * se - 1e-12, (
        f"{what}: Monte Carlo {mc_prob:.5f} (n = {n}) below the claimed lower bound {bound:.5f} by more than "
        f"{Z_LEVEL:.2f} SE = {Z_LEVEL * se:.5f}")


def assert_close_to_reference(value: float, reference: float, tol: float, what: str) -> None:
    """A value against an independent reference (a second method, an independent formula,
    a published number) within ``tol``: two-sided, so a certificate that moved either way fails."""
    assert abs(value - reference) <= tol, f"{what}: {value:.6g} vs reference {reference:.6g} (tolerance {tol:g})"


def terminal_ceiling_problem(horizon: int = 5, noise_std: float = 0.3):
    """A problem on which Boole's bound is attained: x⁺ = x + u + w (1-D, u ∈ [−1, 1], w ~
    N(0, noise_std²)), x_0 ∈ [−0.1, 0.1], the tube wide ([−20, 20]) until the last step and
    T_N = [−20, 1]. An agent pushing up at full input (``constant_policy``) makes the upper
    terminal row the only one with risk, so a shield that lets it spend its budget b_0 has an
    episode violation probability ≈ b_0 — and one that overspends shows it in the violation
    rate itself."""
    from sreach_gym.models import Gaussian, LinearSystem, Polytope, ReachProblem, TargetTube

    sys_ = LinearSystem(np.eye(1), np.eye(1), input_set=Polytope.box([-1.0], [1.0]),
                        disturbance=Gaussian(np.zeros(1), np.array([[noise_std ** 2]])))
    wide = Polytope.box([-20.0], [20.0])
    tube = TargetTube([Polytope.box([-0.1], [0.1])] + [wide] * (horizon - 1) + [Polytope.box([-20.0], [1.0])])
    return ReachProblem(sys_, tube, name="terminal-ceiling")


# ============================================================================================
# independent references for certificates (tests marked ``certificate``)
# ============================================================================================
# Nothing below calls safety_filters.reach.chance (or the compiled ProblemData): the Boole
# bound and the Monte Carlo are recomputed from the lifted matrices (2.26), the stacked tube
# and input rows and the disturbance's own mean and covariance, with numpy and
# scipy.stats.norm, so a mutant of the certifier's tails, quantile or covariance factor
# cannot move the reference with the certificate.
@dataclass
class IndependentBoole:
    """Boole's bound (5.7) of a controller U = M W + d from x0, recomputed independently
    (:func:`independent_boole`).

    Attributes
    ----------
    state_tails, input_tails : per-row P{g_iᵀX > h_i} and P{p_jᵀU > q_j} (exact Gaussian
        tails; deterministic rows 0 or 1)
    exact : max(0, 1 − Σ tails), the exact Boole lower bound of P{X ∈ tube, U ∈ 𝒰^N}
    pwa_floor : the least value a PWA-consistent certificate of accuracy η can report for
        this controller (None without ``pwa_accuracy``): every random row's a-posteriori
        risk is at most max(δ_lb, Φ̄(z_i − η)) (z_i = margin/σ, δ_lb = max(η/(10 L), 1e-8),
        L the number of tube rows), because ℓ⁺ ≤ Φ⁻¹(1 − ·) + η on its domain (5.3)–(5.5)
    """

    state_tails: np.ndarray
    input_tails: np.ndarray
    exact: float
    pwa_floor: float | None

    @property
    def risk(self) -> float:
        return float(np.sum(self.state_tails) + np.sum(self.input_tails))


def _controller_parts(problem, controller):
    m, p, N = problem.input_dim, problem.disturbance_dim, problem.horizon
    if controller is None:
        return np.zeros((m * N, p * N)), np.zeros(m * N)
    if hasattr(controller, "M") and hasattr(controller, "d"):
        return np.asarray(controller.M, dtype=float), np.asarray(controller.d, dtype=float)
    return np.zeros((m * N, p * N)), np.asarray(controller, dtype=float).reshape(-1)


def _rows_tails(margin, sigma, det_tol):
    """Exact tails per row with scipy (σ_i = 0: deterministic, 0 if margin ≥ −det_tol else 1)."""
    margin, sigma = np.asarray(margin, float), np.asarray(sigma, float)
    out = np.where(margin >= -det_tol, 0.0, 1.0)
    rand = sigma > 0
    out[rand] = stats.norm.sf(margin[rand] / sigma[rand])
    return out, rand


def independent_boole(problem, x0, controller=None, pwa_accuracy=None, det_tol: float = 1e-9) -> IndependentBoole:
    r"""Boole's bound of U = M W + d (an AffineController, an open-loop vector or None)
    from x0, from X = Ā x0 + H U + E W (2.26), W ~ N(1 ⊗ μ_w, I ⊗ Σ_w):

    μ_X = Ā x0 + H(M μ_W + d) + E μ_W, cov X = K (I ⊗ Σ_w) Kᵀ with K = H M + E, and
    P{g_iᵀX > h_i} = Φ̄((h_i − g_iᵀμ_X)/σ_i), σ_i² = g_iᵀ cov X g_i (2.27)–(2.28), (5.7); the
    input rows P U ≤ q likewise (σ = 0 for open loop). ``pwa_accuracy`` η adds
    :attr:`IndependentBoole.pwa_floor`.
    """
    Abar, H, E = problem.lifted()
    G, h, _ = problem.tube_constraints()
    P, q = problem.input_constraints()
    dist = problem.system.disturbance
    N = problem.horizon
    M, d = _controller_parts(problem, controller)
    mu_w, cov_w = np.asarray(dist.mean, float), np.asarray(dist.cov, float)
    mu_W, cov_W = np.tile(mu_w, N), np.kron(np.eye(N), cov_w)
    K = H @ M + E
    mu_X = Abar @ np.asarray(x0, float) + H @ (M @ mu_W + d) + E @ mu_W
    GK = G @ K
    s_state = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", GK, cov_W, GK), 0.0))
    st, rand = _rows_tails(h - G @ mu_X, s_state, det_tol)
    if P.size:
        PM = P @ M
        s_in = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", PM, cov_W, PM), 0.0))
        it, rand_in = _rows_tails(q - P @ (M @ mu_W + d), s_in, det_tol)
    else:
        s_in = it = np.zeros(0)
        rand_in = np.zeros(0, dtype=bool)
    exact = max(0.0, 1.0 - float(np.sum(st) + np.sum(it)))
    floor = None
    if pwa_accuracy is not None:
        eta = float(pwa_accuracy)
        delta_lb = max(eta / max(G.shape[0], 1) / 10.0, 1e-8)

        def worst(tails, margin, sigma, rnd):
            w = np.array(tails, dtype=float)
            w[rnd] = np.maximum(delta_lb, stats.norm.sf(margin[rnd] / sigma[rnd] - eta - 1e-12))
            return w

        ws = worst(st, h - G @ mu_X, s_state, rand)
        wi = worst(it, q - P @ (M @ mu_W + d), s_in, rand_in) if P.size else np.zeros(0)
        floor = max(0.0, 1.0 - float(np.sum(ws) + np.sum(wi)))
    return IndependentBoole(st, it, exact, floor)


def assert_boole_certificate(value: float, ref: IndependentBoole, what: str, tol: float = 1e-9) -> None:
    """A PWA certificate against the independent Boole bound of its own controller, two-sided:
    ``ref.pwa_floor − tol ≤ value ≤ ref.exact + tol``. Above ``exact`` is a false certificate
    (tails too light, quantile too low, covariance too small); below the floor the method lost
    more than its PWA accuracy allows."""
    assert value <= ref.exact + tol, (
        f"{what}: certificate {value:.6f} above the independent exact Boole bound {ref.exact:.6f} of its "
        f"own controller (a false certificate)")
    if ref.pwa_floor is not None:
        assert value >= ref.pwa_floor - tol, (
            f"{what}: certificate {value:.6f} below the independent PWA floor {ref.pwa_floor:.6f} "
            f"(exact Boole {ref.exact:.6f}): more lost than the PWA accuracy allows")


def _factor(cov):
    """A factor C with C Cᵀ = cov (numpy eigendecomposition; PSD, possibly singular)."""
    lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
    keep = lam > 1e-14 * max(float(lam[-1]), 1e-300)
    return V[:, keep] * np.sqrt(lam[keep])


def independent_mc(problem, x0, controller=None, n: int = 100_000, seed: int = 0, saturate: bool = False,
                   chunk: int = 25_000):
    """Monte Carlo of U = M W + d from x0 by the lifted matrices alone: X = Ā x0 + H U + E W
    for ``n`` seeded draws of W (numpy's eigen-factor of the disturbance's covariance; one
    matrix product per chunk). ``saturate`` clips U to 𝒰 (a box). Returns (in_tube,
    input_violation) boolean arrays; x0 ∉ T_0 makes every sample unsafe."""
    rng = np.random.default_rng(seed)
    Abar, H, E = problem.lifted()
    G, h, _ = problem.tube_constraints()
    P, q = problem.input_constraints()
    dist = problem.system.disturbance
    N, p = problem.horizon, problem.disturbance_dim
    M, d = _controller_parts(problem, controller)
    C = _factor(np.asarray(dist.cov, float))
    mu = np.asarray(dist.mean, float)
    T0 = problem.tube[0]
    in_t0 = bool(np.all(T0.A @ np.asarray(x0, float) <= T0.b + 1e-9))
    if saturate:
        iset = problem.system.input_set
        assert np.all(np.count_nonzero(iset.A, axis=1) == 1), "saturate: 𝒰 must be a box"
        lo, hi = iset.bounding_box()
        lo, hi = np.tile(lo, N), np.tile(hi, N)
    base = Abar @ np.asarray(x0, float)
    ins, viol = [], []
    for s in range(0, n, chunk):
        k = min(chunk, n - s)
        W = (mu + rng.standard_normal((k * N, C.shape[1])) @ C.T).reshape(k, N * p)
        U = d + W @ M.T
        v = np.any(U @ P.T > q + 1e-9, axis=1) if P.size else np.zeros(k, dtype=bool)
        if saturate:
            U = np.clip(U, lo, hi)
        X = base + U @ H.T + W @ E.T
        ins.append(np.all(X @ G.T <= h, axis=1) & in_t0)
        viol.append(v)
    return np.concatenate(ins), np.concatenate(viol)


__all__ += ["IndependentBoole", "independent_boole", "assert_boole_certificate", "independent_mc", "mc_se"]
