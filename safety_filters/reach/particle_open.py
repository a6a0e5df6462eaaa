r"""Sampling-based open-loop synthesis (§5.6.3): ``particle-open`` and ``voronoi-open``.

Both methods replace P{X ∈ 𝒯} by an empirical frequency over realisations of the
concatenated disturbance W and solve a mixed-integer linear program (MILP) in the open-loop
input U ∈ 𝒰^N and one binary per scenario. They work for **any** disturbance that can be
sampled (the :class:`~sreach_gym.models.RandomVector` interface), Gaussian or not.

``particle-open`` (Lesser, Oishi & Erwin 2013; (5.17))
    .. math::

        \max_{U, z}\ \tfrac1K \textstyle\sum_i z_i \quad\text{s.t.}\quad
        U \in \mathcal U^N,\ z \in \{0,1\}^K,\
        \tilde g_j^\top(\bar A x_0 + H U + E W^{(i)}) - \tilde h_j \le M_{ij}(1 - z_i).

``voronoi-open`` (Sartipizadeh, Vinod, Açıkmeşe & Oishi, ACC 2019)
    Hoeffding sample size K = ⌈−ln β / (2 ε²)⌉, k-means undersampling of the K samples of
    E W into ``n_kmeans`` cells, buffers β_k (the worst cell member per constraint row), a MILP
    over the cells weighted by their sizes, and a re-evaluation of the optimal U on K samples.

Rows of the tube are normalised as in SReachTools (``normalizeForParticleControl``: rows with
h_j ≥ 1e-3 are divided by h_j).

Improvements over SReachTools
-----------------------------
* **Computed big-M.** SReachTools uses one constant C = 100 for every row (its docstring says
  5000). A constant is either too small — then z_i = 0 still constrains U and the MILP can
  lose its optimum or become infeasible — or needlessly large, which weakens the LP
  relaxation. Here every (scenario, row) pair gets the smallest *sufficient* constant

  .. math::

      M_{ij} = \max\big(0,\ \tilde g_j^\top(\bar A x_0 + E W^{(i)}) + \sigma_{\mathcal U^N}(H^\top \tilde g_j) - \tilde h_j\big),

  where σ_{𝒰^N} is the support function of the (bounded) input set, so z_i = 0 relaxes the
  row exactly over all admissible U. Rows with M_ij = 0 are dropped (never violated), and a
  scenario that violates some row for *every* admissible U has z_i fixed to 0. A fixed
  ``big_m`` can still be passed (SReachTools' behaviour); ``extra['big_m_sufficient']`` then
  says whether it was large enough.
* **An honest number.** The MILP value Σz/K is an in-sample, optimistically biased estimate
  (SReachTools' CWH example: 0.94 against a Monte Carlo value of 0.85). Both methods re-evaluate
  the returned U on *fresh*, independent samples and report that frequency as
  ``probability`` with a Hoeffding ``error``; the MILP value is kept in
  ``extra['scenario_value']`` (particle) / ``extra['undersampled_value']`` (voronoi).
  For voronoi the re-evaluation uses a fresh draw of the Hoeffding size K, so Hoeffding's
  inequality applies to the data-dependent U (SReachTools re-uses the clustering samples;
  that in-sample value is in ``extra['in_sample']``).
* **Degenerate MILPs.** When no scenario can be selected (Σz = 0, e.g. voronoi cells in
  high dimension whose buffers are wider than the tube) every U is MILP-optimal and the
  solver's U is arbitrary. Then (option ``refine``) U is replaced by the solution of a
  small LP that keeps the selected scenarios satisfied and maximises the smallest
  standardised margin of the mean trajectory (:func:`_refine_margin`).
* HiGHS is called directly (no modelling layer); the lifted data are cached per problem.

None of these numbers is a certificate: ``is_lower_bound`` is False. ``PointResult.lower`` /
``extra['conservative']`` = estimate − error is the value SReachTools' voronoi-open reports.
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.sparse as sp

from sreach_gym.models import AffineController
from sreach_gym.models.validation import as_generator, check_positive_int, check_probability
from sreach_gym.models.highs import highs_model

from .result import PointResult, Status

__all__ = [
    "solve_particle",
    "solve_voronoi",
    "hoeffding_one_sided_samples",
    "hoeffding_two_sided_error",
]

#: Rows with h_j at least this are divided by h_j (SReachTools' normalizeForParticleControl).
NORMALISE_TOL = 1e-3

#: Selected scenarios must satisfy the (normalised) rows with this margin, which absorbs the
#: MILP's feasibility tolerance (1e-9) and the clipping of U to the input box.
SCENARIO_MARGIN = 1e-7


# --------------------------------------------------------------------------------------------
# Hoeffding helpers
# --------------------------------------------------------------------------------------------
def hoeffding_one_sided_samples(error: float, failure_risk: float) -> int:
    r"""K = ⌈−ln β / (2 ε²)⌉: then P{p̂_K − p ≥ ε} ≤ exp(−2Kε²) ≤ β (Sartipizadeh et al. 2019)."""
    return int(math.ceil(-math.log(failure_risk) / (2.0 * error**2)))


def hoeffding_one_sided_error(n: int, failure_risk: float) -> float:
    r"""ε = sqrt(−ln β / (2n)), the one-sided Hoeffding deviation at confidence 1 − β."""
    return math.sqrt(-math.log(failure_risk) / (2.0 * n))


def hoeffding_two_sided_error(n: int, failure_risk: float) -> float:
    r"""ε = sqrt(ln(2/β) / (2n)): P{|p̂_n − p| ≥ ε} ≤ 2 exp(−2nε²) = β."""
    return math.sqrt(math.log(2.0 / failure_risk) / (2.0 * n))


# --------------------------------------------------------------------------------------------
# input-set helpers (shared with genzps_open)
# --------------------------------------------------------------------------------------------

def _input_support(input_set, C: np.ndarray) -> np.ndarray:
    r"""σ_{𝒰^N}(c) = Σ_t σ_𝒰(c_t) for the rows c of ``C`` (k, mN), c_t the t-th m-block.

    Closed form for boxes, vertex maximum for small bounded sets, HiGHS otherwise. Returns
    ``+inf`` where 𝒰 is unbounded in a needed direction.
    """
    k, mN = C.shape
    m = input_set.dim
    blocks = C.reshape(k * (mN // m), m)
    box = input_set.box_bounds()
    if box is not None:
        lo, hi = box
        with np.errstate(invalid="ignore"):
            vals = np.where(blocks > 0, blocks * hi, np.where(blocks < 0, blocks * lo, 0.0))
        vals = np.where(np.isnan(vals), np.inf, vals).sum(axis=1)
    else:
        vals = None
        if m <= 6 and input_set.is_bounded():
            V = np.asarray(input_set.vertices(), dtype=float)
            if V.ndim == 2 and V.shape[0] > 0:
                vals = np.max(blocks @ V.T, axis=1)
        if vals is None:
            vals = np.asarray(input_set.support(blocks), dtype=float)
    return vals.reshape(k, mN // m).sum(axis=1)


def _restore_input_feasibility(U: np.ndarray, problem, anchor: Optional[np.ndarray] = None):
    """Undo solver round-off in P U ≤ q: clip for boxes, else pull back toward a feasible
    ``anchor`` (exact, since 𝒰^N is convex). Returns the corrected U."""
    system = problem.system
    if system.input_set is None or U.size == 0:
        return U
    m, N = problem.input_dim, problem.horizon
    box = system.input_set.box_bounds()
    if box is not None:
        return np.clip(U.reshape(N, m), box[0], box[1]).reshape(-1)
    P, q = problem.input_constraints()
    viol = P @ U - q
    if np.max(viol, initial=-np.inf) <= 1e-12 or anchor is None:
        return U
    d = U - anchor
    Pd = P @ d
    slack = q - P @ anchor
    pos = Pd > 1e-15
    t = 1.0 if not np.any(pos) else float(min(1.0, np.min(np.maximum(slack[pos], 0.0) / Pd[pos])))
    return anchor + t * d


def _highs_lp(c, A, row_upper, col_lower, col_upper, maximize=False):
    """Solve min/max cᵀx s.t. A x ≤ row_upper, col_lower ≤ x ≤ col_upper with HiGHS.

    ``A`` dense or scipy-sparse. Returns x, or ``None`` when HiGHS does not report an optimum
    (never raises).
    """
    import highspy

    try:
        nr = np.shape(A)[0]
        h = highs_model(A, c, col_lower, col_upper, np.full(nr, -np.inf), row_upper, maximize=maximize,
                        options={"primal_feasibility_tolerance": 1e-9})
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return None
        return np.array(h.getSolution().col_value, dtype=float)
    except Exception:  # never raise from inside the solver
        return None


# --------------------------------------------------------------------------------------------
# lifted data, cached per problem
# --------------------------------------------------------------------------------------------
@dataclass
class _Data:
    Gn: np.ndarray  # (L, nN) normalised tube rows
    hn: np.ndarray  # (L,)
    GA: np.ndarray  # (L, n)   Gn Ā
    GH: np.ndarray  # (L, mN)  Gn H
    GE: np.ndarray  # (L, pN)  Gn E
    s_max: np.ndarray  # (L,) max_{U ∈ 𝒰^N} GH_j U
    s_min: np.ndarray  # (L,) min_{U ∈ 𝒰^N} GH_j U
    mean_D: np.ndarray  # (L,) g̃_jᵀ E E[W]
    sigma_D: np.ndarray  # (L,) std of g̃_jᵀ E W


_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _lifted_data(problem) -> _Data:
    data = _CACHE.get(problem)
    if data is not None:
        return data
    Abar, H, E = problem.lifted()
    G, h, _ = problem.tube_constraints()
    G = np.asarray(G, dtype=float)
    h = np.asarray(h, dtype=float)
    scale = np.where(h >= NORMALISE_TOL, h, 1.0)
    Gn = G / scale[:, None]
    hn = h / scale
    GH = Gn @ H
    if problem.input_dim and problem.system.input_set is not None:
        both = _input_support(problem.system.input_set, np.vstack([GH, -GH]))
        s_max, s_min = both[: GH.shape[0]], -both[GH.shape[0] :]
    else:
        s_max = s_min = np.zeros(G.shape[0])
    Wrv = problem.disturbance_W()
    GE = Gn @ E
    mean_D = GE @ np.asarray(Wrv.mean, dtype=float)
    sigma_D = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", GE, np.asarray(Wrv.cov, dtype=float), GE), 0.0))
    data = _Data(Gn, hn, Gn @ Abar, GH, GE, s_max, s_min, mean_D, sigma_D)
    try:
        _CACHE[problem] = data
    except TypeError:  # pragma: no cover - unhashable/unweakrefable problem
        pass
    return data


def _in_tube(data: _Data, x0: np.ndarray, U: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Whether each scenario (rows of D = W GEᵀ) keeps X in T_1..T_N under U."""
    base = data.hn - data.GA @ x0 - (data.GH @ U if U.size else 0.0)
    return np.all(D <= base, axis=1)


def _fresh_frequency(problem, data: _Data, x0, U, n: int, rng, chunk: int = 20_000):
    """Fraction of ``n`` fresh disturbance sequences that keep X in the tube under U."""
    Wrv = problem.disturbance_W()
    hits = 0
    for start in range(0, n, chunk):
        k = min(chunk, n - start)
        W = Wrv.sample(k, rng)
        hits += int(np.count_nonzero(_in_tube(data, x0, U, W @ data.GE.T)))
    return hits / n


# --------------------------------------------------------------------------------------------
# the scenario MILP
# --------------------------------------------------------------------------------------------
@dataclass
class _MilpOutcome:
    status: str
    U: Optional[np.ndarray]
    z: Optional[np.ndarray]
    value: float  # objective Σ w_i z_i (weights sum to 1)
    bound: float
    gap: float
    message: str
    big_m_max: float
    n_rows: int


def _scenario_milp(problem, data: _Data, x0, D, weights, big_m, time_limit,
                   mip_rel_gap) -> _MilpOutcome:
    r"""maximise Σ_i w_i z_i s.t. GH_j U + M_ij z_i ≤ h̃_j − GA_j x0 − D_ij + M_ij, U ∈ 𝒰^N.

    ``D`` (K, L) holds the per-scenario row offsets g̃_jᵀ E W^{(i)} (or the cell maxima for
    voronoi). With ``big_m=None`` the sufficient M_ij of the module docstring is used.
    """
    import highspy

    K, L = D.shape
    mN = data.GH.shape[1]
    # rows are tightened by SCENARIO_MARGIN so that solver tolerances never leave a selected
    # scenario (z_i = 1) outside the tube under the returned U
    rhs = data.hn - data.GA @ x0 - SCENARIO_MARGIN  # (L,)
    # lhs_ij(U) = GH_j U + D_ij ≤ rhs_j
    need = D + data.s_max[None, :] - rhs[None, :]  # sufficient M_ij (before clipping at 0)
    suff = np.maximum(need, 0.0)
    hopeless = np.any(D + data.s_min[None, :] - rhs[None, :] > 1e-9, axis=1)  # z_i must be 0
    if big_m is None:
        if not np.all(np.isfinite(suff)):
            raise ValueError(
                "big_m: the input set is unbounded along some tube row, so no sufficient big-M "
                "can be computed; pass big_m explicitly"
            )
        M = suff
        # rows with M_ij = 0 hold for every admissible U; a hopeless scenario has z_i fixed to
        # 0 and, with a sufficient M, all its rows are then redundant
        keep = (M > 0) & ~hopeless[:, None]
    else:
        M = np.full((K, L), float(big_m))
        keep = np.ones((K, L), dtype=bool)  # a fixed M may be insufficient: keep every row
    big_m_max = float(np.max(suff, initial=0.0))
    ii, jj = np.nonzero(keep)
    n_rows = ii.size
    P, q = problem.input_constraints()
    n_in = P.shape[0] if mN else 0

    # rows: [input rows; scenario rows]; columns: [U (mN); z (K)]
    A_u = sp.csr_matrix(data.GH[jj]) if n_rows else sp.csr_matrix((0, mN))
    A_z = sp.csr_matrix((M[ii, jj], (np.arange(n_rows), ii)), shape=(n_rows, K))
    blocks = [sp.hstack([A_u, A_z], format="csr")]
    row_up = [rhs[jj] - D[ii, jj] + M[ii, jj]]
    if n_in:
        blocks.insert(0, sp.hstack([sp.csr_matrix(P), sp.csr_matrix((n_in, K))], format="csr"))
        row_up.insert(0, np.asarray(q, dtype=float))
    A = sp.vstack(blocks, format="csr")
    A.eliminate_zeros()
    row_up = np.concatenate(row_up)

    options = {
        "time_limit": float(time_limit),
        "mip_rel_gap": float(mip_rel_gap),
        # the objective is a multiple of 1/n_samples: a gap below that proves optimality
        "mip_abs_gap": 0.999 * float(np.min(weights)) if np.size(weights) else 1e-6,
        "primal_feasibility_tolerance": 1e-9,
        "mip_feasibility_tolerance": 1e-9,
    }
    col_up = np.ones(K)
    col_up[hopeless] = 0.0
    milp = dict(
        A=A,
        cost=np.concatenate([np.zeros(mN), np.asarray(weights, dtype=float)]),
        col_lower=np.concatenate([np.full(mN, -np.inf), np.zeros(K)]),
        col_upper=np.concatenate([np.full(mN, np.inf), col_up]),
        row_lower=np.full(A.shape[0], -np.inf),
        row_upper=row_up,
        maximize=True,
        integrality=np.concatenate([np.zeros(mN, dtype=bool), np.ones(K, dtype=bool)]),
        options=options,
    )
    try:
        h = highs_model(**milp)
        h.run()
        st = h.getModelStatus()
        info = h.getInfo()
        has_sol = info.primal_solution_status == 2  # kSolutionStatusFeasible
        sol = np.array(h.getSolution().col_value, dtype=float) if has_sol else None
        msg = h.modelStatusToString(st)
        value = float(info.objective_function_value) if has_sol else 0.0
        bound = float(getattr(info, "mip_dual_bound", np.nan))
        gap = float(getattr(info, "mip_gap", np.nan))
    except Exception as exc:  # never raise from inside the solver
        return _MilpOutcome(Status.SOLVER_FAILED, None, None, 0.0, np.nan, np.nan,
                            f"HiGHS raised {type(exc).__name__}: {exc}", big_m_max, n_rows)
    MS = highspy.HighsModelStatus
    if st == MS.kOptimal and sol is not None:
        status = Status.OPTIMAL
    elif st == MS.kInfeasible:
        return _MilpOutcome(Status.INFEASIBLE, None, None, 0.0, bound, gap, msg, big_m_max, n_rows)
    elif sol is not None and st in (MS.kTimeLimit, MS.kIterationLimit, MS.kSolutionLimit,
                                    MS.kInterrupt, MS.kHighsInterrupt, MS.kObjectiveBound,
                                    MS.kObjectiveTarget, MS.kMemoryLimit):
        status = Status.NOT_CONVERGED
    else:
        return _MilpOutcome(Status.SOLVER_FAILED, None, None, 0.0, bound, gap, msg, big_m_max, n_rows)
    U = sol[:mN]
    z = np.round(sol[mN:]).astype(bool)
    return _MilpOutcome(status, U, z, value, bound, gap, msg, big_m_max, n_rows)


#: Cap on the standardised margin t of the refinement LP (keeps it bounded).
_MARGIN_CAP = 10.0


def _refine_margin(problem, data: _Data, x0, D, z, U_milp):
    r"""Second stage: among the inputs that keep every selected scenario (z_i = 1) inside the
    tube, take the one that maximises the smallest standardised margin of the *mean*
    trajectory,

    .. math::

        \max_{U, t}\ t \quad\text{s.t.}\quad \tilde g_j^\top \mathbb E[X] + t\,\sigma_j \le \tilde h_j\ \forall j,\quad
        \tilde g_j^\top X^{(i)} \le \tilde h_j\ \forall j, \forall i: z_i = 1,\quad U \in \mathcal U^N,

    σ_j the standard deviation of g̃_jᵀ E W and t ≤ 10. The scenario count Σz is unchanged
    (the MILP's selected scenarios stay satisfied), but the MILP's arbitrary choice among its
    optimal inputs — often a vertex that just grazes the selected particles, or any U at all
    when no scenario can be selected — is replaced by a centred one, which generalises better
    to unseen disturbances. Returns the refined U, or ``None`` if the LP fails.
    """
    mN = data.GH.shape[1]
    rhs = data.hn - data.GA @ x0
    P, q = problem.input_constraints()
    rows = [np.hstack([data.GH, data.sigma_D[:, None]])]
    ub = [rhs - data.mean_D]
    rhs = rhs - SCENARIO_MARGIN
    sel = np.flatnonzero(z)
    if sel.size:
        Dsel = D[sel]
        # only rows that some admissible U could violate matter (s_max + D > rhs)
        ii, jj = np.nonzero(Dsel + data.s_max[None, :] - rhs[None, :] > 0)
        rows.append(np.hstack([data.GH[jj], np.zeros((jj.size, 1))]))
        ub.append(rhs[jj] - Dsel[ii, jj])
    if P.shape[0]:
        rows.append(np.hstack([P, np.zeros((P.shape[0], 1))]))
        ub.append(np.asarray(q, dtype=float))
    A = np.vstack(rows)
    c = np.zeros(mN + 1)
    c[-1] = 1.0
    lo = np.concatenate([np.full(mN, -np.inf), [-np.inf]])
    hi = np.concatenate([np.full(mN, np.inf), [_MARGIN_CAP]])
    x = _highs_lp(c, A, np.concatenate(ub), lo, hi, maximize=True)
    if x is None:
        return None, None
    return x[:mN], float(x[-1])


def _failed(problem, x0, method, outcome_status, message, t0, extra):
    return PointResult(
        probability=0.0,
        is_lower_bound=False,
        controller=None,
        status=outcome_status,
        solve_time=time.perf_counter() - t0,
        method=method,
        x0=x0,
        problem=problem,
        error=None,
        message=message,
        extra=extra,
    )


def _check_common(problem, x0):
    x0 = problem.check_initial_state(x0)
    if problem.system.disturbance is None:
        raise ValueError("problem: the system is deterministic (no disturbance to sample)")
    if not problem.input_dim:
        raise ValueError("problem: the system has no inputs; use sreach_fwd for uncontrolled systems")
    return x0


def _check_big_m(big_m):
    if big_m is None:
        return None
    try:
        val = float(big_m)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"big_m: expected a positive number or None, got {big_m!r}") from exc
    if not (np.isfinite(val) and val > 0):
        raise ValueError(f"big_m: expected a positive finite number or None, got {big_m!r}")
    return val


def _check_refine(refine):
    if refine not in ("degenerate", "always", "never"):
        raise ValueError(f"refine: expected 'degenerate', 'always' or 'never', got {refine!r}")
    return refine


def _check_time_limit(time_limit):
    try:
        val = float(time_limit)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"time_limit: expected a positive number of seconds, got {time_limit!r}") from exc
    if not val > 0:
        raise ValueError(f"time_limit: expected a positive number of seconds, got {time_limit!r}")
    return val


# --------------------------------------------------------------------------------------------
# particle-open
# --------------------------------------------------------------------------------------------
def solve_particle(
    problem,
    x0,
    n_particles: int = 100,
    big_m: Optional[float] = None,
    rng=None,
    max_particles: int = 1000,
    time_limit: float = 120.0,
    eval_samples: int = 20_000,
    eval_failure_risk: float = 1e-3,
    mip_rel_gap: float = 1e-4,
    refine: str = "degenerate",
) -> PointResult:
    r"""Particle control: the scenario MILP (5.17) over ``n_particles`` realisations of W.

    Parameters
    ----------
    problem : ReachProblem
        Any disturbance with ``sample`` (Gaussian or not); the input set must be bounded
        unless ``big_m`` is given.
    x0 : (n,) array
        Initial state (``sreach_point`` has already checked x0 ∈ T_0).
    n_particles : int
        K, the number of scenarios in the MILP (SReachTools' default 100).
    big_m : float or None
        ``None`` (default): per-(scenario, row) sufficient big-M computed from the input set's
        support function and the particles (module docstring). A number: SReachTools' fixed
        constant on the normalised rows (its default is 100); ``extra['big_m_sufficient']``
        reports whether it was large enough.
    rng : numpy.random.Generator, int or None
        Source of the particles and of the re-evaluation samples.
    max_particles : int
        Guard on the MILP size: ``n_particles > max_particles`` raises ``ValueError``
        (SReachTools: 200; HiGHS handles more).
    time_limit : float
        HiGHS time limit (s). A time-out with an incumbent gives status ``not-converged`` and
        that incumbent; without one, ``solver-failed``.
    eval_samples : int
        Number of fresh disturbance sequences for the out-of-sample re-evaluation.
    eval_failure_risk : float
        β of the two-sided Hoeffding error ε = sqrt(ln(2/β)/(2·eval_samples)).
    mip_rel_gap : float
        HiGHS relative MIP gap.
    refine : {"degenerate", "always", "never"}
        When to replace the MILP's input by the centred one of :func:`_refine_margin` (same
        selected scenarios, largest standardised margin of the mean trajectory):
        ``"degenerate"`` (default) only when the MILP selects no scenario, where its U is
        arbitrary (any U is optimal); ``"always"``; ``"never"`` (SReachTools' behaviour).

    Returns
    -------
    PointResult
        ``probability``: fraction of the fresh samples that stay in the tube under the
        returned U; ``error``: its Hoeffding half-width (P{|p̂ − p| ≥ error} ≤ β);
        ``is_lower_bound=False``. ``extra``: ``scenario_value`` (= Σz/K, SReachTools'
        number, in-sample and optimistically biased), ``in_sample`` (fraction of the K
        particles satisfied by U), ``conservative`` (probability − error), ``big_m_max``,
        ``big_m_sufficient``, ``mip_gap``, ``n_rows``.
    """
    t0 = time.perf_counter()
    n_particles = check_positive_int(n_particles, "n_particles")
    max_particles = check_positive_int(max_particles, "max_particles")
    if n_particles > max_particles:
        raise ValueError(
            f"n_particles: {n_particles} exceeds max_particles = {max_particles} (the MILP has one "
            "binary per particle); raise max_particles to allow it"
        )
    big_m = _check_big_m(big_m)
    time_limit = _check_time_limit(time_limit)
    eval_samples = check_positive_int(eval_samples, "eval_samples")
    eval_failure_risk = check_probability(eval_failure_risk, "eval_failure_risk")
    refine = _check_refine(refine)
    x0 = _check_common(problem, x0)
    gen = as_generator(rng)
    data = _lifted_data(problem)

    W = problem.disturbance_W().sample(n_particles, gen)
    D = W @ data.GE.T
    weights = np.full(n_particles, 1.0 / n_particles)
    out = _scenario_milp(problem, data, x0, D, weights, big_m, time_limit, mip_rel_gap)
    extra = dict(n_particles=n_particles, big_m_max=out.big_m_max, n_rows=out.n_rows,
                 big_m_sufficient=(big_m is None or big_m >= out.big_m_max),
                 mip_gap=out.gap, mip_dual_bound=out.bound, solver_message=out.message)
    if out.U is None:
        return _failed(problem, x0, "particle-open", out.status,
                       f"particle MILP: {out.message}", t0, extra)
    U = out.U
    if refine == "always" or (refine == "degenerate" and not np.any(out.z)):
        U_ref, margin = _refine_margin(problem, data, x0, D, out.z, out.U)
        extra.update(refined=U_ref is not None, margin=margin)
        if U_ref is not None:
            U = U_ref
    U = _restore_input_feasibility(U, problem)
    in_sample = float(np.mean(_in_tube(data, x0, U, D)))
    scenario_value = float(np.count_nonzero(out.z)) / n_particles
    p_hat = _fresh_frequency(problem, data, x0, U, eval_samples, gen)
    err = hoeffding_two_sided_error(eval_samples, eval_failure_risk)
    extra.update(scenario_value=scenario_value, in_sample=in_sample,
                 conservative=max(p_hat - err, 0.0), eval_samples=eval_samples,
                 eval_failure_risk=eval_failure_risk)
    ctrl = AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)
    return PointResult(
        probability=p_hat,
        is_lower_bound=False,
        controller=ctrl,
        status=out.status,
        solve_time=time.perf_counter() - t0,
        method="particle-open",
        x0=x0,
        problem=problem,
        error=err,
        message=(f"scenario MILP value {scenario_value:.4f} on {n_particles} particles "
                 f"({out.message}); re-evaluated on {eval_samples} fresh samples"),
        extra=extra,
    )


# --------------------------------------------------------------------------------------------
# voronoi-open
# --------------------------------------------------------------------------------------------
def solve_voronoi(
    problem,
    x0,
    failure_risk: float = 1e-4,
    max_overapprox_err: float = 1e-2,
    n_kmeans: int = 30,
    max_particles: int = 100_000,
    rng=None,
    big_m: Optional[float] = None,
    time_limit: float = 120.0,
    kmeans_max_iter: int = 1000,
    kmeans_threads: Optional[int] = 1,
    mip_rel_gap: float = 1e-4,
    refine: str = "degenerate",
) -> PointResult:
    r"""Voronoi-partition undersampled particle control (§5.6.3; Sartipizadeh et al. 2019).

    1. K = ⌈−ln β / (2 ε²)⌉ samples (β = ``failure_risk``, ε = ``max_overapprox_err``;
       46 052 for the defaults), so that a frequency over K independent samples exceeds the
       probability by ε or more with probability at most β (one-sided Hoeffding).
    2. k-means (scikit-learn, seeded from ``rng``) of the K samples of E W into
       ``n_kmeans`` cells with centroids c_k and sizes n_k.
    3. Buffers β_kj = max_{i ∈ cell k} g̃_jᵀ(E W^{(i)} − c_k).
    4. MILP over the cells: maximise Σ_k n_k z_k / K s.t.
       g̃_jᵀ(Ā x0 + H U + c_k) + β_kj ≤ h̃_j + M_kj (1 − z_k), U ∈ 𝒰^N (computed M as in
       :func:`solve_particle`). z_k = 1 certifies that every sample of cell k satisfies row j.
    5. Re-evaluate U on K fresh samples: p̂ with one-sided Hoeffding error
       ε̂ = sqrt(−ln β / (2K)) ≤ ε.

    Parameters
    ----------
    problem : ReachProblem
        Any disturbance with ``sample``.
    x0 : (n,) array
    failure_risk : float in (0, 1)
        β.
    max_overapprox_err : float in (0, 1)
        ε; ``ValueError`` if the resulting K exceeds ``max_particles``.
    n_kmeans : int
        Number of cells (capped at K).
    max_particles : int
        Upper limit on K (SReachTools: 1e5).
    rng : numpy.random.Generator, int or None
    big_m, time_limit, mip_rel_gap, refine
        As in :func:`solve_particle` (``refine`` keeps the selected cells satisfied).
    kmeans_max_iter : int
        k-means iteration limit (SReachTools: 1000).
    kmeans_threads : int or None
        OpenMP threads for scikit-learn's k-means (``None``: its default). 1 by default: on
        a shared 2-core machine the threaded k-means was measured 2–6× slower (5 117 × 12
        samples: 0.63 s threaded vs 0.14 s single-threaded).

    Returns
    -------
    PointResult
        ``probability`` = p̂ (fresh samples), ``error`` = ε̂, ``is_lower_bound=False``;
        ``extra``: ``conservative`` = p̂ − ε̂ (SReachTools' returned value, a lower bound
        with confidence 1 − β for this U), ``undersampled_value`` (the MILP value),
        ``in_sample`` (U on the clustering samples), ``n_particles``, ``n_kmeans``,
        ``centroids`` (n_kmeans, nN), ``cell_sizes``, ``buffers`` (n_kmeans, L),
        ``kmeans_time``, ``milp_time``.
    """
    t0 = time.perf_counter()
    beta = check_probability(failure_risk, "failure_risk")
    eps = check_probability(max_overapprox_err, "max_overapprox_err")
    n_kmeans = check_positive_int(n_kmeans, "n_kmeans")
    max_particles = check_positive_int(max_particles, "max_particles")
    kmeans_max_iter = check_positive_int(kmeans_max_iter, "kmeans_max_iter")
    if kmeans_threads is not None:
        kmeans_threads = check_positive_int(kmeans_threads, "kmeans_threads")
    big_m = _check_big_m(big_m)
    time_limit = _check_time_limit(time_limit)
    K = hoeffding_one_sided_samples(eps, beta)
    if K > max_particles:
        raise ValueError(
            f"max_overapprox_err: {max_overapprox_err!r} with failure_risk = {failure_risk!r} needs "
            f"{K} particles (⌈−ln β/(2ε²)⌉), more than max_particles = {max_particles}; raise "
            "max_overapprox_err or failure_risk, or raise max_particles"
        )
    refine = _check_refine(refine)
    x0 = _check_common(problem, x0)
    n_kmeans = min(n_kmeans, K)
    gen = as_generator(rng)
    data = _lifted_data(problem)
    Abar, H, E = problem.lifted()
    Wrv = problem.disturbance_W()

    W = Wrv.sample(K, gen)
    EW = W @ np.asarray(E).T  # (K, nN)
    D = W @ data.GE.T  # (K, L) = g̃ᵀ E W
    tk = time.perf_counter()
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    km = KMeans(n_clusters=n_kmeans, n_init=1, max_iter=kmeans_max_iter, algorithm="elkan",
                random_state=int(gen.integers(2**31 - 1)))
    with threadpool_limits(kmeans_threads):
        labels = km.fit_predict(EW)
    centroids = km.cluster_centers_
    counts = np.bincount(labels, minlength=n_kmeans)
    # cell-wise maxima of g̃ᵀ E W (= g̃ᵀ c_k + β_k)
    Dmax = np.full((n_kmeans, D.shape[1]), -np.inf)
    np.maximum.at(Dmax, labels, D)
    nonempty = counts > 0
    Dmax, counts_ne = Dmax[nonempty], counts[nonempty]
    cent_ne = centroids[nonempty]
    buffers = Dmax - cent_ne @ data.Gn.T
    kmeans_time = time.perf_counter() - tk

    tm = time.perf_counter()
    out = _scenario_milp(problem, data, x0, Dmax, counts_ne / K, big_m, time_limit, mip_rel_gap)
    milp_time = time.perf_counter() - tm
    extra = dict(n_particles=K, n_kmeans=int(nonempty.sum()), centroids=cent_ne,
                 cell_sizes=counts_ne, buffers=buffers, kmeans_time=kmeans_time,
                 milp_time=milp_time, big_m_max=out.big_m_max,
                 big_m_sufficient=(big_m is None or big_m >= out.big_m_max),
                 mip_gap=out.gap, solver_message=out.message, failure_risk=beta)
    if out.U is None:
        return _failed(problem, x0, "voronoi-open", out.status,
                       f"voronoi MILP: {out.message}", t0, extra)
    U = out.U
    if refine == "always" or (refine == "degenerate" and not np.any(out.z)):
        U_ref, margin = _refine_margin(problem, data, x0, Dmax, out.z, out.U)
        extra.update(refined=U_ref is not None, margin=margin)
        if U_ref is not None:
            U = U_ref
    U = _restore_input_feasibility(U, problem)
    undersampled = float(counts_ne[out.z].sum()) / K
    in_sample = float(np.mean(_in_tube(data, x0, U, D)))
    p_hat = _fresh_frequency(problem, data, x0, U, K, gen)
    err = hoeffding_one_sided_error(K, beta)
    extra.update(undersampled_value=undersampled, in_sample=in_sample,
                 conservative=max(p_hat - err, 0.0))
    ctrl = AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)
    return PointResult(
        probability=p_hat,
        is_lower_bound=False,
        controller=ctrl,
        status=out.status,
        solve_time=time.perf_counter() - t0,
        method="voronoi-open",
        x0=x0,
        problem=problem,
        error=err,
        message=(f"undersampled MILP value {undersampled:.4f} over {extra['n_kmeans']} cells "
                 f"({out.message}); re-evaluated on {K} fresh samples"),
        extra=extra,
    )
