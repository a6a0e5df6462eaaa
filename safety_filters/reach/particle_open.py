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
from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.sparse as sp

from sreach_gym.models import AffineController
from sreach_gym.models.highs import SolveStatus, check_time_limit, solve_lp
from sreach_gym.models.validation import as_generator, check_positive_int, check_probability

from .chance import as_data
from .inputs import lifted_input_support, restore_input_feasibility
from .result import PointResult, Status, outside_initial_set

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
# normalised tube rows (derived from the problem's compiled data)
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


def _normalised(problem) -> _Data:
    """The tube rows divided by h_j where h_j ≥ NORMALISE_TOL (SReachTools'
    normalizeForParticleControl), kept with ``problem.compile()``."""
    return as_data(problem).memo("particle-normalised", lambda: _build_normalised(problem))


def _build_normalised(problem) -> _Data:
    data = as_data(problem)
    scale = np.where(data.h >= NORMALISE_TOL, data.h, 1.0)
    GH = data.GH / scale[:, None]
    if problem.input_dim and problem.system.input_set is not None:
        both = lifted_input_support(problem.system.input_set, np.vstack([GH, -GH]))
        s_max, s_min = both[: GH.shape[0]], -both[GH.shape[0]:]
    else:
        s_max = s_min = np.zeros(data.L)
    Wrv = problem.disturbance_W()
    GE = data.GE / scale[:, None]
    mean_D = GE @ np.asarray(Wrv.mean, dtype=float)
    sigma_D = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", GE, np.asarray(Wrv.cov, dtype=float), GE), 0.0))
    return _Data(data.G / scale[:, None], data.h / scale, data.GA / scale[:, None], GH, GE, s_max, s_min,
                 mean_D, sigma_D)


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
        "time_limit": check_time_limit(time_limit),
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
    res = solve_lp(**milp)
    if "error" in res.info:  # HiGHS rejected the model
        return _MilpOutcome(Status.SOLVER_FAILED, None, None, 0.0, np.nan, np.nan, res.info["error"],
                            big_m_max, n_rows)
    sol, msg = res.x, res.info["highs_status"]
    value = res.objective if sol is not None else 0.0
    bound, gap = res.info["mip_dual_bound"], res.info["mip_gap"]
    if res.status is SolveStatus.OPTIMAL:
        status = Status.OPTIMAL
    elif res.status is SolveStatus.INFEASIBLE:
        return _MilpOutcome(Status.INFEASIBLE, None, None, 0.0, bound, gap, msg, big_m_max, n_rows)
    elif sol is not None:  # a limit was reached with an incumbent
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
    ub = np.concatenate(ub)
    sol = solve_lp(A, c, lo, hi, np.full(ub.size, -np.inf), ub, maximize=True,
                   options={"primal_feasibility_tolerance": 1e-9})
    if not sol.ok:
        return None, None
    return sol.x[:mN], float(sol.x[-1])


def _check_common(problem, x0):
    x0 = problem.check_initial_state(x0)
    if problem.system.disturbance is None:
        raise ValueError("problem: the system is deterministic (no disturbance to sample)")
    if not problem.input_dim:
        raise ValueError("problem: the system has no inputs; use sreach_fwd for uncontrolled systems")
    return x0


def _start(problem, x0, method: str, t0: float, rng, n: int):
    """(x0, an early result for a start outside T_0 or None, the generator, the normalised data,
    n draws of W, their rows' disturbance terms D = W (G E)ᵀ) — the common start of both methods."""
    x0 = _check_common(problem, x0)
    out0 = outside_initial_set(method, problem, x0, t0)
    if out0 is not None:
        out0.is_lower_bound = False
        return x0, out0, None, None, None, None
    gen = as_generator(rng)
    data = _normalised(problem)
    W = problem.disturbance_W().sample(n, gen)
    return x0, None, gen, data, W, W @ data.GE.T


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


def _finish(problem, method, x0, data: _Data, out: "_MilpOutcome", D, refine, t0, extra):
    """The MILP's U (refined when asked), repaired, as a PointResult without its estimate yet:
    returns (U, failure or None)."""
    if out.U is None:
        return None, PointResult.failed(method, problem, x0, out.status, f"{method} MILP: {out.message}", t0,
                                        is_lower_bound=False, extra=extra)
    U = out.U
    if refine == "always" or (refine == "degenerate" and not np.any(out.z)):
        U_ref, margin = _refine_margin(problem, data, x0, D, out.z, out.U)
        extra.update(refined=U_ref is not None, margin=margin)
        if U_ref is not None:
            U = U_ref
    return restore_input_feasibility(U, problem), None


# --------------------------------------------------------------------------------------------
# particle-open
# --------------------------------------------------------------------------------------------
def solve_particle(
    problem,
    x0,
    *,
    n_particles: int = 100,
    big_m: Optional[float] = None,
    max_particles: int = 1000,
    time_limit: float = 120.0,
    eval_samples: int = 20_000,
    eval_failure_risk: float = 1e-3,
    mip_rel_gap: float = 1e-4,
    refine: str = "degenerate",
    rng=None,
    verbose: bool = False,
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
        ``big_m_sufficient``, ``mip_gap``, ``n_rows``. ``verbose`` prints the MILP outcome.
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
    time_limit = check_time_limit(time_limit)
    eval_samples = check_positive_int(eval_samples, "eval_samples")
    eval_failure_risk = check_probability(eval_failure_risk, "eval_failure_risk")
    refine = _check_refine(refine)
    x0, out0, gen, data, W, D = _start(problem, x0, "particle-open", t0, rng, n_particles)
    if out0 is not None:
        return out0
    weights = np.full(n_particles, 1.0 / n_particles)
    out = _scenario_milp(problem, data, x0, D, weights, big_m, time_limit, mip_rel_gap)
    extra = dict(n_particles=n_particles, big_m_max=out.big_m_max, n_rows=out.n_rows,
                 big_m_sufficient=(big_m is None or big_m >= out.big_m_max),
                 mip_gap=out.gap, mip_dual_bound=out.bound, solver_message=out.message)
    if verbose:
        print(f"particle-open: MILP {out.status} ({out.message}), gap {out.gap:.3g}")
    U, failure = _finish(problem, "particle-open", x0, data, out, D, refine, t0, extra)
    if failure is not None:
        return failure
    in_sample = float(np.mean(_in_tube(data, x0, U, D)))
    scenario_value = float(np.count_nonzero(out.z)) / n_particles
    p_hat = _fresh_frequency(problem, data, x0, U, eval_samples, gen)
    err = hoeffding_two_sided_error(eval_samples, eval_failure_risk)
    extra.update(scenario_value=scenario_value, in_sample=in_sample,
                 conservative=max(p_hat - err, 0.0), eval_samples=eval_samples,
                 eval_failure_risk=eval_failure_risk)
    ctrl = AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)
    return PointResult.solved("particle-open", problem, x0, p_hat, ctrl, t0, is_lower_bound=False,
                              status=out.status, error=err, extra=extra,
                              message=(f"scenario MILP value {scenario_value:.4f} on {n_particles} particles "
                                       f"({out.message}); re-evaluated on {eval_samples} fresh samples"))


# --------------------------------------------------------------------------------------------
# voronoi-open
# --------------------------------------------------------------------------------------------
def solve_voronoi(
    problem,
    x0,
    *,
    failure_risk: float = 1e-4,
    max_overapprox_err: float = 1e-2,
    n_kmeans: int = 30,
    max_particles: int = 100_000,
    big_m: Optional[float] = None,
    time_limit: float = 120.0,
    kmeans_max_iter: int = 1000,
    kmeans_threads: Optional[int] = 1,
    mip_rel_gap: float = 1e-4,
    refine: str = "degenerate",
    rng=None,
    verbose: bool = False,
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
    time_limit = check_time_limit(time_limit)
    K = hoeffding_one_sided_samples(eps, beta)
    if K > max_particles:
        raise ValueError(
            f"max_overapprox_err: {max_overapprox_err!r} with failure_risk = {failure_risk!r} needs "
            f"{K} particles (⌈−ln β/(2ε²)⌉), more than max_particles = {max_particles}; raise "
            "max_overapprox_err or failure_risk, or raise max_particles"
        )
    refine = _check_refine(refine)
    x0, out0, gen, data, W, D = _start(problem, x0, "voronoi-open", t0, rng, K)  # D: (K, L) = g̃ᵀ E W
    if out0 is not None:
        return out0
    cells = _voronoi_cells(problem, data, W, D, min(n_kmeans, K), kmeans_max_iter, kmeans_threads, gen)
    tm = time.perf_counter()
    out = _scenario_milp(problem, data, x0, cells["Dmax"], cells["counts"] / K, big_m, time_limit, mip_rel_gap)
    extra = dict(n_particles=K, n_kmeans=int(cells["counts"].size), centroids=cells["centroids"],
                 cell_sizes=cells["counts"], buffers=cells["buffers"], kmeans_time=cells["time"],
                 milp_time=time.perf_counter() - tm, big_m_max=out.big_m_max,
                 big_m_sufficient=(big_m is None or big_m >= out.big_m_max),
                 mip_gap=out.gap, solver_message=out.message, failure_risk=beta)
    if verbose:
        print(f"voronoi-open: {extra['n_kmeans']} cells of {K} samples, MILP {out.status} ({out.message})")
    U, failure = _finish(problem, "voronoi-open", x0, data, out, cells["Dmax"], refine, t0, extra)
    if failure is not None:
        return failure
    undersampled = float(cells["counts"][out.z].sum()) / K
    in_sample = float(np.mean(_in_tube(data, x0, U, D)))
    p_hat = _fresh_frequency(problem, data, x0, U, K, gen)
    err = hoeffding_one_sided_error(K, beta)
    extra.update(undersampled_value=undersampled, in_sample=in_sample, conservative=max(p_hat - err, 0.0))
    ctrl = AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)
    return PointResult.solved("voronoi-open", problem, x0, p_hat, ctrl, t0, is_lower_bound=False,
                              status=out.status, error=err, extra=extra,
                              message=(f"undersampled MILP value {undersampled:.4f} over {extra['n_kmeans']} "
                                       f"cells ({out.message}); re-evaluated on {K} fresh samples"))


def _voronoi_cells(problem, data: _Data, W, D, n_kmeans, max_iter, threads, gen):
    """k-means cells of the samples of E W: centroids, sizes, cell maxima of g̃ᵀ E W
    (= g̃ᵀ c_k + β_k, the buffers β_k of §5.6.3) for the non-empty cells."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    tk = time.perf_counter()
    EW = W @ np.asarray(as_data(problem).E).T  # (K, nN)
    km = KMeans(n_clusters=n_kmeans, n_init=1, max_iter=max_iter, algorithm="elkan",
                random_state=int(gen.integers(2**31 - 1)))
    with threadpool_limits(threads):
        labels = km.fit_predict(EW)
    counts = np.bincount(labels, minlength=n_kmeans)
    Dmax = np.full((n_kmeans, D.shape[1]), -np.inf)
    np.maximum.at(Dmax, labels, D)
    nonempty = counts > 0
    centroids = km.cluster_centers_[nonempty]
    Dmax = Dmax[nonempty]
    return {"Dmax": Dmax, "counts": counts[nonempty], "centroids": centroids,
            "buffers": Dmax - centroids @ data.Gn.T, "time": time.perf_counter() - tk}
