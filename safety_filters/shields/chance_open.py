r"""``chance-open`` shield: open-loop plans, risk-budget tracking (see :mod:`.base`).

Plans are open-loop input sequences U_t = (u_t, ..., u_{N−1}) ∈ 𝒰^{N−t} for the remaining
horizon. The chance constraints are exactly those of chance-open (5.15), assembled by
:class:`~safety_filters.reach.chance.ChanceOpenLP` on the *sub-problem* from time t
(dynamics from t, tube T_t..T_N, x_t only in the tube rows' right-hand sides), with its
budget row Σδ ≤ b switched on — no second formulation of the chance constraints:

.. math::

    g_i^\top(\mu^{x_t}_X + H_t U) + \sigma_i z_i \le h_i,\quad
    z_i \ge m_j\delta_i + c_j,\quad \delta_{lb}\le\delta_i\le 0.5,\quad
    \textstyle\sum_i \delta_i \le b_t,\quad U \in \mathcal U^{N-t},

(Boole (5.7), ℓ⁺ ≥ Φ⁻¹(1−·) (5.2)). Per step, at most two solves on models built once per
(env, start time):

1. *admissibility* (the fast path): u_t fixed to the proposal (column bounds), minimise Σδ.
   If the exact Boole risk of the resulting plan is ≤ b_t the proposal is applied
   unchanged (``intervened = False``). A proposal equal to the fallback's first input needs
   no solve at all.
2. *projection*: minimise ‖u_t − u_rl‖ subject to the LP above (plus 1e-6·Σδ to prefer the
   safer of equally close plans), an LP solved by HiGHS from a warm basis: L1, L∞, and —
   for m ≥ 2 — L2 as a polyhedral norm max_k d_kᵀW^{1/2}(u − r) over 32 unit directions
   (within cos(π/32), 0.5 %, of the weighted L2 distance; for m = 1 every weighted norm has
   the same minimiser, so L2 is exact). Measured alternatives on CWH (m = 2): HiGHS' QP
   solver with a 2×2 Hessian on u_t did not return within 60 s; OSQP (set up once,
   ``update(q, u)``, warm-started) took 476 ms median and failed to reach "solved" on 193
   of 250 steps (the PWA epigraph rows are badly scaled for ADMM). A true L2 projection is
   a small SOCP/QP that Clarabel can solve in a few ms, but it would miss the 1 ms target.

Both candidates are verified with the exact risk (:mod:`.base`); a solver's tolerance can
therefore never weaken the certificate, only cost a fallback.

Size: the per-step LPs use ``step_pwa_accuracy`` (default 3e-2, 14 PWA pieces) instead of
the certifiers' 1e-3 (76–88 pieces): on CWH a solve drops from 2.5–7 ms to ~0.5 ms. The
reset plan is still synthesised with ``pwa_accuracy`` (1e-3).
"""

from __future__ import annotations

import threading
import weakref

import numpy as np

from safety_filters.reach import chance_open as _co
from safety_filters.reach.chance import ChanceOpenLP, boole_risk

from ._solvers import run_highs
from .base import Shield, sub_problem

__all__ = ["ChanceOpenShield", "StepModel"]

#: Weight of Σδ in the projection objective (tie-break toward the safer plan).
RISK_TIE_BREAK = 1e-6


class StepModel:
    """Solver models for the sub-problem from time t (built once per problem, options)."""

    def __init__(self, problem, t, pwa_accuracy, norm, weights, form="lambda"):
        import highspy

        sp_ = sub_problem(problem, t)
        self.sub = sp_
        b = ChanceOpenLP(sp_, pwa_accuracy, budget_row=True, form=form)
        self.builder = b
        m = problem.input_dim
        self.m = m
        self.rows_tube = np.arange(b.rows_tube.start, b.rows_tube.stop, dtype=np.int32)
        self.tube_lower = np.full(self.rows_tube.size, -highspy.kHighsInf)
        self.u0 = np.arange(b.cols_U.start, b.cols_U.start + m, dtype=np.int32)
        self.lock = threading.Lock()
        # (1) admissibility model: min Σδ, budget row off, u_t fixed per call
        h = b.to_highs(x0=np.zeros(sp_.state_dim))
        h.changeRowBounds(b.row_budget, -highspy.kHighsInf, highspy.kHighsInf)
        self.fix = h
        # (2) projection model
        self.norm = norm
        w = np.asarray(weights, dtype=float)
        self.weights = w
        hp = b.to_highs(x0=np.zeros(sp_.state_dim))
        cost = RISK_TIE_BREAK * np.asarray(b.cost, dtype=float)  # 1e-6 Σδ (either LP form)
        hp.changeColsCost(b.n_cols, np.arange(b.n_cols, dtype=np.int32), cost)
        n0 = b.n_cols
        D, s_of_row, n_s = norm_rows(m, norm, w)
        hp.addCols(n_s, np.ones(n_s), np.zeros(n_s), np.full(n_s, highspy.kHighsInf), 0,
                   np.zeros(n_s, dtype=np.int32), np.array([], dtype=np.int32), np.array([]))
        # rows: s_k − D_k u ≥ −D_k r
        starts, idx, val = [], [], []
        for k in range(D.shape[0]):
            starts.append(len(idx))
            idx.append(n0 + int(s_of_row[k]))
            val.append(1.0)
            for j in range(m):
                if D[k, j] != 0:
                    idx.append(int(self.u0[j]))
                    val.append(-float(D[k, j]))
        nr = D.shape[0]
        hp.addRows(nr, np.full(nr, -highspy.kHighsInf), np.full(nr, highspy.kHighsInf), len(idx),
                   np.array(starts, dtype=np.int32), np.array(idx, dtype=np.int32), np.array(val))
        self.abs_rows = np.arange(b.n_rows, b.n_rows + nr, dtype=np.int32)
        self.D = D
        self.proj = hp

    # ------------------------------------------------------------------ solves
    def fixed_first(self, x, u):
        b = self.builder
        with self.lock:
            h = self.fix
            h.changeRowsBounds(self.rows_tube.size, self.rows_tube, self.tube_lower, b.tube_row_upper(x))
            h.changeColsBounds(self.m, self.u0, u, u)
            code, sol = run_highs(h)
        if sol is None:
            return code, None
        U = np.array(sol[b.cols_U])
        U[: self.m] = u
        return code, U

    def project(self, x, r, budget):
        import highspy

        b = self.builder
        with self.lock:
            h = self.proj
            h.changeRowsBounds(self.rows_tube.size, self.rows_tube, self.tube_lower, b.tube_row_upper(x))
            h.changeRowBounds(b.row_budget, -highspy.kHighsInf, float(budget))
            lo = -(self.D @ r)
            h.changeRowsBounds(self.abs_rows.size, self.abs_rows, lo, np.full(lo.size, highspy.kHighsInf))
            code, sol = run_highs(h)
        if sol is None:
            return code, None
        return code, np.array(sol[b.cols_U])


def norm_rows(m: int, norm: str, w):
    """(D, s_of_row, n_s): the distance ‖u − r‖ as min Σ s subject to s_{k} ≥ D_k (u − r).

    L1 (and every weighted norm when m = 1, where they share the minimiser): s_j ≥ ±w_j (u_j −
    r_j), n_s = m. L∞: one s ≥ ±w_j (u_j − r_j). L2 (m ≥ 2): one s ≥ d_kᵀ W^{1/2}(u − r) over
    unit directions d_k — a polyhedral norm within a factor cos(π/32) (0.5 %) of the weighted
    L2 norm for m = 2 (HiGHS' QP solver is not usable here, see the module docstring).
    """
    w = np.asarray(w, dtype=float)
    if norm == "l1" or m == 1:
        D = np.repeat(np.diag(w), 2, axis=0) * np.tile([-1.0, 1.0], m)[:, None]
        return D, np.repeat(np.arange(m), 2), m
    dirs = _directions(m) if norm == "l2" else np.vstack([np.eye(m), -np.eye(m)])
    scale = np.sqrt(w) if norm == "l2" else w
    D = dirs * scale[None, :]
    return D, np.zeros(D.shape[0], dtype=int), 1


def _directions(m: int) -> np.ndarray:
    """Unit directions whose polar polytope approximates the L2 ball in R^m."""
    if m == 2:
        K = L2_DIRECTIONS
        a = 2 * np.pi * np.arange(K) / K
        return np.column_stack([np.cos(a), np.sin(a)])
    dirs = [np.eye(m), -np.eye(m)]
    if m <= 4:
        import itertools

        signs = np.array(list(itertools.product([-1.0, 1.0], repeat=m)))
        dirs.append(signs / np.sqrt(m))
    return np.vstack(dirs)


#: Directions of the polyhedral L2 norm for m = 2 (distance within cos(π/32) ≈ 0.5 % of L2).
L2_DIRECTIONS = 32


_MODELS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


def step_model(problem, t, pwa_accuracy, norm, weights, form="lambda") -> StepModel:
    """The cached :class:`StepModel` of (problem, t, options)."""
    key = (t, float(pwa_accuracy), norm, tuple(np.asarray(weights, float).tolist()), form)
    with _LOCK:
        per = _MODELS.get(problem)
        if per is None:
            per = _MODELS[problem] = {}
        mdl = per.get(key)
    if mdl is None:
        mdl = StepModel(problem, t, pwa_accuracy, norm, weights, form)
        with _LOCK:
            per[key] = mdl
    return mdl


class ChanceOpenShield(Shield):
    """Risk-budget shield with open-loop plans (module docstring; semantics in :mod:`.base`).

    Parameters
    ----------
    problem : ReachProblem
    alpha : float
        Certification threshold at reset (default 0.8).
    norm, weights, pwa_accuracy, match_tol
        See :class:`~safety_filters.shields.base.Shield`.
    """

    method = "chance-open"

    # -------------------------------------------------------------- plan type: U (m(N−t),)
    def _synthesise(self, x0):
        res = _co.solve(self.problem, x0, pwa_accuracy=self.pwa_accuracy)
        if not res.success:
            return None, f"chance-open: {res.status}: {res.message}"
        return np.array(res.controller.d, dtype=float), f"chance-open LP bound {res.probability:.6g}"

    def _trivial_plan(self, t, x):
        mid = 0.5 * (self.u_lo + self.u_hi)
        return np.tile(mid, self.N - t)

    def _exact_risk(self, t, x, plan):
        return boole_risk(sub_problem(self.problem, t), x, plan).total

    def _first_input(self, plan):
        return plan[: self.m]

    def _clip_plan(self, plan):
        k = plan.size // self.m
        return np.minimum(np.maximum(plan, np.tile(self.u_lo, k)), np.tile(self.u_hi, k))

    def _shift(self, t, plan, x, u, x_next):
        return np.array(plan[self.m:])

    def _model(self, t):
        return step_model(self.problem, t, self.step_pwa_accuracy, self.norm, self.weights)

    def _fixed_first(self, t, x, u, plan):
        return self._model(t).fixed_first(x, u)

    def _project(self, t, x, u, budget, plan):
        return self._model(t).project(x, u, budget)

    def prepare(self):
        """Build every per-step model now (otherwise they are built on first use)."""
        for t in range(self.N):
            self._model(t)
        return self
