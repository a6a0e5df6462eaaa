r"""Obstacle shield for ``StochasticObstacles-v0``: risk-budget tracking with linearised avoidance.

Model. The robot is the env's ``problem`` (double integrator, box input, the viability tube
safe region × velocity box; robot noise optional). Obstacle j follows its linear Gaussian
model x⁺ = A x + F a, a ~ N(μ_j, Σ_j) (``env.unwrapped.obstacle_models``, (3.58)), so from
its observed state at time t its position k steps ahead is Gaussian with mean μ_j(k) and
covariance Σ_j(k) (forward reachability, :meth:`ObstacleModel.predict`).

Avoidance rows. "Robot and obstacle j do not touch at time t+k" is ‖p_r − p_j‖ ≥ r_j
(r_j = radius sum, ``env.unwrapped.safe_separation``: the obstacle's shape augmented by the
robot's, §3.7.1). It is linearised as in successive convexification (§3.7): with a unit
normal n (from the obstacle's predicted mean toward the previous plan's robot position),

.. math::

    n^\top (p_r - p_j) \ge r_j \;\Rightarrow\; \lVert p_r - p_j\rVert \ge r_j
    \quad(\text{Cauchy–Schwarz}),

so P{touch} ≤ P{nᵀ p_j − nᵀ p_r > −r_j} = 1 − Φ(margin/σ), margin = nᵀ(p̄_r − μ_j(k)) − r_j,
σ² = nᵀ(Σ_j(k) + Σ_r(k)) n (robot and obstacles independent). These rows are a
:class:`~safety_filters.reach.chance.ChanceRows` block stacked under the tube rows in the same
risk-allocation LP (5.15) (:class:`~safety_filters.shields.step_lp.StepLP`, the ℓ⁺ chords of
Alg. 5), and their exact tails join the exact Boole risk.

Budget tracking with re-linearisation (why it stays a supermartingale). A plan is (U,
normals): the half-spaces are part of the plan. Under a fixed plan each row's conditional
violation probability is a martingale (the obstacles' accelerations are i.i.d. and
independent of the robot), exactly as in :mod:`.base`. At t+1 the shield re-observes the
obstacles and re-linearises each remaining row about the previous plan's remainder; per row it
keeps whichever normal (old or new) gives the smaller conditional violation probability of
the remainder. The budget b_{t+1} is the sum of these minima: E[b_{t+1} + c_{t+1} | F_t] ≤
E[old-normal continuation + c_{t+1} | F_t] = R_t(π_t) ≤ b_t, and every row's event contains
the touching event of its (obstacle, time). Hence

    P{the robot touches an obstacle at a sampling instant, or leaves the tube, by N} ≤ b_0

for any agent, **under the linear Gaussian obstacle models**.

What the certificate covers — exactly. Horizon: the env's whole episode t = 0..N
(plans always run to N). Events: robot outside safe region × velocity box at t = 1..N, or
centre distance < r_j at a sampling instant t = 1..N (the env's ``collision`` without
``continuous_collision``). Model: robot linear (exact in the env); obstacles linear
Gaussian. In the env's default scene that is exactly how pymunk moves them (no walls, no
obstacle–obstacle contacts; the robot–obstacle contact pymunk detects is the violation, and
``sreach_gym.envs.obstacle_moments`` checks model = env by regression), so the certificate is
about the scene itself. The contact-rich scene (``contacts=True``: walls and elastic
obstacle contacts) is outside the model: after a contact the shield re-observes the
obstacle and the plan adapts, but the probability statement made before the contact is
about the model, not that scene (benchmarks/bench_shields.py measures it).

Reset synthesis: successive convexification from a zero-input plan — linearise, solve the
min-risk LP, re-linearise about its solution, a few rounds; keep the plan with the smallest
exact risk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from safety_filters.reach.chance import ChanceRows, gaussian_tail, pwa_quantile

from .base import Shield
from .plans import OpenLoopPlan
from .step_lp import StepLP
from .step_rows import StepRows, kernels

__all__ = ["ObstacleShield", "ObstaclePlan", "simulate_model_exact"]


@dataclass(frozen=True)
class ObstaclePlan(OpenLoopPlan):
    """An open-loop plan with the unit normals (K, J, 2) of its linearised avoidance rows:
    the half-spaces are part of the plan (module docstring)."""

    normals: np.ndarray = None


class ObstacleShield(Shield):
    """Risk-budget shield for a robot among linear-Gaussian obstacles (module docstring).

    Parameters
    ----------
    problem : ReachProblem
        The robot (state [p_x, p_y, v_x, v_y, ...]: positions are the first two coordinates).
    obstacle_models : sequence of ObstacleModel
        A, F, noise and radius of each obstacle (``env.unwrapped.obstacle_models``).
    separations : (J,) array
        Touching distances r_j (``env.unwrapped.safe_separation``).
    alpha : float
    convexification_rounds : int
        Rounds of successive convexification at reset (default 4).
    norm, weights, pwa_accuracy, step_pwa_accuracy, match_tol, reset_budget, override
        See :class:`~safety_filters.shields.base.Shield`.

    Call :meth:`set_obstacles` with the observed obstacle states before :meth:`reset` and
    before every :meth:`observe` (``ShieldWrapper`` does, through :meth:`sync`).
    """

    method = "chance-open-obstacles"

    def __init__(self, problem, obstacle_models, separations, alpha: float = 0.8, *,
                 convexification_rounds: int = 4, **kwargs):
        super().__init__(problem, alpha, **kwargs)
        self.models = list(obstacle_models)
        if not self.models:
            raise ValueError("obstacle_models: expected at least one obstacle")
        self.J = len(self.models)
        sep = np.asarray(separations, dtype=float).reshape(-1)
        if sep.size != self.J or np.any(~np.isfinite(sep)) or np.any(sep <= 0):
            raise ValueError(f"separations: expected {self.J} positive numbers, got {separations!r}")
        self.sep = sep
        self.rounds = int(convexification_rounds)
        if self.rounds < 1:
            raise ValueError(f"convexification_rounds: expected a positive integer, got {convexification_rounds!r}")
        if problem.state_dim < 2:
            raise ValueError("problem: the robot state must start with its 2-D position")
        self._X_obs = None
        self._pred = None
        self._step_lp = None
        self._obs_rows = None  # (key, normals, StepRows) of the last plan family
        self._avoid_risk = None  # (normals, U, t, avoidance tails) of the last refined plan

    @classmethod
    def from_env(cls, env, **kwargs) -> "ObstacleShield":
        cls.check_measurements(env)
        base = env.unwrapped
        return cls(base.problem, base.obstacle_models, base.safe_separation, **kwargs)

    def sync(self, env) -> None:
        self.set_obstacles(env.unwrapped.obstacle_states)

    def overlays(self, env, alpha: float = 1e-3, steps: int = 13):
        """Keep-out polytopes (Alg. 4 outer sets, Boole-split over the obstacles (3.62)) of every
        obstacle for the next ``steps`` steps, from the obstacles' current states (rendering
        only; the shield certifies its own avoidance rows)."""
        from safety_filters.reach.occupancy import keep_out_sets

        base = env.unwrapped
        if base.t is None:
            return None
        k = max(1, min(int(steps), base.horizon - base.t))
        sets = keep_out_sets(base.rigid_body_obstacles(), alpha, range(1, k + 1), method="minkowski")
        return [s.outer for per_tau in sets.values() for s in per_tau]

    # -------------------------------------------------------------- obstacle predictions
    def set_obstacles(self, X) -> None:
        """Observed obstacle states (J, 4); predictions are recomputed on the next use."""
        X = np.array(X, dtype=float)
        if X.shape[0] != self.J or not np.all(np.isfinite(X)):
            raise ValueError(f"obstacles: expected {self.J} finite obstacle states, got shape {X.shape}")
        self._X_obs = X
        self._pred = None
        self._step_lp = None
        self._obs_rows = None

    def _predictions(self, t):
        """(means (K, J, 2), covs (K, J, 2, 2)) of the obstacle positions at times t+1..N."""
        if self._pred is not None and self._pred[0] == t:
            return self._pred[1], self._pred[2]
        if self._X_obs is None:
            raise RuntimeError("ObstacleShield: call set_obstacles(X) first")
        K = self.N - t
        means = np.empty((K, self.J, 2))
        covs = np.empty((K, self.J, 2, 2))
        for j, mdl in enumerate(self.models):
            mu, S = mdl.predict(self._X_obs[j], K)
            means[:, j] = mu[1:, :2]
            covs[:, j] = S[1:, :2, :2]
        self._pred = (t, means, covs)
        return means, covs

    def _robot(self, t, x, U):
        """Mean robot positions (K, 2) at t+1..N, and their covariances (K, 2, 2)."""
        data = self.data(t)
        pos = (data.Abar @ x + data.H @ U + self._e_mu_w(t)).reshape(data.N, data.n)[:, :2]
        return pos, self._robot_cov(t)

    def _e_mu_w(self, t):
        """E μ_W of the tail data from t (the disturbance's mean effect on the lifted states)."""
        data = self.data(t)
        return data.memo("E-mu_W", lambda: data.E @ data.mu_W)

    def _robot_cov(self, t):
        """The robot's position covariances (K, 2, 2) at t+1..N (they do not depend on the plan)."""
        data = self.data(t)
        n, K = data.n, data.N

        def position_cov():
            XS = data.XS.reshape(K, n, -1)[:, :2, :]
            return np.einsum("kir,kjr->kij", XS, XS)

        return data.memo("robot-position-cov", position_cov)

    def _rows(self, t, x, U, normals):
        """margin (L,), σ (L,) of the avoidance rows of plan (U, normals) from x at t (the step
        path's arrays, :meth:`_avoidance_arrays`: margin = r − X x − A U)."""
        A, X, r, sig = self._avoidance_arrays(t, normals)
        return r - X @ x - A @ U, sig

    def _normals_about(self, t, x, U):
        means, _ = self._predictions(t)
        pr, _ = self._robot(t, x, U)
        diff = pr[:, None, :] - means
        nrm = np.linalg.norm(diff, axis=2, keepdims=True)
        return np.where(nrm > 1e-12, diff / np.maximum(nrm, 1e-300), np.array([1.0, 0.0]))

    # -------------------------------------------------------------- plans: (U, normals)
    def _tube_arrays(self, t):
        """(A, X, r, σ) of the tube rows from time t (open loop; σ = 0 rows deterministic when
        the robot is), kept with the tail data."""
        data = self.data(t)

        def build():
            rows = ChanceRows.open_loop(data)
            return (np.ascontiguousarray(rows.coeffs.toarray()), np.ascontiguousarray(data.GA),
                    np.array(rows.rhs), np.array(rows.sigma))

        return data.memo("shield-obstacle-tube-arrays", build)

    def _avoidance_arrays(self, t, normals):
        """(A, X, r, σ) of the linearised avoidance rows (module docstring) for ``normals`` and
        the obstacles' current predictions: margin = r − X x − A U with
        A = −nᵀ H_pos, X = −nᵀ Ā_pos, r = −r_j − nᵀ μ_j(k) + nᵀ (E μ_W)_pos."""
        data = self.data(t)
        n, K, m = data.n, data.N, self.m
        means, covs = self._predictions(t)
        L = K * self.J
        A, X, r, sig = np.empty((L, m * K)), np.empty((L, n)), np.empty(L), np.empty(L)
        kernels().avoidance_arrays(np.ascontiguousarray(normals), data.H.reshape(K, n, m * K),
                                   data.Abar.reshape(K, n, n), self._e_mu_w(t).reshape(K, n), means, covs,
                                   self._robot_cov(t), self.sep, A, X, r, sig)
        return A, X, r, sig

    def step_rows(self, t, plan=None):
        """The compiled rows of ``plan``'s family from time t: the tube rows and the avoidance
        rows linearised about ``plan.normals`` with the obstacles' current predictions (built
        once per step and set of normals: they change with every observation)."""
        if plan is None or getattr(plan, "normals", None) is None or self._X_obs is None:
            return None
        key = (t, id(plan.normals), id(self._X_obs))
        cached = self._obs_rows
        if cached is not None and cached[0] == key and cached[1] is plan.normals:
            return cached[2]
        rows = self._tube_rows(t).stacked(*self._avoidance_arrays(t, plan.normals))
        self._obs_rows = (key, plan.normals, rows)
        return rows

    def _tube_rows(self, t) -> StepRows:
        """The tube rows alone, compiled (for the risk of a plan whose normals have no rows yet)."""
        data = self.data(t)

        def build():
            At, Xt, rt, st = self._tube_arrays(t)
            return StepRows.from_arrays(At, Xt, rt, st, data.input_lower, data.input_upper, self.m, window=self.window)

        return data.memo(("shield-obstacle-tube-rows", self.window), build)

    def risk(self, t, x, plan):
        """R_t of (U, normals): the compiled rows' risk when the step's rows are those of the
        plan's normals, else the tube rows' plus the avoidance rows' exact tails (the same sum)."""
        cached = self._obs_rows
        if cached is not None and cached[1] is plan.normals and cached[0][0] == t \
                and cached[0][2] == id(self._X_obs):
            rows = cached[2]
            return float(rows.risk(self._row_offset(rows, x), plan.U))
        tube_rows = self._tube_rows(t)
        tube = float(tube_rows.risk(tube_rows.offset(x), plan.U))
        hit = self._avoid_risk
        if hit is not None and hit[0] is plan.normals and hit[1] is plan.U and hit[2] == t:
            return tube + hit[3]
        margin, sig = self._rows(t, x, plan.U, plan.normals)
        return tube + float(np.sum(gaussian_tail(margin, sig)))

    def risk_blocks(self, t, x, plan):
        margin, sig = self._rows(t, x, plan.U, plan.normals)
        return super().risk_blocks(t, x, plan) + [(margin, sig, 0.0)]

    def trivial_plan(self, t, x):
        U = np.tile(np.clip(np.zeros(self.m), self.u_lo, self.u_hi), self.N - t)
        return ObstaclePlan(U, self.m, t, self._normals_about(t, x, U))

    def _lp(self, t, x, normals) -> StepLP:
        """Tube rows + linearised avoidance rows (module docstring) about ``normals`` — built once
        per step (the admissibility and the projection solves of a step share it)."""
        key = (t, x.tobytes(), normals.tobytes(), None if self._X_obs is None else self._X_obs.tobytes())
        if self._step_lp is not None and self._step_lp[0] == key:
            return self._step_lp[1]
        lp = self._build_lp(t, x, normals)
        self._step_lp = (key, lp)
        return lp

    def _build_lp(self, t, x, normals) -> StepLP:
        data = self.data(t)
        K = data.N
        # the avoidance rows of the step path (one formulation, _avoidance_arrays), at x_t:
        # row (k, j): −nᵀ H_pos(k) U + σ z ≤ r − X x_t = −r_j − nᵀ μ_j(k) + nᵀ (Ā x_t + E μ_W)_pos(k)
        G_obs, X_obs, r_obs, sig_obs = self._avoidance_arrays(t, normals)
        pwa = pwa_quantile(self.step_pwa_accuracy, max(data.L + K * self.J, 1), 0.5)
        # x_t is fixed for this LP: its tube rows carry G Ā x_t in the right-hand side, and the
        # rows that hold for every input in the box (interval arithmetic) are left out — sound,
        # since every plan is verified on all rows by its exact risk
        tube = ChanceRows.open_loop(data).with_offset(data.GA @ x)
        tube = tube.subset(np.flatnonzero(tube.screen(pwa, data.input_lower, data.input_upper)))
        rows = ChanceRows.stack(tube, ChanceRows.make(sp.csr_matrix(G_obs), r_obs - X_obs @ x, sig_obs))
        return StepLP(rows, pwa, data.input_lower, data.input_upper, self.m, self.norm, self.weights)

    @staticmethod
    def _offset(t, x):
        return None  # the step LP is built for x_t (its right-hand sides already hold x_t)

    def synthesise(self, t, x):
        """Successive convexification from a zero-input plan: linearise, solve the min-risk LP,
        re-linearise about its solution; the plan with the smallest exact risk."""
        k = self.N - t
        lo, hi = np.tile(self.u_lo, k), np.tile(self.u_hi, k)
        U = np.clip(np.zeros(self.m * k), lo, hi)
        best, best_r = None, np.inf
        for _ in range(self.rounds):
            normals = self._normals_about(t, x, U)
            for cand in (U, "solve"):
                if isinstance(cand, str):
                    _, d = self._lp(t, x, normals).min_risk(self._offset(t, x))
                    if d is None:
                        return best, f"successive convexification: exact risk {best_r:.6g}"
                    U = cand = np.clip(d, lo, hi)
                plan = ObstaclePlan(cand, self.m, t, normals)
                r = self.risk(t, x, plan)
                if r < best_r:
                    best, best_r = plan, r
        return best, f"successive convexification: exact risk {best_r:.6g}"

    def _best_normals(self, t, x, U, normals, with_risk: bool = False):
        """Per row, the normal (the given one or one re-linearised about U) with the smaller
        violation probability: both rows contain the touching event, so either is a valid row.
        With ``with_risk`` also the chosen rows' summed tails."""
        means, covs = self._predictions(t)
        pr, Sr = self._robot(t, x, U)
        K, J = means.shape[:2]
        # both sets' rows (the given normals, and n_new about U) in one compiled call, their exact
        # tails in one vectorised call
        n_new, mg, sg = np.empty((K, J, 2)), np.empty((2, K, J)), np.empty((2, K, J))
        kernels().avoidance_rows(np.ascontiguousarray(pr), means, covs, Sr, np.ascontiguousarray(normals), self.sep,
                                 n_new, mg, sg)
        p = gaussian_tail(mg.ravel(), sg.ravel()).reshape(2, K, J)
        better = p[1] < p[0]
        best = np.where(better[..., None], n_new, normals)
        if with_risk:
            return best, float(np.sum(np.where(better, p[1], p[0])))
        return best

    def refine(self, t, x, plan):
        """The candidate's avoidance rows re-linearised about its own trajectory, row by row
        where that lowers the row's probability (the inputs are unchanged)."""
        normals, avoid = self._best_normals(t, x, plan.U, plan.normals, with_risk=True)
        out = ObstaclePlan(plan.U, self.m, t, normals)
        self._avoid_risk = (out.normals, out.U, t, avoid)  # its avoidance tails, for risk()
        return out

    def shift(self, t, plan, x, u, x_next):
        """Re-linearise each remaining row about the remainder; keep per row the normal (old
        or new) with the smaller conditional violation probability (module docstring)."""
        if plan.steps <= 1:
            return None
        U1 = np.array(plan.U[self.m:])
        return ObstaclePlan(U1, self.m, t + 1, self._best_normals(t + 1, x_next, U1, plan.normals[1:]))

    def __getstate__(self):
        state = super().__getstate__()
        state["_step_lp"] = None  # HiGHS models: rebuilt on first use
        state["_obs_rows"] = None
        state["_avoid_risk"] = None
        return state

    def project(self, t, x, u, budget, fallback):
        lp = self._lp(t, x, fallback.normals)
        code, d = lp.project(None, u, lp.relaxed_budget(None, budget, fallback.U))
        return code, (None if d is None else ObstaclePlan(d, self.m, t, fallback.normals))


def simulate_model_exact(shield: ObstacleShield, x0, X0, policy, rng, episodes: int = 1):
    """Run the shield against the *linear* obstacle models (no pymunk, no contacts).

    The robot follows ``shield.problem.system`` exactly; obstacle j follows
    x⁺ = A x + F a, a ~ N(μ_j, Σ_j) — the model the certificate is about. ``policy(x, X, t, rng)``
    proposes the robot input. Returns ``(violations, mean reset certificate, collisions)``;
    a violation is leaving the tube or touching an obstacle at a sampling instant.
    """
    P = shield.problem
    sys_ = P.system
    models, sep = shield.models, shield.sep
    viol = coll = 0
    certs = []
    for _ in range(episodes):
        x = np.array(x0, dtype=float)
        X = np.array(X0, dtype=float)
        shield.set_obstacles(X)
        certs.append(shield.reset(x)["shield/reset_certificate"])
        for t in range(P.horizon):
            u, _ = shield.filter(policy(x, X, t, rng))
            x = sys_.state_matrix(t) @ x + sys_.input_matrix(t) @ u
            if sys_.disturbance is not None and np.any(sys_.disturbance.cov):
                x = x + sys_.disturbance_matrix(t) @ sys_.disturbance.sample(1, rng)[0]
            for j, mdl in enumerate(models):
                X[j] = mdl.A @ X[j] + mdl.F @ rng.multivariate_normal(mdl.noise.mean, mdl.noise.cov)
            hit = bool(np.any(np.linalg.norm(X[:, :2] - x[:2], axis=1) < sep))
            if hit or not bool(P.tube[t + 1].contains(x)):
                viol += 1
                coll += int(hit)
                break
            shield.set_obstacles(X)
            shield.observe(x)
    return viol, float(np.mean(certs)), coll
