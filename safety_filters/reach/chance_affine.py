r"""``chance-affine`` and ``chance-affine-uni``: affine disturbance-feedback synthesis (§4.7, §5.5).

The controller is U = M W + d with a causal M (strictly block lower triangular, (2.23)): u_t
depends on w_0..w_{t−1}. Both methods work in the *standardised* parameterisation

.. math::

    W = \mu_W + S_W \xi,\quad \xi \sim \mathcal N(0, I),\quad S_W = I_N \otimes S_w,\qquad
    U = v + \tilde M \xi,\quad \tilde M = M S_W,\quad v = M\mu_W + d = \mathbb E[U],

which is loss-free (every causal M gives a causal M̃ and back, M = M̃ (I_N ⊗ S_w⁺),
d = v − M μ_W), works for any disturbance matrix F (W enters through E; the controller feeds
back W itself) and any PSD — possibly singular — covariance. The covariance factor of X,
C_X = H M̃ + E S_W, is carried by sparse variables Y = H M̃ defined by the dynamics
recursion Y_t = A_t Y_{t−1} + B_t M̃_t (block row t predicts x_{t+1}); this keeps the conic
data O(n r N² (n + m)) instead of the dense O(n m r N³) of H M̃ (Dubins, N = 50: one SOCP
took 2 s with Y, 54 s with H M̃ written out, both Clarabel/qdldl on the development box).
Parallel rows (the two faces ±e_l of a box) share one norm variable and one σ cone.

Chance constraints (5.6f)–(5.6g): tube row i with risk α_i and input row j with risk β_j,

.. math::

    g_i^\top \mu_X + \lVert C_X^\top g_i\rVert\,\Phi^{-1}(1-\alpha_i) \le h_i,\qquad
    p_j^\top v + \lVert \tilde M^\top p_j\rVert\,\Phi^{-1}(1-\beta_j) \le q_j .

Rows whose σ cannot depend on M (tube rows at time 1, input rows at time 0) are handled
exactly: the former are linear (as in chance-open), the latter are hard constraints (u_0 is
deterministic, so its violation risk is 0, not δ_lb).

What the bounds certify (checked against the seed)
--------------------------------------------------
Prop. 14: a feasible point of (5.6) has, for the *unsaturated* affine closed loop,
P{X ∈ 𝒯} ≥ 1 − Σα. Thm. 11 (4.19) then gives (r − Δ_U)/(1 − Δ_U) = 1 − Σα/(1 − Δ_U); its
proof (4.20)–(4.24) bounds the *conditional* probability P{X ∈ 𝒯 | U ∈ 𝒰^N} and, via
Lemma 8, the optimal Markov value r^{π*}; it is **not** a bound for the saturated affine
controller that is actually deployed (if input violations and tube violations are disjoint
events, P_sat{X ∈ 𝒯} can be as low as 1 − Σα − P{U ∉ 𝒰^N} < 1 − Σα/(1 − Δ_U)). The bound of
the saturated closed loop follows from disturbance feedback: on {U ∈ 𝒰^N} the saturated and
unsaturated trajectories coincide, so

.. math::

    \mathbb P\{X_{sat} \in \mathscr T\} \ge \mathbb P\{X \in \mathscr T,\ U \in \mathcal U^N\}
    \ge 1 - \textstyle\sum_i \alpha_i - \sum_j \beta_j \;(\ge 1 - \sum_i\alpha_i - \Delta_U),

for any saturation (clipping or projection). ``probability`` is this bound (input violations
counted as failures, as DESIGN.md's shields require); the Thm. 11 value is reported in
``extra["thm11_bound"]`` for comparison with SReachTools. Likewise chance-affine-uni reports
p − Δ (SReachTools: (p − Δ)/(1 − Δ)).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from sreach_gym.models import AffineController
from sreach_gym.models.validation import as_vector

from .chance import (
    INPUT_TOL,
    affine_moments,
    as_data,
    gaussian_tail,
    hard_row_rhs,
    pwa_epigraph_rows,
    pwa_quantile,
    pwa_risk,
    quantile,
)
from .result import PointResult, Status, outside_initial_set

__all__ = ["solve", "solve_uniform", "clear_cache"]


# ============================================================================================
# small helpers
# ============================================================================================
def _check_prob_option(value, name):
    if value is None:
        raise ValueError(
            f"{name}: required for chance-affine methods (the maximum probability Δ_U that the "
            "affine controller violates the input bounds, a number in (0, 1))"
        )
    try:
        value = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a number in (0, 1), got {value!r}") from exc
    if not (0.0 < value < 1.0):
        raise ValueError(f"{name}: expected a number in (0, 1), got {value!r}")
    return value


def _check_positive(value, name, *, integer=False, above_one=False):
    try:
        v = int(value) if integer else float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a positive number, got {value!r}") from exc
    if integer and v != value:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    if not (math.isfinite(v) and v > 0) or (above_one and v <= 1):
        raise ValueError(f"{name}: expected a {'number > 1' if above_one else 'positive number'}, got {value!r}")
    return v


class _Coo:
    """Accumulates COO triplets of a sparse matrix."""

    def __init__(self):
        self.r, self.c, self.v = [], [], []

    def add(self, rows, cols, vals):
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        vals = np.broadcast_to(np.asarray(vals, dtype=float), rows.shape).ravel()
        if rows.size:
            self.r.append(rows)
            self.c.append(cols)
            self.v.append(vals)

    def csc(self, shape):
        if not self.r:
            return sp.csc_matrix(shape)
        A = sp.coo_matrix(
            (np.concatenate(self.v), (np.concatenate(self.r), np.concatenate(self.c))), shape=shape
        ).tocsc()
        A.sum_duplicates()
        A.sort_indices()
        return A


def _positions(A: sp.csc_matrix, rows, cols):
    """Indices into ``A.data`` of the structural entries (rows[k], cols[k])."""
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    out = np.empty(rows.size, dtype=np.int64)
    for k, (r, c) in enumerate(zip(rows, cols)):
        lo, hi = A.indptr[c], A.indptr[c + 1]
        j = lo + np.searchsorted(A.indices[lo:hi], r)
        if j >= hi or A.indices[j] != r:
            raise RuntimeError("internal: dynamic entry missing from the sparsity pattern")
        out[k] = j
    return out


def _clarabel_settings(**over):
    import clarabel

    st = clarabel.DefaultSettings()
    st.verbose = False
    st.direct_solve_method = "qdldl"  # 4–5× faster than "auto" here (numerics.md §3.1)
    st.presolve_enable = False  # keeps data updates allowed
    st.input_sparse_dropzeros = False
    for k, v in over.items():
        setattr(st, k, v)
    return st


# ============================================================================================
# the variable layout shared by chance-affine and chance-affine-uni
# ============================================================================================
class _Layout:
    r"""Columns of v = E[U], the causal entries of M̃ and of Y = H M̃, plus extra groups."""

    def __init__(self, data):
        N, n, m, r = data.N, data.n, data.m, data.r
        self.data = data
        col = 0
        self.v = np.arange(m * N)
        col += m * N
        self.Mt = -np.ones((m * N, r * N), dtype=np.int64)
        self.Y = -np.ones((n * N, r * N), dtype=np.int64)
        for t in range(1, N):
            k = m * r * t
            self.Mt[m * t : m * (t + 1), : r * t] = np.arange(col, col + k).reshape(m, r * t)
            col += k
        for t in range(1, N):
            k = n * r * t
            self.Y[n * t : n * (t + 1), : r * t] = np.arange(col, col + k).reshape(n, r * t)
            col += k
        self.n_cols = col

    def add(self, k):
        out = np.arange(self.n_cols, self.n_cols + k)
        self.n_cols += k
        return out

    def recursion(self, coo: _Coo, row0: int) -> int:
        """Equality rows Y_t − A_t Y_{t−1} − B_t M̃_t = 0 (t ≥ 1); returns the next row."""
        d = self.data
        n, m, r, N = d.n, d.m, d.r, d.N
        row = row0
        for t in range(1, N):
            k = r * t
            ids = row + np.arange(n * k).reshape(n, k)
            coo.add(ids, self.Y[n * t : n * (t + 1), :k], 1.0)
            A_t, B_t = d.state_matrices[t], d.input_matrices[t]
            kp = r * (t - 1)
            if kp:
                Yp = self.Y[n * (t - 1) : n * t, :kp]
                for i in range(n):
                    for l in range(n):
                        if A_t[i, l] != 0:
                            coo.add(ids[i, :kp], Yp[l], -A_t[i, l])
            Mt = self.Mt[m * t : m * (t + 1), :k]
            for i in range(n):
                for a in range(m):
                    if B_t[i, a] != 0:
                        coo.add(ids[i], Mt[a], -B_t[i, a])
            row += n * k
        return row

    def controller(self, x):
        """(v, M̃) from a solution → AffineController U = M W + d."""
        d = self.data
        x = np.asarray(x, dtype=float)
        v = x[self.v]
        Mt = np.zeros(self.Mt.shape)
        mask = self.Mt >= 0
        Mt[mask] = x[self.Mt[mask]]
        if d.input_box is not None and d.m:
            lo, hi = d.input_box
            v = v.copy()
            v[: d.m] = np.clip(v[: d.m], lo, hi)  # u_0 is deterministic: keep it exactly in 𝒰
        M = Mt @ np.kron(np.eye(d.N), d.S_w_pinv) if d.r else np.zeros((d.m * d.N, d.p * d.N))
        dvec = v - M @ d.mu_W
        return AffineController(M, dvec, d.m, d.p)


def _row_groups(data):
    """Classify tube rows and input rows (see the module docstring)."""
    nonzero = np.linalg.norm(data.row_coeffs, axis=1) > 0
    var = (data.row_block >= 1) & (data.r > 0) & nonzero
    var_rows = np.flatnonzero(var)
    fixed = np.flatnonzero(~var)
    fixed_rand = fixed[data.sigma_open[fixed] > 0]
    fixed_det = fixed[data.sigma_open[fixed] == 0]
    if data.P.shape[0] and data.r > 0:
        in_nz = np.linalg.norm(data.input_coeffs, axis=1) > 0
        in_chance = np.flatnonzero((data.input_time >= 1) & in_nz)
        in_hard = np.flatnonzero(~((data.input_time >= 1) & in_nz))
    else:
        in_chance = np.zeros(0, dtype=int)
        in_hard = np.arange(data.P.shape[0])
    return var_rows, fixed_rand, fixed_det, in_chance, in_hard


def _share_groups(coeffs, times, idx):
    r"""Group rows whose coefficient vectors are parallel at the same time step.

    σ_i = ‖C_Xᵀ g_i‖ = ‖a_i‖ ‖C_Xᵀ â‖ with â = ±a_i/‖a_i‖, so parallel rows (e.g. the two
    faces ±e_l of a box) share one norm variable and one σ cone; row i uses w_i s_g.

    Returns (group of each row, unit vectors (G, dim), time of each group, weights w_i).
    """
    keys = {}
    grp = np.empty(idx.size, dtype=np.int64)
    w = np.empty(idx.size)
    units, gtimes = [], []
    for k, i in enumerate(idx):
        a = np.asarray(coeffs[i], dtype=float)
        nrm = float(np.linalg.norm(a))
        u = a / nrm
        lead = np.flatnonzero(np.abs(u) > 1e-14)[0]
        if u[lead] < 0:
            u = -u
        key = (int(times[i]), tuple(np.round(u, 12)))
        if key not in keys:
            keys[key] = len(units)
            units.append(u)
            gtimes.append(int(times[i]))
        grp[k] = keys[key]
        w[k] = nrm
    dim = np.shape(coeffs)[1] if np.ndim(coeffs) == 2 else 0
    return grp, np.array(units, dtype=float).reshape(len(units), dim), np.array(gtimes, dtype=np.int64), w


def _state_factor_rows(lay: _Layout, coo: _Coo, b: list, row: int, a, t: int):
    """Tail of a state σ cone: aᵀ Y_t + aᵀ (E S_W)_t over ξ_0..ξ_{t−1} (+ ‖aᵀ F_t S_w‖)."""
    d = lay.data
    n, r = d.n, d.r
    k = r * t
    XS_t = d.XS[n * t : n * (t + 1)]
    const = a @ XS_t[:, :k]
    pure = float(np.linalg.norm(a @ XS_t[:, k : k + r]))
    ids = row + np.arange(k)
    for l in range(n):
        if a[l] != 0:
            coo.add(ids, lay.Y[n * t + l, :k], -a[l])
    b.extend(const.tolist())
    row += k
    if pure > 0:
        b.append(pure)
        row += 1
    return row


def _input_factor_rows(lay: _Layout, coo: _Coo, b: list, row: int, p, t: int):
    """Tail of an input σ cone: pᵀ M̃_t over ξ_0..ξ_{t−1}."""
    d = lay.data
    m, r = d.m, d.r
    k = r * t
    ids = row + np.arange(k)
    for a in range(m):
        if p[a] != 0:
            coo.add(ids, lay.Mt[m * t + a, :k], -p[a])
    b.extend([0.0] * k)
    return row + k


def _sigma_cones(lay, coo, b, row, cones, cols, units, gtimes, kind):
    """One SOC [s_g; C_gᵀ û_g] per group; returns the next row."""
    import clarabel

    for g in range(units.shape[0]):
        start = row
        coo.add([row], [cols[g]], -1.0)
        b.append(0.0)
        if kind == "state":
            row = _state_factor_rows(lay, coo, b, row + 1, units[g], int(gtimes[g]))
        else:
            row = _input_factor_rows(lay, coo, b, row + 1, units[g], int(gtimes[g]))
        cones.append(clarabel.SecondOrderConeT(row - start))
    return row


# ============================================================================================
# the penalty-CCP SOCP subproblem (5.11)
# ============================================================================================
class _CcpModel:
    r"""Sparse conic data of (5.11) for one (problem, pwa_accuracy, Δ_U), built once.

    Per CCP iteration only the linearisation point (s_k, t_k) changes — it enters 6 matrix
    entries and 2 right-hand sides per DC row — and τ (objective); per x0 only right-hand
    sides change. Clarabel is called directly (qdldl) and the solver object is updated in
    place (``solver.update``) between iterations. Parallel rows share their σ variable and
    cone (:func:`_share_groups`), which halves the cones of box tubes.
    """

    def __init__(self, problem, pwa_accuracy: float, delta_u: float):
        import clarabel

        t0 = time.perf_counter()
        data = as_data(problem)
        self.data = data
        self.delta_u = delta_u
        # one PWA for state and input rows, built for L = all tube rows: the same ℓ⁺ as
        # chance-open, so the open-loop initial point keeps exactly its chance-open bound
        self.pwa = pwa_quantile(pwa_accuracy, max(data.L, 1), 0.5)
        var_rows, fixed_rand, fixed_det, in_chance, in_hard = _row_groups(data)
        self.var_rows, self.fixed_rand, self.fixed_det = var_rows, fixed_rand, fixed_det
        self.in_chance, self.in_hard = in_chance, in_hard
        gX, uX, tXg, wX = _share_groups(data.row_coeffs, data.row_block, var_rows)
        gU, uU, tUg, wU = _share_groups(data.input_coeffs, data.input_time, in_chance)
        self.gX, self.wX, self.gU, self.wU = gX, wX, gU, wU
        lay = self.layout = _Layout(data)
        state_chance = np.concatenate([fixed_rand, var_rows])  # rows with an α
        self.state_chance = state_chance
        nsc, nv, nic = state_chance.size, var_rows.size, in_chance.size
        c_alpha = lay.add(nsc)
        c_tX = lay.add(nsc)
        c_sX = lay.add(uX.shape[0])
        c_slX = lay.add(nv)
        c_beta = lay.add(nic)
        c_tU = lay.add(nic)
        c_sU = lay.add(uU.shape[0])
        c_slU = lay.add(nic)
        self.cols = dict(alpha=c_alpha, tX=c_tX, sX=c_sX, slX=c_slX, beta=c_beta, tU=c_tU, sU=c_sU, slU=c_slU)
        self.uX, self.tXg, self.uU, self.tUg = uX, tXg, uU, tUg
        nvar = lay.n_cols
        coo = _Coo()
        b: list = []
        cones = []
        self.x0_rows = []  # (row, tube row) pairs whose b has −G Ā x0
        row = lay.recursion(coo, 0)  # zero cone: Y recursion
        b.extend([0.0] * row)
        if row:
            cones.append(clarabel.ZeroConeT(row))
        nonneg0 = row
        row = self._linear_rows(coo, b, row)
        if row > nonneg0:
            cones.append(clarabel.NonnegativeConeT(row - nonneg0))
        # σ cones (5.11c), one per group of parallel rows
        row = _sigma_cones(lay, coo, b, row, cones, c_sX, uX, tXg, "state")
        row = _sigma_cones(lay, coo, b, row, cones, c_sU, uU, tUg, "input")
        row, dyn_r, dyn_c = self._dc_cones(coo, b, row, cones)
        self.n_rows = row
        self.A = coo.csc((row, nvar))
        self.b_static = np.array(b, dtype=float)
        assert self.b_static.size == row
        self.dyn_pos = _positions(self.A, dyn_r, dyn_c)
        self.x0_row_idx = np.array([p[0] for p in self.x0_rows], dtype=np.int64)
        self.x0_tube_idx = np.array([p[1] for p in self.x0_rows], dtype=np.int64)
        self.cones = cones
        self.q = np.zeros(nvar)
        self.q[c_alpha] = 1.0
        self.q[c_beta] = 1.0
        self.P = sp.csc_matrix((nvar, nvar))
        self.n_vars = nvar
        self.lock = threading.Lock()
        self.solver = None
        self.n_solves = 0
        self.build_time = time.perf_counter() - t0

    def _linear_rows(self, coo: _Coo, b: list, row: int) -> int:
        """The nonnegative-cone rows: time-1 chance rows, hard rows, PWA cuts, risk bounds."""
        data, lay, pwa, c = self.data, self.layout, self.pwa, self.cols
        GH = data.GH
        # (a) time-1 random rows: GH_i v + σ_i tX_i ≤ h_i − Gc_i − GA_i x0
        for k, i in enumerate(self.fixed_rand):
            nz = np.flatnonzero(GH[i])
            coo.add(np.full(nz.size, row), lay.v[nz], GH[i, nz])
            coo.add([row], [c["tX"][k]], [data.sigma_open[i]])
            b.append(data.h[i] - data.Gc[i])
            self.x0_rows.append((row, int(i)))
            row += 1
        # (b) deterministic rows
        for i in self.fixed_det:
            nz = np.flatnonzero(GH[i])
            coo.add(np.full(nz.size, row), lay.v[nz], GH[i, nz])
            b.append(float(hard_row_rhs(data.h[i])) - data.Gc[i])
            self.x0_rows.append((row, int(i)))
            row += 1
        # (c), (d) PWA cuts m_j δ − t ≤ −c_j                                         (5.10)
        for cd, ct in ((c["alpha"], c["tX"]), (c["beta"], c["tU"])):
            if cd.size:
                rr, cc, vv, rhs = pwa_epigraph_rows(pwa, cd, ct, row)
                coo.add(rr, cc, vv)
                b.extend(rhs.tolist())
                row += rhs.size
        # (e), (f) risk bounds; (g) Σβ ≤ Δ_U (5.6e); (h) slacks ≥ 0
        for cols, lo, hi in ((c["alpha"], pwa.delta_lb, 0.5), (c["beta"], pwa.delta_lb, min(0.5, self.delta_u))):
            k = cols.size
            if not k:
                continue
            coo.add(row + np.arange(k), cols, -1.0)
            b.extend([-lo] * k)
            row += k
            coo.add(row + np.arange(k), cols, 1.0)
            b.extend([hi] * k)
            row += k
        if self.in_chance.size:
            coo.add(np.full(self.in_chance.size, row), c["beta"], 1.0)
            b.append(self.delta_u)
            row += 1
        for cols in (c["slX"], c["slU"]):
            coo.add(row + np.arange(cols.size), cols, -1.0)
            b.extend([0.0] * cols.size)
            row += cols.size
        # (i) hard input rows (u_0 deterministic)
        for j in self.in_hard:
            pj = data.P[j]
            nz = np.flatnonzero(pj)
            coo.add(np.full(nz.size, row), lay.v[nz], pj[nz])
            b.append(data.q[j])
            row += 1
        return row

    def _dc_cones(self, coo: _Coo, b: list, row: int, cones: list):
        r"""DC cones (5.11d)–(5.11e) as SOCs (5.12):
        [R + ½; λ w s_g + t/λ; R − ½],  R = margin(v) + slack + lin_k(w s_g, t) − c_k."""
        import clarabel

        data, lay, c = self.data, self.layout, self.cols
        dyn_r, dyn_c = [], []
        nfr, nic = self.fixed_rand.size, self.in_chance.size
        self.dc_rows_X = np.zeros(self.var_rows.size, dtype=np.int64)
        self.dc_rows_U = np.zeros(nic, dtype=np.int64)
        groups = (
            (self.var_rows, data.GH, data.h - data.Gc, c["tX"][nfr:], c["sX"][self.gX], c["slX"],
             self.dc_rows_X, True),
            (self.in_chance, data.P, data.q, c["tU"], c["sU"][self.gU] if nic else c["sU"], c["slU"],
             self.dc_rows_U, False),
        )
        for rows_, coef, base_b, tcols, scols, slcols, dc_rows, is_state in groups:
            for k, i in enumerate(rows_):
                tcol, scol, slcol = tcols[k], scols[k], slcols[k]
                nz = np.flatnonzero(coef[i])
                for rr_ in (row, row + 2):
                    coo.add(np.full(nz.size, rr_), lay.v[nz], coef[i, nz])
                    coo.add([rr_, rr_, rr_], [slcol, scol, tcol], [-1.0, -1.0, -1.0])
                coo.add([row + 1, row + 1], [scol, tcol], [-1.0, -1.0])
                dyn_r += [row, row, row + 1, row + 1, row + 2, row + 2]
                dyn_c += [scol, tcol] * 3
                b.extend([base_b[i] + 0.5, 0.0, base_b[i] - 0.5])
                if is_state:
                    self.x0_rows.append((row, int(i)))
                    self.x0_rows.append((row + 2, int(i)))
                dc_rows[k] = row
                cones.append(clarabel.SecondOrderConeT(3))
                row += 3
        return row, dyn_r, dyn_c

    def row_sigmas(self, x):
        """Per-DC-row norm values w_i s_g(i) of a solution (state rows, input rows)."""
        sX = self.wX * np.maximum(x[self.cols["sX"]], 0.0)[self.gX] if self.gX.size else np.zeros(0)
        sU = self.wU * np.maximum(x[self.cols["sU"]], 0.0)[self.gU] if self.gU.size else np.zeros(0)
        return sX, sU

    @staticmethod
    def scaling(s_k, t_k, balanced: bool):
        r"""λ² of the DC split s·t = ½[(λs + t/λ)² − λ²s² − t²/λ²] at (s_k, t_k).

        λ = 1 is the split printed in (5.8g)/(5.11d). "balanced" takes λ² = t_k/s_k, which
        makes the convexification error ½λ²(s−s_k)² + ½(t−t_k)²/λ² = ½ s_k t_k (relative
        changes squared) scale-free; the linearised concave part is then the first-order
        Taylor expansion t_k s + s_k t − s_k t_k of s·t. Rows with s_k = 0 or t_k = 0 use
        λ = 1. Any λ > 0 gives a convex restriction of the same DC constraint (5.8g).
        """
        lam2 = np.ones_like(s_k)
        if balanced:
            ok = (s_k > 0) & (t_k > 0)
            lam2[ok] = np.clip(t_k[ok] / s_k[ok], 1e-8, 1e8)
        return lam2

    def b_for(self, x0, s_k_X, t_k_X, s_k_U, t_k_U, lamX, lamU):
        b = self.b_static.copy()
        b[self.x0_row_idx] -= self.data.GA[self.x0_tube_idx] @ x0
        cX = 0.5 * (lamX * s_k_X**2 + t_k_X**2 / lamX)
        b[self.dc_rows_X] -= cX
        b[self.dc_rows_X + 2] -= cX
        cU = 0.5 * (lamU * s_k_U**2 + t_k_U**2 / lamU)
        b[self.dc_rows_U] -= cU
        b[self.dc_rows_U + 2] -= cU
        return b

    def dyn_values(self, s_k_X, t_k_X, s_k_U, t_k_U, lamX, lamU):
        """Matrix entries of the DC cones, per DC row: rows (R+½, λs+t/λ, R−½) × (s_g, t).

        s_k are the rows' norms w_i s_g at the linearisation point; the row's σ variable is
        w_i s_g, so every coefficient on the shared column s_g carries the factor w_i.
        """
        out = []
        for s_k, t_k, lam2, w in ((s_k_X, t_k_X, lamX, self.wX), (s_k_U, t_k_U, lamU, self.wU)):
            lam = np.sqrt(lam2)
            a_s, a_t = -lam2 * s_k * w, -t_k / lam2
            out.append(np.stack([a_s, a_t, -lam * w, -1.0 / lam, a_s, a_t], axis=1).ravel())
        return np.concatenate(out)


def _model(problem, kind: str, key: tuple, factory):
    """(model, cache_hit): a conic model kept with ``problem.compile()``."""
    data = as_data(problem)
    full = (kind,) + key
    hit = data.has(full)
    return data.memo(full, factory), hit


def clear_cache(problem) -> None:
    """Drop the chance-affine models kept with ``problem`` (they are rebuilt on next use)."""
    data = as_data(problem)
    data.forget("chance-affine-ccp")
    data.forget("chance-affine-uni")


# ============================================================================================
# certificates of an affine controller
# ============================================================================================
def _assess(problem, x0, controller, pwa, delta_u):
    """A-posteriori PWA bound (saturated closed loop) and diagnostics of a controller."""
    mom = affine_moments(problem, x0, controller)
    a = pwa_risk(mom["state_margin"], mom["state_sigma"], pwa)
    bta = pwa_risk(mom["input_margin"], mom["input_sigma"], pwa, det_tol=INPUT_TOL)
    ex_a = gaussian_tail(mom["state_margin"], mom["state_sigma"])
    ex_b = gaussian_tail(mom["input_margin"], mom["input_sigma"], det_tol=INPUT_TOL)
    sa, sb = float(np.sum(a)), float(np.sum(bta))
    return {
        "bound": max(0.0, 1.0 - sa - sb),
        "alpha": a,
        "beta": bta,
        "sum_alpha": sa,
        "sum_beta": sb,
        "boole_exact": max(0.0, 1.0 - float(np.sum(ex_a)) - float(np.sum(ex_b))),
        "boole_exact_state": max(0.0, 1.0 - float(np.sum(ex_a))),
        "input_violation_bound": float(np.sum(ex_b)),
        "thm11_bound": max(0.0, 1.0 - sa / (1.0 - delta_u)) if sb <= delta_u else 0.0,
        "moments": mom,
    }


def _linearisation_point(model: _CcpModel, assess):
    """(s_k, t_k) for the state and input DC rows from an assessed controller."""
    pwa = model.pwa
    mom = assess["moments"]
    sX = np.array(mom["state_sigma"][model.var_rows])
    aX = np.clip(assess["alpha"][model.var_rows], pwa.delta_lb, pwa.max_delta)
    tX = np.asarray(pwa(aX), dtype=float).reshape(-1)
    sU = np.array(mom["input_sigma"][model.in_chance])
    nic = model.in_chance.size
    beta_u = min(model.delta_u / max(nic, 1), 0.5)  # the seed's equal split (§5.5.4)
    bU = assess["beta"][model.in_chance]
    bU = np.where(sU > 0, np.clip(bU, pwa.delta_lb, min(0.5, model.delta_u)), beta_u)
    tU = np.asarray(pwa(bU), dtype=float).reshape(-1) if nic else np.zeros(0)
    return sX, tX, sU, tU


def _common_checks(problem, x0, max_input_viol_prob):
    x0 = as_vector(x0, "x0", dim=problem.state_dim)
    delta_u = _check_prob_option(max_input_viol_prob, "max_input_viol_prob")
    if problem.input_dim == 0 or problem.system.input_set is None:
        raise ValueError("problem: chance-affine methods need a controlled system with an input set")
    as_data(problem).require_gaussian("chance-constrained methods")
    return x0, delta_u


def _warm_controller(warm_start, problem):
    if warm_start is None:
        return None
    ctrl = getattr(warm_start, "controller", warm_start)
    if ctrl is None:
        return None
    if not (hasattr(ctrl, "M") and hasattr(ctrl, "d")):
        raise TypeError(
            f"warm_start: expected a PointResult or AffineController, got {type(warm_start).__name__}"
        )
    if ctrl.horizon != problem.horizon or ctrl.input_dim != problem.input_dim or ctrl.disturbance_dim != problem.disturbance_dim:
        raise ValueError("warm_start: the controller does not match the problem's horizon/dimensions")
    return ctrl


# ============================================================================================
# chance-affine: penalty CCP (Alg. 1) on the DC program (5.8)
# ============================================================================================
def solve(
    problem,
    x0,
    *,
    max_input_viol_prob=None,
    pwa_accuracy: float = 1e-3,
    tau_initial: float = 1.0,
    scaling_tau: float = 2.0,
    tau_max: float = 1e5,
    iter_max: int = 200,
    dc_conv_tol: float = 1e-4,
    slack_tol: float = 1e-8,
    warm_start=None,
    dc_scaling: str = "balanced",
    rng=None,
    verbose: bool = False,
) -> PointResult:
    r"""Chance-affine point synthesis: DC program (5.8) by the penalty CCP (Alg. 1), SOCP (5.11).

    Each CCP iteration solves the SOCP (5.11) — σ cones (5.11c), PWA epigraphs (5.10), the
    linearised bilinear constraints (5.11d)–(5.11e) written as 3-D SOCs by (5.12), with a
    nonnegative slack per DC row penalised by τ — and moves the linearisation point to its
    solution. The objective is Σα_i + Σβ_j (the risk of the saturated closed loop that is
    certified, see the module docstring) subject to Σβ_j ≤ Δ_U; (5.8a) minimises Σα_i only.

    Parameters
    ----------
    problem : ReachProblem
        Gaussian disturbance (any disturbance matrix F, any PSD covariance).
    x0 : (n,) array
    max_input_viol_prob : float
        Δ_U ∈ (0, 1), required: Σ_j β_j ≤ Δ_U bounds P{U ∉ 𝒰^N} of the unsaturated affine
        controller ((4.17e), (5.6e)).
    pwa_accuracy : float
        η of Alg. 5 for ℓ⁺ (5.10); the same ℓ⁺ as chance-open (domain bound from L tube rows).
    tau_initial, scaling_tau, tau_max : float
        Penalty schedule τ_0 = 1, τ_{k+1} = min(γ τ_k, τ_max) with γ = 2, τ_max = 1e5 (§5.5.4).
    iter_max : int
        Maximum CCP iterations (200).
    dc_conv_tol, slack_tol : float
        Stop when |obj_k − obj_{k−1}| ≤ dc_conv_tol (2.15a) **and** both the state and the
        input slack sums are ≤ slack_tol (2.15b). (SReachTools checks the input slack twice.)
    warm_start : PointResult or AffineController, optional
        Start the CCP from this controller (it is also a candidate). Default: the chance-open
        solution (M = 0, U*), which is feasible for (5.8) — so the result is never below
        chance-open.
    verbose : bool
        Print one line per CCP iteration.
    rng
        Unused (a deterministic program); accepted like every method.
    dc_scaling : {"balanced", "seed"}
        How the bilinear term s·t of (5.8g)–(5.8h) is split into a difference of convex
        functions: "seed" is ½(s+t)² − ½(s²+t²) as printed in (5.8g)/(5.11d); "balanced"
        (default) rescales it per row, ½(λs+t/λ)² − ½(λ²s²+t²/λ²) with λ² = t_k/s_k at the
        linearisation point (see ``_CcpModel.scaling``). Both are convex restrictions of the
        same DC constraint, so every slack-free iterate is feasible for (5.8); "balanced"
        needs far fewer CCP iterations (σ ~ 1e-2 and Φ⁻¹ ~ 4 differ by orders of magnitude).

    Returns
    -------
    PointResult
        ``probability`` = 1 − Σα_i − Σβ_j of the best candidate (the chance-open start, the
        warm start, and every CCP iterate whose state and input slacks are ≤ slack_tol),
        recomputed a posteriori from the returned controller with ℓ⁺ (never from an iterate
        with slack, never with solver tolerance in it): a lower bound of P{X ∈ tube} for the
        **saturated** closed loop (module docstring). ``extra``: ``thm11_bound``
        (1 − Σα/(1 − Δ_U), the seed's/SReachTools' value, a bound on the conditional
        probability P{X ∈ 𝒯 | U ∈ 𝒰^N}), ``boole_exact`` (1 − exact Gaussian tails of states
        and inputs, ≥ probability), ``input_violation_bound`` (Σ exact input tails ≥
        P{U ∉ 𝒰^N}), ``iterations``, ``history``, ``converged``, ``chance_open``
        (its bound), ``cache_hit``, ``build_time``.
        Status ``optimal`` when the stop rule was met; ``not-converged`` when iter_max was
        reached, or a subproblem failed, but a slack-free candidate exists (its bound is
        returned). Without any candidate the probability is 0 and the status is
        ``infeasible`` (a subproblem was infeasible, or the CCP stalled at τ_max with
        positive slack: (2.15a) holds relative to the penalised objective but (2.15b) does
        not), ``solver-failed`` (Clarabel error) or ``not-converged`` (iter_max).
    """
    t0 = time.perf_counter()
    x0, delta_u = _common_checks(problem, x0, max_input_viol_prob)
    opts = _ccp_options(pwa_accuracy, tau_initial, scaling_tau, tau_max, iter_max, dc_conv_tol, slack_tol,
                        dc_scaling, verbose)
    out = outside_initial_set(METHOD, problem, x0, t0)
    if out is not None:
        return out
    warm = _warm_controller(warm_start, problem)
    model, hit = _model(problem, "chance-affine-ccp", (opts.pwa_accuracy, delta_u),
                        lambda: _CcpModel(problem, opts.pwa_accuracy, delta_u))
    extra = {"cache_hit": hit, "build_time": 0.0 if hit else model.build_time}
    candidates, start = _ccp_candidates(problem, x0, warm, model, opts, extra)
    run = _run_ccp(model, problem, x0, start, opts, candidates)
    extra.update(iterations=len(run.history), history=run.history, converged=run.converged, stalled=run.stalled)
    return _ccp_result(problem, x0, candidates, run, opts, extra, t0)


METHOD = "chance-affine"


@dataclass(frozen=True)
class _CcpOptions:
    pwa_accuracy: float
    tau: float
    gamma: float
    tau_max: float
    iter_max: int
    dc_conv_tol: float
    slack_tol: float
    balanced: bool
    verbose: bool


def _ccp_options(pwa_accuracy, tau_initial, scaling_tau, tau_max, iter_max, dc_conv_tol, slack_tol, dc_scaling,
                 verbose) -> _CcpOptions:
    if dc_scaling not in ("balanced", "seed"):
        raise ValueError(f"dc_scaling: expected 'balanced' or 'seed', got {dc_scaling!r}")
    return _CcpOptions(
        pwa_accuracy=_check_positive(pwa_accuracy, "pwa_accuracy"),
        tau=_check_positive(tau_initial, "tau_initial"),
        gamma=_check_positive(scaling_tau, "scaling_tau", above_one=True),
        tau_max=_check_positive(tau_max, "tau_max"),
        iter_max=_check_positive(iter_max, "iter_max", integer=True),
        dc_conv_tol=_check_positive(dc_conv_tol, "dc_conv_tol"),
        slack_tol=_check_positive(slack_tol, "slack_tol"),
        balanced=dc_scaling == "balanced",
        verbose=bool(verbose),
    )


def _ccp_candidates(problem, x0, warm, model: _CcpModel, opts: _CcpOptions, extra):
    """The starting candidates (warm start, chance-open) and the first linearisation point."""
    from . import chance_open

    pwa, delta_u = model.pwa, model.delta_u
    candidates = []  # (bound, controller, assess, origin)
    start = None
    if warm is not None:
        a = _assess(problem, x0, warm, pwa, delta_u)
        candidates.append((a["bound"], warm, a, "warm-start"))
        start = a
    co = chance_open.solve(problem, x0, pwa_accuracy=opts.pwa_accuracy)
    extra["chance_open"] = co.probability if co.controller is not None else None
    if co.controller is not None:
        a = _assess(problem, x0, co.controller, pwa, delta_u)
        candidates.append((a["bound"], co.controller, a, "chance-open"))
        if start is None:
            start = a
    if start is not None:
        return candidates, _linearisation_point(model, start)
    # the seed's initialisation (§5.5.4): M = 0, equal risks (1 − Δ_U)/L, Δ_U / L_U
    d = model.data
    nsc = max(model.state_chance.size, 1)
    sX = d.sigma_open[model.var_rows]
    tX = np.full(sX.size, float(quantile(min((1 - delta_u) / nsc, 0.5))))
    nic = model.in_chance.size
    tU = np.full(nic, float(quantile(min(delta_u / max(nic, 1), 0.5))))
    return candidates, (sX, tX, np.zeros(nic), tU)


@dataclass
class _CcpRun:
    history: list = field(default_factory=list)
    converged: bool = False
    stalled: bool = False
    message: str = ""


def _ccp_subproblem(model: _CcpModel, A, q, b, settings):
    """One Clarabel solve of (5.11) (the solver object is kept and updated in place)."""
    import clarabel

    if model.solver is None:  # symbolic factorisation kept across calls
        model.solver = clarabel.DefaultSolver(model.P, q, A, b, model.cones, settings)
    else:
        model.solver.update(q=q, A=A, b=b)
    return model.solver.solve()


def _run_ccp(model: _CcpModel, problem, x0, start, opts: _CcpOptions, candidates) -> _CcpRun:
    """The penalty CCP (Alg. 1): solve (5.11), move the linearisation point, raise τ."""
    sX, tX, sU, tU = start
    run = _CcpRun()
    settings = _clarabel_settings()
    cols, tau = model.cols, opts.tau
    prev_obj = prev_pobj = None
    with model.lock:
        A, q = model.A.copy(), model.q.copy()
        for it in range(1, opts.iter_max + 1):
            lamX, lamU = model.scaling(sX, tX, opts.balanced), model.scaling(sU, tU, opts.balanced)
            A.data[model.dyn_pos] = model.dyn_values(sX, tX, sU, tU, lamX, lamU)
            b = model.b_for(x0, sX, tX, sU, tU, lamX, lamU)
            q[cols["slX"]] = tau
            q[cols["slU"]] = tau
            try:
                sol = _ccp_subproblem(model, A, q, b, settings)
            except Exception as exc:  # never let a solver error escape
                model.solver = None
                run.message = f"Clarabel failed: {exc!r}"
                break
            model.n_solves += 1
            st = str(sol.status)
            if st not in ("Solved", "AlmostSolved"):
                run.message = f"CCP subproblem {it}: Clarabel status {st}"
                break
            x = np.asarray(sol.x, dtype=float)
            slX = float(np.sum(np.maximum(x[cols["slX"]], 0.0)))
            slU = float(np.sum(np.maximum(x[cols["slU"]], 0.0)))
            obj = float(np.sum(x[cols["alpha"]]) + np.sum(x[cols["beta"]]))
            rec = {"iteration": it, "tau": tau, "objective": obj, "state_slack": slX,
                   "input_slack": slU, "status": st, "ipm_iterations": int(sol.iterations)}
            slack_free = slX <= opts.slack_tol and slU <= opts.slack_tol
            if slack_free:
                ctrl = model.layout.controller(x)
                a = _assess(problem, x0, ctrl, model.pwa, model.delta_u)
                candidates.append((a["bound"], ctrl, a, f"iteration {it}"))
                rec["bound"] = a["bound"]
            run.history.append(rec)
            if opts.verbose:
                print(f"chance-affine it {it:3d} tau {tau:9.3g} obj {obj:.6g} slack X {slX:.2e} "
                      f"U {slU:.2e} bound {rec.get('bound', float('nan')):.6f}")
            pobj = obj + tau * (slX + slU)
            if prev_obj is not None and abs(obj - prev_obj) <= opts.dc_conv_tol and slack_free:
                run.converged = True
                break
            if (not slack_free and tau >= opts.tau_max and prev_pobj is not None
                    and abs(pobj - prev_pobj) <= opts.dc_conv_tol * max(1.0, abs(pobj))):
                # (2.15a) holds (relative to the penalised objective) at the largest penalty
                # but (2.15b) does not: the CCP has settled on a point with positive slack
                run.stalled = True
                run.message = (f"the CCP stalled at tau = tau_max with slack {slX:.3g} (state) / "
                               f"{slU:.3g} (input) > slack_tol")
                break
            prev_obj, prev_pobj = obj, pobj
            sX, sU = model.row_sigmas(x)
            tX = x[cols["tX"]][model.fixed_rand.size:]  # state_chance = [fixed_rand, var_rows]
            tU = x[cols["tU"]]
            tau = min(opts.gamma * tau, opts.tau_max)
    return run


def _ccp_result(problem, x0, candidates, run: _CcpRun, opts: _CcpOptions, extra, t0) -> PointResult:
    """The best slack-free candidate as a PointResult (its a-posteriori bound)."""
    if not candidates:
        if run.stalled or "Infeasible" in run.message:
            status = Status.INFEASIBLE
        elif run.message:
            status = Status.SOLVER_FAILED
        else:
            status = Status.NOT_CONVERGED
        msg = run.message or "the CCP reached no slack-free iterate and chance-open gave no start"
        return PointResult.failed(METHOD, problem, x0, status, msg, t0, extra=extra)
    bound, ctrl, a, origin = max(candidates, key=lambda c: c[0])
    extra.update(origin=origin, thm11_bound=a["thm11_bound"], boole_exact=a["boole_exact"],
                 boole_exact_state=a["boole_exact_state"], input_violation_bound=a["input_violation_bound"],
                 sum_state_risk=a["sum_alpha"], sum_input_risk=a["sum_beta"])
    if run.converged:
        status, msg = Status.OPTIMAL, f"penalty CCP converged in {len(run.history)} iterations (best: {origin})"
    else:
        status = Status.NOT_CONVERGED
        msg = (run.message + "; " if run.message else f"iter_max = {opts.iter_max} reached; ") + \
            f"returning the best slack-free candidate ({origin})"
    return PointResult.solved(METHOD, problem, x0, bound, ctrl, t0, is_lower_bound=True, status=status,
                              message=msg, extra=extra, risk_allocation=a["alpha"],
                              input_risk_allocation=a["beta"])


# ============================================================================================
# chance-affine-uni: bisection with exact Φ⁻¹ (sreachtools.md §3.4)
# ============================================================================================
class _UniModel:
    r"""Feasibility SOCP of chance-affine-uni for fixed per-row quantiles κ_X, κ_U.

    One norm variable s_g ≥ ‖C_Xᵀ û_g‖ (or ‖M̃ᵀ p̂_g‖) per group of parallel rows, and linear
    rows g_iᵀ μ_X + κ_X w_i s_g ≤ h_i (time ≥ 2), g_iᵀ μ_X ≤ h_i − κ_X σ_i (time 1),
    p_jᵀ v + κ_U w_j s_g ≤ q_j (time ≥ 1), hard time-0 inputs. A new (p, Δ) changes only the
    κ entries and right-hand sides, a new x0 only right-hand sides: one Clarabel object is
    updated in place.
    """

    def __init__(self, problem):
        import clarabel

        t0 = time.perf_counter()
        data = as_data(problem)
        self.data = data
        var_rows, fixed_rand, fixed_det, in_chance, in_hard = _row_groups(data)
        self.var_rows, self.fixed_rand, self.fixed_det = var_rows, fixed_rand, fixed_det
        self.in_chance, self.in_hard = in_chance, in_hard
        gX, uX, tXg, wX = _share_groups(data.row_coeffs, data.row_block, var_rows)
        gU, uU, tUg, wU = _share_groups(data.input_coeffs, data.input_time, in_chance)
        lay = self.layout = _Layout(data)
        c_sX = lay.add(uX.shape[0])
        c_sU = lay.add(uU.shape[0])
        coo = _Coo()
        b: list = []
        cones = []
        row = lay.recursion(coo, 0)
        b.extend([0.0] * row)
        if row:
            cones.append(clarabel.ZeroConeT(row))
        nn0 = row
        GH = data.GH
        x0_rows, sig_rows, sig_vals = [], [], []
        for i in np.concatenate([fixed_rand, fixed_det]).astype(int):
            nz = np.flatnonzero(GH[i])
            coo.add(np.full(nz.size, row), lay.v[nz], GH[i, nz])
            hi = data.h[i] if data.sigma_open[i] > 0 else float(hard_row_rhs(data.h[i]))
            b.append(hi - data.Gc[i])
            x0_rows.append((row, int(i)))
            if data.sigma_open[i] > 0:
                sig_rows.append(row)
                sig_vals.append(float(data.sigma_open[i]))
            row += 1
        dyn_r, dyn_c, dyn_w, dyn_kind = [], [], [], []
        for k, i in enumerate(var_rows):
            nz = np.flatnonzero(GH[i])
            coo.add(np.full(nz.size, row), lay.v[nz], GH[i, nz])
            coo.add([row], [c_sX[gX[k]]], [1.0])
            dyn_r.append(row), dyn_c.append(c_sX[gX[k]]), dyn_w.append(wX[k]), dyn_kind.append(0)
            b.append(data.h[i] - data.Gc[i])
            x0_rows.append((row, int(i)))
            row += 1
        for k, j in enumerate(in_chance):
            pj = data.P[j]
            nz = np.flatnonzero(pj)
            coo.add(np.full(nz.size, row), lay.v[nz], pj[nz])
            coo.add([row], [c_sU[gU[k]]], [1.0])
            dyn_r.append(row), dyn_c.append(c_sU[gU[k]]), dyn_w.append(wU[k]), dyn_kind.append(1)
            b.append(data.q[j])
            row += 1
        for j in in_hard:
            pj = data.P[j]
            nz = np.flatnonzero(pj)
            coo.add(np.full(nz.size, row), lay.v[nz], pj[nz])
            b.append(data.q[j])
            row += 1
        if row > nn0:
            cones.append(clarabel.NonnegativeConeT(row - nn0))
        row = _sigma_cones(lay, coo, b, row, cones, c_sX, uX, tXg, "state")
        row = _sigma_cones(lay, coo, b, row, cones, c_sU, uU, tUg, "input")
        self.n_rows = row
        self.A = coo.csc((row, lay.n_cols))
        self.b_static = np.array(b, dtype=float)
        self.x0_row_idx = np.array([p_[0] for p_ in x0_rows], dtype=np.int64)
        self.x0_tube_idx = np.array([p_[1] for p_ in x0_rows], dtype=np.int64)
        self.sig_row_idx = np.array(sig_rows, dtype=np.int64)
        self.sig_val = np.array(sig_vals, dtype=float)
        self.dyn_pos = _positions(self.A, dyn_r, dyn_c)
        self.dyn_w = np.array(dyn_w, dtype=float)
        self.dyn_is_input = np.array(dyn_kind, dtype=bool)
        self.cones = cones
        self.q = np.zeros(lay.n_cols)
        self.P = sp.csc_matrix((lay.n_cols, lay.n_cols))
        self.n_state_chance = int(var_rows.size + fixed_rand.size)
        self.n_input_chance = int(in_chance.size)
        self.lock = threading.Lock()
        self.solver = None
        self.build_time = time.perf_counter() - t0

    def data_for(self, x0, kx, ku):
        A = self.A.copy()
        A.data[self.dyn_pos] = self.dyn_w * np.where(self.dyn_is_input, ku, kx)
        b = self.b_static.copy()
        b[self.x0_row_idx] -= self.data.GA[self.x0_tube_idx] @ x0
        b[self.sig_row_idx] -= kx * self.sig_val
        return A, b



def _bisect(test, good: float, bad: float, tol: float):
    """Bisection of a monotone feasibility ``test(v) -> (ok, ...)`` between the end ``good``
    (taken as feasible) and ``bad`` (either order): (the last feasible midpoint, its result), or
    None when no midpoint was feasible."""
    found = None
    while abs(bad - good) > tol:
        mid = 0.5 * (good + bad)
        res = test(mid)
        if res[0]:
            good, found = mid, (mid, res)
        else:
            bad = mid
    return found

def solve_uniform(
    problem,
    x0,
    *,
    max_input_viol_prob=None,
    state_bisect_tol: float = 1e-3,
    input_bisect_tol: float = 1e-3,
    rng=None,
    verbose: bool = False,
) -> PointResult:
    r"""Chance-affine-uni: uniform risk allocation, bisection, exact Φ⁻¹ (sreachtools.md §3.4).

    For a safety level p and an input-violation level Δ, every chance tube row gets risk
    (1 − p)/L_X and every chance input row Δ/L_U; the constraints (5.6f)–(5.6g) are then
    SOCs in (v, M̃) with exact quantiles κ = Φ⁻¹(1 − ·) (no PWA). Outer bisection on p (tol
    ``state_bisect_tol``) tests feasibility at Δ = Δ_U; then an inner bisection (tol
    ``input_bisect_tol``) finds the smallest feasible Δ at the best p.

    Returns
    -------
    PointResult
        ``probability`` = p − Δ: by Boole, Σα = 1 − p and Σβ = Δ, so p − Δ lower-bounds
        P{X ∈ 𝒯, U ∈ 𝒰^N} and hence the saturated closed loop (module docstring); it is
        additionally capped by the exact a-posteriori Boole value of the returned controller.
        ``extra["thm11_bound"]`` = (p − Δ)/(1 − Δ), SReachTools' value (Thm. 11: a bound on
        P{X ∈ 𝒯 | U ∈ 𝒰^N}, not on the saturated loop). No feasible p: status ``infeasible``,
        probability 0 (SReachTools: "Uniform risk allocation is not possible"). ``rng`` is
        unused; ``verbose`` prints one line per SOCP.
    """
    import clarabel

    t0 = time.perf_counter()
    x0, delta_u = _common_checks(problem, x0, max_input_viol_prob)
    state_bisect_tol = _check_positive(state_bisect_tol, "state_bisect_tol")
    input_bisect_tol = _check_positive(input_bisect_tol, "input_bisect_tol")
    method = "chance-affine-uni"
    out = outside_initial_set(method, problem, x0, t0)
    if out is not None:
        return out
    model, hit = _model(problem, "chance-affine-uni", (), lambda: _UniModel(problem))
    extra = {"cache_hit": hit, "build_time": 0.0 if hit else model.build_time}
    Lx, Lu = model.n_state_chance, model.n_input_chance
    settings = _clarabel_settings()
    n_solves = [0]

    def feasible(p, dlt):
        """Solve the SOCP at (p, Δ); return (feasible, controller, exact bound)."""
        kx = float(quantile((1.0 - p) / Lx)) if Lx else 0.0
        ku = float(quantile(dlt / Lu)) if Lu else 0.0
        if not (np.isfinite(kx) and np.isfinite(ku)):
            return False, None, 0.0
        A, b = model.data_for(x0, kx, ku)
        try:
            if model.solver is None:  # symbolic factorisation kept across calls
                model.solver = clarabel.DefaultSolver(model.P, model.q, A, b, model.cones, settings)
            else:
                model.solver.update(A=A, b=b)
            sol = model.solver.solve()
        except Exception:
            model.solver = None
            return False, None, 0.0
        n_solves[0] += 1
        if str(sol.status) not in ("Solved", "AlmostSolved"):
            return False, None, 0.0
        ctrl = model.layout.controller(sol.x)
        mom = affine_moments(problem, x0, ctrl)
        risk = float(np.sum(gaussian_tail(mom["state_margin"], mom["state_sigma"])))
        risk += float(np.sum(gaussian_tail(mom["input_margin"], mom["input_sigma"], det_tol=INPUT_TOL)))
        exact = max(0.0, 1.0 - risk)
        target = p - (dlt if Lu else 0.0)
        if verbose:
            print(f"chance-affine-uni p {p:.6f} delta {dlt:.4g}: exact bound {exact:.6f}")
        return exact >= target - 1e-6, ctrl, exact

    with model.lock:
        lo = max(0.0, 1.0 - 0.5 * Lx) if Lx else 0.0
        hi = 1.0
        best = None  # (p, Δ, controller, exact)
        d_top = delta_u if Lu else 0.0
        if Lx == 0:  # no random tube rows: the safety level is 1 or nothing
            lo = hi = 1.0
        ok, ctrl, ex = feasible(lo, d_top) if lo > 0 else (False, None, 0.0)
        if ok:
            best = (lo, d_top, ctrl, ex)
        # the largest safety level p (input risk Δ at its top), then the least Δ at that p
        found = _bisect(lambda mid: feasible(mid, d_top), lo, hi, state_bisect_tol)
        if found is not None:
            best = (found[0], d_top) + found[1][1:]
        if best is not None and Lu:
            p = best[0]
            found = _bisect(lambda mid: feasible(p, mid), best[1], 0.0, input_bisect_tol)
            if found is not None:
                best = (p, found[0]) + found[1][1:]
    extra["socp_solves"] = n_solves[0]
    if best is None:
        return PointResult.failed(method, problem, x0, Status.INFEASIBLE,
                                  "uniform risk allocation is not possible at any safety level (try chance-affine)",
                                  t0, extra=extra)
    p, dlt, ctrl, exact = best
    bound = max(0.0, min(p - dlt, exact))
    extra.update(safety_level=p, input_violation_level=dlt, boole_exact=exact,
                 thm11_bound=max(0.0, (p - dlt) / (1.0 - dlt)))
    alpha = np.zeros(model.data.L)
    alpha[np.concatenate([model.var_rows, model.fixed_rand]).astype(int)] = (1 - p) / max(Lx, 1)
    beta = np.zeros(model.data.P.shape[0])
    beta[model.in_chance] = dlt / max(Lu, 1)
    return PointResult.solved(method, problem, x0, bound, ctrl, t0, is_lower_bound=True,
                              message=f"bisection: p = {p:.4f}, Δ = {dlt:.4g} ({n_solves[0]} SOCPs)",
                              extra=extra, risk_allocation=alpha, input_risk_allocation=beta)
