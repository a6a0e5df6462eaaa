"""``ReachProblem``: a stochastic system plus a target tube — the object every method takes —
and ``ProblemData``, its one compiled view.

The data path of DESIGN.md: lifted matrices X = Ā x0 + H U + E W (2.26), the stacked tube
constraints G X ≤ h (times 1..N), the lifted input constraints P U ≤ q, and every product of
them that a method needs (G Ā, G H, G E, the covariance factor of X, the open-loop standard
deviations of the tube rows). :meth:`ReachProblem.compile` builds them once per problem; every
point method, set routine and shield reads the same :class:`ProblemData`, and the per-step
shields read :meth:`ProblemData.tail` (the remaining horizon from time t).
"""

from __future__ import annotations

import threading
from typing import Any, Callable, Dict, Hashable, Optional, Tuple

import numpy as np

from .system import LinearSystem
from .tube import TargetTube
from .validation import as_vector, check_finite, psd_factor, row_norms

__all__ = ["ReachProblem", "ProblemData"]


class ReachProblem:
    """Stochastic reachability of a target tube (§4.3) for a linear system.

    Parameters
    ----------
    system : LinearSystem
        Dynamics, input set and disturbance.
    tube : TargetTube
        T_0..T_N; the horizon is ``len(tube) - 1``.
    name : str, optional
        A label used in reports.
    """

    def __init__(self, system: LinearSystem, tube: TargetTube, name: Optional[str] = None):
        if not isinstance(system, LinearSystem):
            raise TypeError(f"system: expected a LinearSystem, got {type(system).__name__}")
        if not isinstance(tube, TargetTube):
            raise TypeError(f"tube: expected a TargetTube, got {type(tube).__name__}")
        if tube.dim != system.state_dim:
            raise ValueError(
                f"tube: expected sets in R^{system.state_dim} (the system's state dimension), "
                f"got dimension {tube.dim}"
            )
        system.check_horizon(tube.horizon, "tube")
        self.system = system
        self.tube = tube
        self.name = name or "reach-problem"
        self._compiled: Optional[ProblemData] = None
        self._compile_lock = threading.Lock()

    def with_disturbance(self, disturbance, name: Optional[str] = None) -> "ReachProblem":
        """The same problem with another disturbance law of the same dimension
        (:meth:`LinearSystem.with_disturbance`)."""
        return ReachProblem(self.system.with_disturbance(disturbance), self.tube, name or self.name)

    def with_initial_uncertainty(self, cov, name: Optional[str] = None) -> "ReachProblem":
        r"""The problem seen from an uncertain start x_0 = x̂ + e, e ~ N(0, P) independent of the
        disturbances, certified *from the mean* x̂ as from an exact state.

        e is folded into the first step's disturbance: w'_k = (z_k, w_k) with z_k ~ N(0, I_r)
        i.i.d., F'_0 = [A_0 S, F_0] (S Sᵀ = P) and F'_k = [0, F_k] for k ≥ 1, so x_1 = A_0 x̂ + B_0 u_0
        + A_0 S z_0 + F_0 w_0 has exactly the law of A_0 x_0 + B_0 u_0 + F_0 w_0 and every later
        state follows. Every method then reads the rows' standard deviations
        σ_i² = σ_open,i² + g_iᵀ Φ_{τ_i} P Φ_{τ_i}ᵀ g_i from the one compiled data path (a belief
        shield's rows given the measurements, :class:`~sreach_gym.models.measurement.KalmanBelief`).
        The rows of T_0 are not in the problem (they are about x_0 itself). Needs a Gaussian
        disturbance (or none); P = 0 gives ``self``.
        """
        from .random_vectors import Gaussian, concatenate

        n, N = self.state_dim, self.horizon
        P = np.asarray(cov, dtype=float)
        if P.shape != (n, n):
            raise ValueError(f"cov: expected an ({n}, {n}) covariance matrix, got shape {P.shape}")
        S = psd_factor(P, "cov")[1]
        r = S.shape[1]
        if r == 0:
            return self
        sys_, dist = self.system, self.system.disturbance
        if dist is not None and not bool(getattr(dist, "is_gaussian", False)):
            raise ValueError(f"cov: an uncertain start folds into a Gaussian disturbance only (got "
                             f"{type(dist).__name__})")
        A = np.stack([sys_.state_matrix(k) for k in range(N)])
        B = np.stack([sys_.input_matrix(k) for k in range(N)])
        p = self.disturbance_dim
        F = np.zeros((N, n, r + p))
        F[0, :, :r] = A[0] @ S
        for k in range(N):
            if p:
                F[k, :, r:] = sys_.disturbance_matrix(k)
        z = Gaussian(np.zeros(r), np.eye(r))
        law = z if dist is None else concatenate([z, dist])
        system = LinearSystem(A, B if self.input_dim else None, input_set=sys_.input_set, disturbance=law, F=F)
        return ReachProblem(system, self.tube, name or f"{self.name} (uncertain start)")

    # ----------------------------------------------------------------- sizes
    @property
    def horizon(self) -> int:
        return self.tube.horizon

    @property
    def state_dim(self) -> int:
        return self.system.state_dim

    @property
    def input_dim(self) -> int:
        return self.system.input_dim

    @property
    def disturbance_dim(self) -> int:
        return self.system.disturbance_dim

    # ----------------------------------------------------------------- the data path
    def compile(self) -> "ProblemData":
        """The compiled :class:`ProblemData` of this problem (built on first use, then cached
        on the problem; dropped when the problem is pickled)."""
        data = self._compiled
        if data is None:
            with self._compile_lock:
                if self._compiled is None:
                    self._compiled = ProblemData(self)
                data = self._compiled
        return data

    def lifted(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ā, H, E) of (2.26) for this horizon (cached on the system)."""
        return self.system.lifted(self.horizon)

    def tube_constraints(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G, h, time): the tube T_1..T_N as G X ≤ h; ``time[i]`` is the step of row i."""
        return self.tube.stacked(1, self.horizon)

    def input_constraints(self) -> Tuple[np.ndarray, np.ndarray]:
        """(P, q): U ∈ 𝒰^N ⇔ P U ≤ q."""
        return self.system.lifted_input_constraints(self.horizon)

    def disturbance_W(self):
        """Distribution of the concatenated disturbance W."""
        return self.system.lifted_disturbance(self.horizon)

    def check_initial_state(self, x0) -> np.ndarray:
        return as_vector(x0, "x0", dim=self.state_dim)

    def open_loop_mean_cov(self, x0, U=None) -> Tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of X for a deterministic x0 and open-loop U."""
        x0 = self.check_initial_state(x0)
        return self.system.lifted_mean_cov(x0, self.horizon, U)

    def tail_problem(self, t: int) -> "ReachProblem":
        """The reach problem of the remaining horizon from time ``t``: dynamics from t,
        tube T_t..T_N (``tail_problem(0) is self``). Cached through :meth:`ProblemData.tail`."""
        return self.compile().tail(t).problem

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_compiled"] = None
        state.pop("_compile_lock", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._compile_lock = threading.Lock()

    def __repr__(self) -> str:
        return (
            f"ReachProblem({self.name!r}, n={self.state_dim}, m={self.input_dim}, "
            f"horizon={self.horizon})"
        )


def _shifted_system(system: LinearSystem, t: int, N: int) -> LinearSystem:
    """The system seen from time t (its matrices A_t..A_{N−1}, ...)."""
    if t == 0 or not system.is_time_varying:
        return system
    ks = range(t, N)
    A = np.stack([system.state_matrix(k) for k in ks])
    B = np.stack([system.input_matrix(k) for k in ks])
    if system.disturbance is None:
        return LinearSystem(A, B, input_set=system.input_set)
    F = np.stack([system.disturbance_matrix(k) for k in ks])
    return LinearSystem(A, B, input_set=system.input_set, disturbance=system.disturbance, F=F)


def _readonly(*arrays):
    for a in arrays:
        a.setflags(write=False)


class ProblemData:
    r"""The one compiled view of a :class:`ReachProblem` that every method reads.

    With X = Ā x0 + H U + E W (2.26), W with mean μ_W and covariance S_W S_Wᵀ (Gaussian, or any
    law with those moments), S_W = I_N ⊗ S_w (S_w the PSD
    factor of one step's covariance, p × r), the tube G X ≤ h (times 1..N, L rows) and the
    lifted input constraints P U ≤ q:

    Attributes
    ----------
    problem : ReachProblem
    N, n, m, p, r : horizon, state/input/disturbance dimensions, rank of S_w
    Abar, H, E : lifted matrices (read-only)
    G, h, time : tube rows; ``time[i]`` is the step of row i (1..N)
    L : number of tube rows;  row_block : (L,) block t = time − 1;  row_coeffs : (L, n) a_i
    GA : (L, n) = G Ā;  GH : (L, mN) = G H;  GE : (L, pN) = G E;  Gc : (L,) = G E μ_W
    mu_W, S_w, S_w_pinv, S_W : disturbance mean, one step's factor (and pseudo-inverse),
        the lifted factor (zeros when the system is deterministic)
    XS : (nN, rN) = E S_W, a factor of cov X for open-loop inputs;  GXS = G XS
    sigma_open : (L,) open-loop σ_i = ‖(E S_W)ᵀ g_i‖;  random_rows = sigma_open > 0
    P, q : lifted input constraints;  input_time[j] : step of input row j;
        input_coeffs : (L_u, m) the rows of 𝒰;  n_u_rows : rows of 𝒰
    input_box : (lower, upper) of 𝒰 when it is an axis-aligned box, else None
    input_lower, input_upper : (mN,) 𝒰's box tiled over the horizon (±inf when not a box)
    state_matrices, input_matrices, disturbance_matrices : A_t, B_t, F_t for t < N
    is_gaussian : whether the disturbance is Gaussian (or absent); for any other law with a
        finite covariance S_w is the PSD factor of its covariance (the moments the
        distribution-free risk models use), ``has_finite_cov`` False otherwise

    Derived objects that depend on method options (solver models, integrators) are kept in
    :meth:`memo`, so they live exactly as long as the problem does. :meth:`tail` gives the
    data of the remaining horizon from time t (cached here).
    """

    def __init__(self, problem: ReachProblem):
        system, dist = problem.system, problem.system.disturbance
        self.problem = problem
        N, n, m, p = problem.horizon, problem.state_dim, problem.input_dim, problem.disturbance_dim
        self.N, self.n, self.m, self.p = N, n, m, p
        self.is_gaussian = dist is None or bool(getattr(dist, "is_gaussian", False))
        self.has_finite_cov = True  # (set False below for a law without one)
        self._disturbance_name = type(dist).__name__
        self.Abar, self.H, self.E = problem.lifted()
        self.G, self.h, self.time = problem.tube_constraints()
        self.L = self.G.shape[0]
        self.row_block = np.asarray(self.time, dtype=int) - 1
        self._tube_products()
        self._disturbance_factor(dist)
        self._input_constraints(system)
        self.state_matrices = [system.state_matrix(t) for t in range(N)]
        self.input_matrices = [system.input_matrix(t) for t in range(N)]
        self.disturbance_matrices = [system.disturbance_matrix(t) for t in range(N)]
        self._memo: Dict[Hashable, Any] = {}
        self._lock = threading.RLock()
        self._tails: Dict[int, ProblemData] = {0: self}

    # ---------------------------------------------------------------- construction
    def _tube_products(self):
        """G Ā, G H, G E row block by row block: G is block diagonal (row i lives in block
        time_i − 1 with coefficients a_i), so each product costs O(L n ·) instead of O(L nN ·)."""
        n, L = self.n, self.L
        self.row_coeffs = np.zeros((L, n))
        GA = np.zeros((L, n))
        GH = np.zeros((L, self.H.shape[1]))
        GE = np.zeros((L, self.E.shape[1]))
        for t in np.unique(self.row_block):
            rows = np.flatnonzero(self.row_block == t)
            a = self.G[rows, n * t : n * (t + 1)]
            self.row_coeffs[rows] = a
            blk = slice(n * t, n * (t + 1))
            with np.errstate(over="ignore", invalid="ignore"):
                GA[rows] = a @ self.Abar[blk]
                GH[rows] = a @ self.H[blk]
                GE[rows] = a @ self.E[blk]
        for arr, what in ((GA, "G Abar (the tube rows seen from x0)"), (GH, "G H (the tube rows' input gains)"),
                          (GE, "G E (the tube rows' disturbance gains)")):
            check_finite(arr, "problem", what)
        self.GA, self.GH, self.GE = GA, GH, GE
        _readonly(self.row_coeffs, GA, GH, GE)

    def _disturbance_factor(self, dist):
        N, p = self.N, self.p
        if dist is None:
            S_w, mu_w = np.zeros((p, 0)), np.zeros(p)
        elif self.is_gaussian:
            S_w = np.asarray(dist.sqrt_cov, dtype=float)
            mu_w = np.asarray(dist.mean, dtype=float)
        else:
            # any law with a finite covariance: the rows' standard deviations are what the
            # distribution-free risk models need (moments only; the law's shape is not used)
            mu_w = np.asarray(dist.mean, dtype=float)
            with np.errstate(over="ignore", invalid="ignore"):
                cov = np.asarray(dist.cov, dtype=float)
            if np.all(np.isfinite(cov)) and np.all(np.isfinite(mu_w)):
                S_w = psd_factor(cov, "disturbance", strict=False)[1]
            else:
                S_w = np.zeros((p, 0))
                self.has_finite_cov = False
        self.r = S_w.shape[1]
        self.S_w = S_w
        self.S_w_pinv = np.linalg.pinv(S_w) if self.r else np.zeros((0, p))
        self.mu_W = np.tile(mu_w, N)
        self.S_W = np.kron(np.eye(N), S_w)
        # E S_W block column by block column (S_W is block diagonal); an overflow is refused
        r = self.r
        XS = np.zeros((self.E.shape[0], r * N))
        GXS = np.zeros((self.L, r * N))
        with np.errstate(over="ignore", invalid="ignore"):
            self.Gc = self.GE @ self.mu_W
            for s in range(N):
                XS[:, r * s : r * (s + 1)] = self.E[:, p * s : p * (s + 1)] @ S_w
                GXS[:, r * s : r * (s + 1)] = self.GE[:, p * s : p * (s + 1)] @ S_w
        for arr, what in ((self.Gc, "the tube rows' disturbance mean G E mu_W"),
                          (GXS, "the tube rows' disturbance factor G E S_W")):
            check_finite(arr, "problem", what)
        self.XS, self.GXS = XS, GXS
        self.sigma_open = check_finite(row_norms(GXS), "problem", "the tube rows' standard deviations")
        self.random_rows = self.sigma_open > 0
        _readonly(self.mu_W, self.S_W, self.Gc, XS, GXS, self.sigma_open, self.random_rows)

    def _input_constraints(self, system):
        N, m = self.N, self.m
        iset = system.input_set
        if iset is not None and m:
            self.P, self.q = self.problem.input_constraints()
            self.n_u_rows = iset.A.shape[0]
            self.input_box = iset.box_bounds()
            self.input_coeffs = np.tile(iset.A, (N, 1))
        else:
            self.P, self.q = np.zeros((0, m * N)), np.zeros(0)
            self.n_u_rows = 0
            self.input_box = None
            self.input_coeffs = np.zeros((0, m))
        self.input_time = np.repeat(np.arange(N), self.n_u_rows)
        if self.input_box is not None:
            self.input_lower = np.tile(self.input_box[0], N)
            self.input_upper = np.tile(self.input_box[1], N)
        else:
            self.input_lower = np.full(m * N, -np.inf)
            self.input_upper = np.full(m * N, np.inf)
        _readonly(self.input_lower, self.input_upper)

    # ---------------------------------------------------------------- checks
    def require_gaussian(self, method: str = "chance-constrained methods") -> "ProblemData":
        """``self``; ``ValueError`` with the reason when the disturbance is not Gaussian."""
        if not self.is_gaussian:
            raise ValueError(
                f"problem: {method} need a Gaussian disturbance, got {self._disturbance_name} "
                "(use particle-open / voronoi-open for other laws)"
            )
        return self

    @property
    def cov_X(self) -> np.ndarray:
        """cov X = E S_W (E S_W)ᵀ for open-loop inputs (dense, built on first use)."""
        return self.memo("cov_X", lambda: _symmetrised(self.XS @ self.XS.T))

    # ---------------------------------------------------------------- open-loop quantities
    def x0_offset(self, x0) -> np.ndarray:
        """G(Ā x0 + E μ_W): the part of G μ_X that does not depend on the inputs (``ValueError``
        naming ``x0`` when it overflows float64)."""
        with np.errstate(over="ignore", invalid="ignore"):
            out = self.GA @ np.asarray(x0, dtype=float) + self.Gc
        return check_finite(out, "x0", "G (Abar x0 + E mu_W), the tube rows' mean at x0,")

    def open_loop_margins(self, x0, U) -> np.ndarray:
        """h − G μ_X for the open-loop input sequence U."""
        return self.h - self.x0_offset(x0) - self.GH @ np.asarray(U, dtype=float)

    # ---------------------------------------------------------------- derived objects
    def memo(self, key: Hashable, factory: Callable[[], Any]) -> Any:
        """``factory()`` computed once per key and kept with this data (thread-safe)."""
        try:
            return self._memo[key]
        except KeyError:
            pass
        with self._lock:
            if key not in self._memo:
                self._memo[key] = factory()
            return self._memo[key]

    def has(self, key: Hashable) -> bool:
        """Whether :meth:`memo` already holds ``key``."""
        return key in self._memo

    def forget(self, kind: Optional[str] = None) -> None:
        """Drop memoised objects: those whose key is ``kind`` or a tuple starting with it
        (all when ``kind`` is None)."""
        with self._lock:
            for key in list(self._memo):
                if kind is None or key == kind or (isinstance(key, tuple) and key and key[0] == kind):
                    del self._memo[key]

    def tail(self, t: int) -> "ProblemData":
        """The data of the remaining horizon from time ``t``: dynamics from t, tube
        T_t..T_N, x_t in the place of x0 (``tail(0) is self``; cached)."""
        N = self.N
        if isinstance(t, bool) or int(t) != t or not 0 <= t < N:
            raise ValueError(f"t: expected an integer with 0 <= t < {N}, got {t!r}")
        t = int(t)
        data = self._tails.get(t)
        if data is None:
            with self._lock:
                data = self._tails.get(t)
                if data is None:
                    prob = self.problem
                    sub = ReachProblem(_shifted_system(prob.system, t, N), prob.tube.truncated(t),
                                       name=f"{prob.name}[{t}:]")
                    data = self._tails[t] = sub.compile()
        return data

    def __getstate__(self):  # the data is a cache: it travels as its problem
        return {"problem": self.problem}

    def __setstate__(self, state):
        self.__dict__.update(state["problem"].compile().__dict__)

    def __repr__(self) -> str:
        return (f"ProblemData({self.problem.name!r}, N={self.N}, n={self.n}, m={self.m}, p={self.p}, "
                f"L={self.L}, random rows={int(np.sum(self.random_rows))})")


def _symmetrised(C: np.ndarray) -> np.ndarray:
    C = 0.5 * (C + C.T)
    C.setflags(write=False)
    return C
