r"""Compiled kernels of the shields' step path: exact Boole risks and the exact-risk step problems.

A plan from time t has a free part d (open-loop inputs, or the bias of an affine plan with its
gain fixed); every chance row of the remaining horizon is affine in d,

.. math::

    \text{margin}_i(d) = c_i - a_i^\top d, \qquad c_i = r_i - (\text{the row's offset at } x_t),

with a standard deviation σ_i ≥ 0 that does not depend on d. The exact Boole risk (5.7) of
the plan is

.. math::

    R(d) = \sum_{\sigma_i > 0} \Phi(-\text{margin}_i/\sigma_i)
         + \#\{\sigma_i = 0:\ \text{margin}_i < -\text{tol}_i\}
         + \#\{j:\ d_j \notin [\ell_j - \text{tol}_b, u_j + \text{tol}_b]\},

the last term counting deterministic input rows outside the box (open-loop plans). With
z_i = margin_i/σ_i, ∇R = Σ φ(z_i)/σ_i · a_i and ∇²R = Σ z_i φ(z_i)/σ_i² · a_i a_iᵀ; each tail
is convex in d where z_i ≥ 0, so on {R ≤ b} with b ≤ 0.5 (every row's risk ≤ 0.5, i.e. every
z_i ≥ 0) the exact-risk sublevel set is convex.

Two step problems, solved here without PWA pieces (DESIGN.md, "The step path"):

* :func:`project` — the closest first input: minimise
  ½ Σ_{j<m} w_j (d_j − r_j)² + ε R(d) + ½ ρ Σ_j (d_j − d̂_j)² subject to R(d) ≤ b and the
  box, by a sequential quadratic programme with the exact Hessian of R (a projected Newton
  step on the box, one linearised risk row, an ℓ1 merit line search). ε is the least-risk
  tie-break among equally close inputs (as in the LP), ρ a proximal term toward d̂ (the
  fallback) that makes the remainder unique.
* :func:`min_risk` — the least exact risk R(d) + ½ ρ ‖d − d̂‖² over the box (projected Newton):
  the max-safety plan at a reset, or with u_t fixed (lo = hi on its entries) the best
  remainder for a given first input.

The shield's step path calls them through one-call compositions on packed rows: :func:`accept`
(the candidates that need no solve) and :func:`decide` (the rest of a step's decision after
accept where the step problem is the whole plan: the keep-slack bound and solve, or the
projection within b and the keep-slack re-solve and choice) — each the same numbers as the
calls it composes.

Every returned point is only a candidate: the shield verifies it by its exact risk
(:func:`risk`, the same function its budget uses), so the solver's tolerance never enters a
certificate. Deterministic: fixed iteration rules, no randomness, no state between calls.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["risk", "risk_parts", "project", "min_risk", "offset", "offset_risk", "accept", "decide",
           "STATUS"]

_SQRT1_2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)

from .step_rows import MIN_BUDGET, SOLVER_STATUS as STATUS  # noqa: E402  (defined without numba)
from safety_filters.reach.chance import INPUT_TOL  # noqa: E402


#: Risk models (:mod:`safety_filters.reach.risk_models`): 0 Gaussian Φ(−z); 1 moment (Cantelli)
#: 1/(1 + z²); 2 unimodal (Vysochanskij–Petunin); the last two continued linearly below
#: z = 1/√3 by their tangent there (convex everywhere, still bounds).
_ZC = 1.0 / math.sqrt(3.0)
_CANTELLI_SLOPE = 3.0 * math.sqrt(3.0) / 8.0
_VP_SLOPE = math.sqrt(3.0) / 2.0


@njit(cache=True, nogil=True)
def _bound(z, model):
    """The distribution-free bound's formula for z ≥ 0: Cantelli (1), Vysochanskij–Petunin (2)."""
    u = 1.0 + z * z
    if model == 1:
        return 1.0 / u
    if z * z >= 5.0 / 3.0:
        return 4.0 / (9.0 * u)
    return 4.0 / (3.0 * u) - 1.0 / 3.0


@njit(cache=True, nogil=True)
def _tail(z, model):
    """T(z) of the risk model: the bound on a standardised row's violation probability that
    risks account (1 for z ≤ 0 for the distribution-free models)."""
    if model == 0:
        return 0.5 * math.erfc(z * _SQRT1_2)
    return _bound(z, model) if z > 0.0 else 1.0


@njit(cache=True, nogil=True)
def _tail_convex(z, model):
    """The solvers' convex surrogate of :func:`_tail` (≥ it; the tangent at 1/√3 continued
    linearly below it for the distribution-free models)."""
    if model == 0:
        return 0.5 * math.erfc(z * _SQRT1_2)
    if z >= _ZC:
        return _bound(z, model)
    if model == 1:
        return 0.75 - _CANTELLI_SLOPE * (z - _ZC)
    return 2.0 / 3.0 - _VP_SLOPE * (z - _ZC)


@njit(cache=True, nogil=True)
def _det_tight(A, c, sig, d, dm):
    """Whether every deterministic row holds with the solvers' margin dm_i: the candidates the
    step problems return keep the LPs' margin on σ = 0 rows (``dm`` =
    :data:`~safety_filters.reach.chance.DETERMINISTIC_MARGIN` · (1 + |r_i|), :class:`StepRows`) —
    a plan riding such a row at margin 0 is violated by the env's own arithmetic (measured on
    the obstacle env: 1e-10 to 2e-9), which a budget then counts as a failure to come."""
    L, n = A.shape
    for i in range(L):
        if sig[i] > 0.0:
            continue
        s = 0.0
        for j in range(n):
            s += A[i, j] * d[j]
        if s > c[i] - dm[i]:
            return False
    return True


@njit(cache=True, nogil=True)
def _tail_slope_curvature(z, model):
    """(−T'(z), max(T''(z), 0)) — for the Gaussian φ(z) and z φ(z) (0 for z ≤ 0: a convex model)."""
    if model == 0:
        ph = math.exp(-0.5 * z * z) * _INV_SQRT_2PI
        return ph, (z * ph if z > 0.0 else 0.0)
    if z >= _ZC:
        u = 1.0 + z * z
        k = 1.0 if model == 1 else (4.0 / 9.0 if z * z >= 5.0 / 3.0 else 4.0 / 3.0)
        return k * 2.0 * z / (u * u), k * (6.0 * z * z - 2.0) / (u * u * u)
    return (_CANTELLI_SLOPE if model == 1 else _VP_SLOPE), 0.0


@njit(cache=True, nogil=True)
def _matvec(A, d, out):
    """out = A d (plain loops: numba's np.dot costs seconds of compilation per call site)."""
    L, n = A.shape
    for i in range(L):
        s = 0.0
        for j in range(n):
            s += A[i, j] * d[j]
        out[i] = s
    return out


@njit(cache=True, nogil=True)
def _rank_update(A, w, H):
    """H += Σ_i w_i a_i a_iᵀ over the rows with w_i ≠ 0, on the lower triangle (k ≤ j) only:
    the one the Cholesky factor :func:`_factor` reads (the upper triangle is left as it was)."""
    L, n = A.shape
    for i in range(L):
        wi = w[i]
        if wi == 0.0:
            continue
        for j in range(n):
            aij = wi * A[i, j]
            for k in range(j + 1):
                H[j, k] += aij * A[i, k]


@njit(cache=True, nogil=True)
def _zscores(A, c, sig, d, z):
    """z_i = margin_i/σ_i for the random rows, the margin itself for the deterministic ones."""
    L = A.shape[0]
    Ad = _matvec(A, d, np.empty(L))
    for i in range(L):
        mg = c[i] - Ad[i]
        z[i] = mg / sig[i] if sig[i] > 0.0 else mg


@njit(cache=True, nogil=True)
def _tails(A, c, sig, tol, lo, hi, btol, d, z, model, convex=False, far=1e300):
    """R(d) (with ``convex`` the random rows on the solvers' surrogate :func:`_tail_convex`);
    fills z (:func:`_zscores`). ``far``: Gaussian rows with z ≥ far are not evaluated (a
    descent's working value, never a risk that is reported or verified)."""
    L, n = A.shape
    _zscores(A, c, sig, d, z)
    total = 0.0
    for i in range(L):
        if sig[i] > 0.0:
            if model == 0 and z[i] >= far:
                continue
            total += _tail_convex(z[i], model) if convex else _tail(z[i], model)
        elif z[i] < -tol[i]:
            total += 1.0
    for j in range(n):
        if d[j] < lo[j] - btol or d[j] > hi[j] + btol:
            total += 1.0
    return total


# Numba specialises a compiled function on literal arguments and on read-only arrays: the calls
# below pass np.int64 / np.bool_ values and writable arrays, so every kernel is compiled once
# (the first use in a fresh cache costs ~10 s, later processes load it from __pycache__).

#: Inside the interior-point iterations (never in a risk that is reported or verified), rows
#: whose standardised margin exceeds this contribute nothing: Φ(−8.5) ≈ 9.5e-18.
_FAR = 8.5


@njit(cache=True, nogil=True)
def _tails_fast(A, c, sig, d, z, model):
    """Σ Φ(−z_i) over the random rows with z_i ≤ :data:`_FAR` (the solver's working value of R;
    deterministic rows are not the solver's constraints: their z is set to +∞); fills z."""
    L = A.shape[0]
    _zscores(A, c, sig, d, z)
    total = 0.0
    for i in range(L):
        if sig[i] > 0.0:
            if model != 0 or z[i] < _FAR:  # (the distribution-free bounds are never negligible)
                total += _tail_convex(z[i], model)
        else:
            z[i] = 1e300
    return total


@njit(cache=True, nogil=True)
def _check_shapes(A, c, sig, tol, lo, hi, d):
    """Refuse inconsistent arrays (the kernels do not bounds-check their loops)."""
    L, n = A.shape
    if c.size != L or sig.size != L or tol.size != L:
        raise ValueError("exact: c, sigma and tol need one entry per row of A")
    if lo.size != n or hi.size != n or d.size != n:
        raise ValueError("exact: the box and the free part need one entry per column of A")


@njit(cache=True, nogil=True)
def risk(A, c, sig, tol, lo, hi, btol, d, model):
    """The exact Boole risk R(d) (module docstring)."""
    _check_shapes(A, c, sig, tol, lo, hi, d)
    z = np.empty(A.shape[0])
    return _tails(A, c, sig, tol, lo, hi, btol, d, z, model)


@njit(cache=True, nogil=True)
def offset(X, rhs, x, c):
    """c = r − X x (the rows' right-hand sides at the state x, :meth:`StepRows.offset
    <safety_filters.shields.step_rows.StepRows.offset>`), into c; the one formula of the offset,
    so every path of a step sees the same numbers."""
    L, n = X.shape
    if x.size != n or rhs.size != L or c.size != L:
        raise ValueError("exact: x needs one entry per column of X, rhs and c one per row")
    for i in range(L):
        s = 0.0
        for j in range(n):
            s += X[i, j] * x[j]
        c[i] = rhs[i] - s
    return c


@njit(cache=True, nogil=True)
def _unpack(P, D):
    """The step rows packed by :meth:`StepRows.packed
    <safety_filters.shields.step_rows.StepRows.packed>` (one buffer, few arguments: a compiled
    call's dispatch costs per argument): A (L, n), X (L, n_x), r, σ, tol, lo, hi."""
    L, n, nx = D[0], D[1], D[2]
    o = 0
    A = P[o:o + L * n].reshape((L, n))
    o += L * n
    X = P[o:o + L * nx].reshape((L, nx))
    o += L * nx
    rhs = P[o:o + L]
    sig = P[o + L:o + 2 * L]
    tol = P[o + 2 * L:o + 3 * L]
    o += 3 * L
    return A, X, rhs, sig, tol, P[o:o + n], P[o + n:o + 2 * n]


@njit(cache=True, nogil=True)
def offset_risk(P, D, x_raw, d, x, c):
    """The observe step in one call on packed rows (:func:`_unpack`; D = (L, n, n_x, m, risk
    model)): x ← x_raw as float64 (the shield's own copy), c ← r − X x, and R(d) at that offset
    — NaN when x_raw has a wrong size or a non-finite entry (the caller then raises)."""
    A, X, rhs, sig, tol, lo, hi = _unpack(P, D)
    n = X.shape[1]
    if x_raw.size != n or x.size != n:
        return np.nan
    for j in range(n):
        v = float(x_raw[j])
        if not math.isfinite(v):
            return np.nan
        x[j] = v
    _check_shapes(A, c, sig, tol, lo, hi, d)
    offset(X, rhs, x, c)
    z = np.empty(A.shape[0])
    return _tails(A, c, sig, tol, lo, hi, INPUT_TOL, d, z, D[4])


@njit(cache=True, nogil=True)
def accept(P, D, c, u_raw, d_fb, b, match_tol, out):
    """A step's candidates that need no solve, in one call on packed rows (:func:`_unpack`; the
    step path of :meth:`Shield.filter <safety_filters.shields.base.Shield.filter>`): the proposal
    clipped to the input box (the box of d's first m entries) into out[:m], and

    * −1: the proposal has a wrong size or a non-finite entry (the caller raises);
    * 3: the fallback's first input lies outside the box (an exhausted feedback plan: the
      caller's general path);
    * 0: the clipped proposal is the fallback's own first input (within ``match_tol``);
    * 1: the clipped proposal followed by the fallback's remainder has R ≤ b — that plan's free
      part in out[m:m+n], its risk in out[m+n];
    * 2: the same candidate with R > b (out filled likewise): a solve is needed.
    """
    A, X, rhs, sig, tol, lo, hi = _unpack(P, D)
    L, n = A.shape
    m = D[3]
    if u_raw.size != m or out.size != m + n + 1 or m > n:
        return -1
    _check_shapes(A, c, sig, tol, lo, hi, d_fb)
    gap = 0.0
    inside = True
    for j in range(m):
        v = float(u_raw[j])
        if not math.isfinite(v):
            return -1
        v = lo[j] if v < lo[j] else (hi[j] if v > hi[j] else v)
        out[j] = v
        f = d_fb[j]
        if not (lo[j] <= f <= hi[j]):
            inside = False
        gap = max(gap, abs(v - f))
    if not inside:
        return 3
    if gap <= match_tol:
        return 0
    d = out[m:m + n]
    for j in range(n):
        d[j] = out[j] if j < m else d_fb[j]
    z = np.empty(L)
    R = _tails(A, c, sig, tol, lo, hi, INPUT_TOL, d, z, D[4])
    out[m + n] = R
    return 1 if R <= b else 2


@njit(cache=True, nogil=True)
def risk_parts(A, c, sig, tol, d, model):
    """Per-row risks (exact tails; 0/1 for deterministic rows) — for tests and diagnostics."""
    L = A.shape[0]
    out = np.empty(L)
    _zscores(A, c, sig, d, out)
    for i in range(L):
        if sig[i] > 0.0:
            out[i] = _tail(out[i], model)
        else:
            out[i] = 1.0 if out[i] < -tol[i] else 0.0
    return out


@njit(cache=True, nogil=True)
def _grad_hess(A, sig, z, g, H, want_h, model, far=38.0):
    """g = ∇R = Σ φ(z_i)/σ_i a_i and H = ∇²R = Σ max(z_i, 0) φ(z_i)/σ_i² a_i a_iᵀ (random rows;
    z clamped at 0: a convex model; rows beyond ``far`` left out). H: its lower triangle only
    (every reader — :func:`_factor`, the diagonal — reads that one; the upper is not written)."""
    L, n = A.shape
    wg = np.zeros(L)
    wh = np.zeros(L)
    for i in range(L):
        if sig[i] <= 0.0:
            continue
        zi = z[i]
        if model == 0 and zi > far:  # φ(z) negligible (or underflows): the row contributes nothing
            continue
        ph, hh = _tail_slope_curvature(zi, model)
        wg[i] = ph / sig[i]
        wh[i] = hh / (sig[i] * sig[i])
    for j in range(n):
        g[j] = 0.0
    for i in range(L):
        wi = wg[i]
        if wi != 0.0:
            for j in range(n):
                g[j] += wi * A[i, j]
    if want_h:
        for j in range(n):
            for k in range(j + 1):
                H[j, k] = 0.0
        _rank_update(A, wh, H)


@njit(cache=True, nogil=True)
def _factor(K, free, nf, C, ridge):
    """Cholesky factor (lower, in C[:nf, :nf]) of K restricted to ``free`` plus a relative
    ridge; False when not numerically positive definite."""
    scale = 0.0
    for a in range(nf):
        scale = max(scale, abs(K[free[a], free[a]]))
    eps = ridge * max(scale, 1e-300)
    for a in range(nf):
        for b_ in range(a + 1):
            C[a, b_] = K[free[a], free[b_]]
        C[a, a] += eps
    for a in range(nf):
        s = C[a, a]
        for k in range(a):
            s -= C[a, k] * C[a, k]
        if not (s > 0.0):
            return False
        C[a, a] = math.sqrt(s)
        for b_ in range(a + 1, nf):
            t = K[free[b_], free[a]]
            for k in range(a):
                t -= C[b_, k] * C[a, k]
            C[b_, a] = t / C[a, a]
    return True


@njit(cache=True, nogil=True)
def _solve(C, nf, rhs, y):
    """y[:nf] = (C Cᵀ)⁻¹ rhs[:nf] (forward and back substitution)."""
    for a in range(nf):
        t = rhs[a]
        for k in range(a):
            t -= C[a, k] * y[k]
        y[a] = t / C[a, a]
    for a in range(nf - 1, -1, -1):
        t = y[a]
        for k in range(a + 1, nf):
            t -= C[k, a] * y[k]
        y[a] = t / C[a, a]


@njit(cache=True, nogil=True)
def _clip(x, lo, hi):
    for j in range(x.size):
        if x[j] < lo[j]:
            x[j] = lo[j]
        elif x[j] > hi[j]:
            x[j] = hi[j]


@njit(cache=True, nogil=True)
def _log_phi(z):
    """(log Φ(z), φ(z)/Φ(z)) without underflow (asymptotic series below z = −30)."""
    if z > -30.0:
        P = 0.5 * math.erfc(-z * _SQRT1_2)
        return math.log(P), math.exp(-0.5 * z * z) * _INV_SQRT_2PI / P
    z2 = z * z
    corr = 1.0 - 1.0 / z2 + 3.0 / (z2 * z2)
    return -0.5 * z2 - math.log(-z) - 0.5 * math.log(2.0 * math.pi) + math.log(corr), -z / corr


@njit(cache=True, nogil=True)
def _value(A, c, sig, tol, lo, hi, d, z, logsafe, model):
    """The descent's objective at d: R(d), or the log-safety Σ −log Φ(z_i) over the random rows
    (convex everywhere, ≥ R, nonvanishing gradient where rows are violated); fills z."""
    if not logsafe:  # (the distribution-free models on their convex surrogate; Gaussian rows
        # beyond _FAR standard deviations add < 1e-17 each and are not evaluated)
        return _tails(A, c, sig, tol, lo, hi, 0.0, d, z, model, model != 0, _FAR)
    _zscores(A, c, sig, d, z)
    total = 0.0
    for i in range(A.shape[0]):
        if sig[i] > 0.0 and z[i] < _FAR:  # (−log Φ(z) < 1e-17 beyond _FAR: not evaluated)
            lp, _ = _log_phi(z[i])
            total -= lp
    return total


@njit(cache=True, nogil=True)
def _grad_hess_log(A, sig, z, g, H):
    """Gradient and Hessian of Σ −log Φ(z_i): λ_i a_i/σ_i and λ_i(λ_i + z_i) a_i a_iᵀ/σ_i²."""
    L, n = A.shape
    for j in range(n):
        g[j] = 0.0
        for k in range(n):
            H[j, k] = 0.0
    for i in range(L):
        if sig[i] <= 0.0 or z[i] >= _FAR:  # (φ/Φ < 1e-16 beyond _FAR: nothing to the step)
            continue
        _, lam = _log_phi(z[i])
        gi = lam / sig[i]
        hw = lam * (lam + z[i]) / (sig[i] * sig[i])
        for j in range(n):
            g[j] += gi * A[i, j]
            aij = hw * A[i, j]
            if aij != 0.0:
                for k in range(j, n):
                    H[j, k] += aij * A[i, k]
    for j in range(n):
        for k in range(j + 1, n):
            H[k, j] = H[j, k]


@njit(cache=True, nogil=True)
def _descend(A, c, sig, tol, lo, hi, d, m, dhat, rho, maxit, z, zt, g, H, C, free, step, trial, rhs, y, logsafe,
             model, target=-1.0):
    """Projected Newton on V(d) + ½ρ Σ_{j≥m} (d_j − d̂_j)² over d[m:] in the box (d[:m] kept),
    in place, V = R or the log-safety (:func:`_value`); returns (V(d), iterations); stops as
    soon as V ≤ ``target`` (when given). Bounds the gradient pushes against within ε take a
    scaled gradient step (Bertsekas' two-metric projection), the others a Newton step; an
    Armijo search along the projection arc."""
    L, n = A.shape
    V = _value(A, c, sig, tol, lo, hi, d, z, logsafe, model)
    if V <= target:
        return V, 0
    obj = V
    for j in range(m, n):
        obj += 0.5 * rho * (d[j] - dhat[j]) ** 2
    it = 0
    while it < maxit:
        it += 1
        if logsafe:
            _grad_hess_log(A, sig, z, g, H)
        else:
            _grad_hess(A, sig, z, g, H, True, model, _FAR)
        for j in range(m, n):
            g[j] += rho * (d[j] - dhat[j])
            H[j, j] += rho
        wk = 0.0
        for j in range(m, n):
            wk = max(wk, abs(d[j] - min(max(d[j] - g[j], lo[j]), hi[j])))
        nf = 0
        for j in range(n):
            step[j] = 0.0
        for j in range(m, n):
            if not (lo[j] < hi[j]):
                continue
            span = hi[j] - lo[j]
            eps_j = min(1e-3 * (span if span < 1e300 else 1.0), wk)
            if (d[j] <= lo[j] + eps_j and g[j] > 0.0) or (d[j] >= hi[j] - eps_j and g[j] < 0.0):
                step[j] = -g[j] / max(H[j, j], 1e-300)
            else:
                free[nf] = j
                nf += 1
        if nf > 0:
            if not _factor(H, free, nf, C, 1e-13):
                break
            for a in range(nf):
                rhs[a] = -g[free[a]]
            _solve(C, nf, rhs, y)
            for a in range(nf):
                step[free[a]] = y[a]
        dec = 0.0  # the (two-metric) Newton decrement −gᵀΔ
        for j in range(m, n):
            dec -= g[j] * step[j]
        if dec <= 1e-12 * abs(obj) + 1e-18:
            break
        alpha = 1.0
        ok = False
        ot = obj
        Vt = V
        for _ in range(30):
            for j in range(n):
                trial[j] = d[j] + alpha * step[j]
            _clip(trial, lo, hi)
            Vt = _value(A, c, sig, tol, lo, hi, trial, zt, logsafe, model)
            ot = Vt
            for j in range(m, n):
                ot += 0.5 * rho * (trial[j] - dhat[j]) ** 2
            lin = 0.0
            for j in range(n):
                lin += g[j] * (trial[j] - d[j])
            if ot <= obj + 1e-4 * lin:
                ok = True
                break
            alpha *= 0.5
        if not ok:
            break
        rel = (obj - ot) / max(abs(obj), 1e-300)
        for j in range(n):
            d[j] = trial[j]
        for i in range(L):
            z[i] = zt[i]
        V, obj = Vt, ot
        if rel <= 1e-9 or V <= target:
            break
    return V, it


@njit(cache=True, nogil=True)
def _objective(q, rbar, eps, R, d):
    F = eps * R
    for j in range(d.size):
        F += 0.5 * q[j] * (d[j] - rbar[j]) ** 2
    return F


@njit(cache=True, nogil=True)
def project(A, c, sig, tol, lo, hi, m, w, r, b, d_fb, eps, rho, maxit, model, dm):
    r"""(status, d, R(d), iterations): the plan closest to the proposal r in its first input
    among plans with R ≤ b (module docstring), from the fallback's free part ``d_fb``.

    A primal-dual interior-point method (Mehrotra's predictor–corrector) on

        minimise ½ Σ_{j<m} w_j (d_j − r_j)² + ε R(d) + ½ ρ Σ_{j≥m} (d_j − d̂_j)²
        subject to R(d) + s = b·(1 − 1e-12), s ≥ 0,
                   a_iᵀ d ≤ c_i for the deterministic rows (σ_i = 0), ℓ ≤ d ≤ u,

    with the exact gradient and Hessian of R over the random rows (each Newton system is one
    n × n Cholesky factor: the Lagrangian's Hessian, the risk row's rank-one term
    λ/s ∇R∇Rᵀ, the deterministic rows' Σ λ_i/s_i a_i a_iᵀ and the box's diagonal). The start
    is the fallback moved 5 % of each bound's span into the box; the risk row and the
    deterministic rows may start infeasible (their slacks are variables). Steps: 0.995 of the
    longest keeping slacks and duals positive, halved while the risk row's residual would
    grow beyond its slack (R is nonlinear: a long step's linearisation can be far off).
    Stops when u_t moves less than 1e-5 of the box with the row met. Status: 0 converged,
    1 iteration limit, 3 a singular system. The result is moved to an admissible neighbour
    (:func:`_admissible`) and is a candidate: the shield verifies its exact risk."""
    L, n = A.shape
    _check_shapes(A, c, sig, tol, lo, hi, d_fb)
    if dm.size != A.shape[0]:
        raise ValueError("exact: dm needs one entry per row of A")
    if r.size < m or w.size < m or m > n:
        raise ValueError("exact: r and w need m <= n entries")
    bt = b * (1.0 - 1e-12) - 1e-15
    row = b < 1e299  # False: no risk row (min_risk's phase 2)
    q = np.empty(n)
    rbar = np.empty(n)
    for j in range(n):
        if j < m:
            q[j], rbar[j] = w[j], min(max(r[j], lo[j]), hi[j])
        else:
            q[j], rbar[j] = rho, d_fb[j]
    has_lo = np.empty(n, dtype=np.bool_)
    has_hi = np.empty(n, dtype=np.bool_)
    fixed = np.empty(n, dtype=np.bool_)
    d = d_fb.copy()
    _clip(d, lo, hi)
    nb = 0
    for j in range(n):
        fixed[j] = not (lo[j] < hi[j])
        has_lo[j] = (not fixed[j]) and lo[j] > -1e300
        has_hi[j] = (not fixed[j]) and hi[j] < 1e300
        span = hi[j] - lo[j] if (has_lo[j] and has_hi[j]) else 1.0
        if has_lo[j]:
            d[j] = max(d[j], lo[j] + 0.05 * span)
            nb += 1
        if has_hi[j]:
            d[j] = min(d[j], hi[j] - 0.05 * span)
            nb += 1
    # deterministic rows: linear constraints with slacks sd > 0 and duals ld > 0
    ndet = 0
    for i in range(L):
        if not (sig[i] > 0.0):
            ndet += 1
    det = np.empty(ndet, dtype=np.int64)
    k_ = 0
    for i in range(L):
        if not (sig[i] > 0.0):
            det[k_] = i
            k_ += 1
    Adet = np.empty((ndet, n))
    cdet = np.empty(ndet)  # right-hand sides tightened as the LPs' (DETERMINISTIC_MARGIN)
    for k in range(ndet):
        for j in range(n):
            Adet[k, j] = A[det[k], j]
        cdet[k] = c[det[k]] - dm[det[k]]
    sd, ld, rdet, dsd, dld = np.empty(ndet), np.empty(ndet), np.empty(ndet), np.empty(ndet), np.empty(ndet)
    z, zt = np.empty(L), np.empty(L)
    gR, gF, rhs, y = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    dd, trial, adv = np.empty(n), np.empty(n), np.empty(ndet)
    HR, M, C = np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
    wdet = np.empty(ndet)
    allidx = np.arange(n)
    zl, zu = np.zeros(n), np.zeros(n)
    R = _tails_fast(A, c, sig, d, z, model)
    s0 = max(bt - R, 1e-3 * b) if row else 1.0
    # scale the initial duals to the objective: a unit of risk costs about |∇F|/|∇R|
    _grad_hess(A, sig, z, gR, HR, True, model, _FAR)
    gfn, grn = 0.0, 0.0
    for j in range(n):
        gfn += (q[j] * (d[j] - rbar[j])) ** 2
        grn += gR[j] ** 2
    # initial duals on the objective's scale: a unit of risk costs about |∇F|/|∇R|, capped at
    # |∇F| × (the boxes' mean span) / b (where the start's rows are far, |∇R| ~ 1e-13 would
    # give a dual that takes the method many iterations to unlearn)
    spans, nsp = 0.0, 0
    for j in range(n):
        if has_lo[j] and has_hi[j]:
            spans += hi[j] - lo[j]
            nsp += 1
    span_mean = spans / nsp if nsp > 0 else 1.0
    lam0 = 0.0
    if row:
        lam0 = max(math.sqrt(gfn) / max(math.sqrt(grn), 1e-300), 1e-8)
        lam0 = min(lam0, max(math.sqrt(gfn) * span_mean / max(b, 1e-300), 1e-8))
    zscale = max(math.sqrt(gfn), 1e-8)
    for j in range(n):
        if has_lo[j]:
            zl[j] = zscale
        if has_hi[j]:
            zu[j] = zscale
    Ad = _matvec(Adet, d, np.empty(ndet))
    for k in range(ndet):
        mg = cdet[k] - Ad[k]
        sd[k] = max(mg, 1e-6 * (1.0 + abs(c[det[k]])))
        ld[k] = zscale
    ncomp = max(nb + ndet + (1 if row else 0), 1)
    status = 1
    it = 0
    for it in range(maxit):
        if it > 0:
            _grad_hess(A, sig, z, gR, HR, True, model, _FAR)
        # residuals: the risk row's, the deterministic rows' (a·d − c + s), complementarity
        rp = R - bt + s0 if row else 0.0
        mu_avg = lam0 * s0 if row else 0.0
        for j in range(n):
            gF[j] = q[j] * (d[j] - rbar[j]) + eps * gR[j]
            if has_lo[j]:
                mu_avg += zl[j] * (d[j] - lo[j])
            if has_hi[j]:
                mu_avg += zu[j] * (hi[j] - d[j])
        if ndet > 0:
            _matvec(Adet, d, Ad)
        for k in range(ndet):
            rdet[k] = Ad[k] - cdet[k] + sd[k]
            mu_avg += ld[k] * sd[k]
        mu_avg /= ncomp
        # M = ∇²F + λ0 ∇²R + (λ0/s0) ∇R∇Rᵀ + Σ (λ_i/s_i) a_i a_iᵀ + diag(zl/sl + zu/su), its
        # lower triangle (all that _factor reads; HR and _rank_update fill only that one)
        for j in range(n):
            for k in range(j + 1):
                M[j, k] = (eps + lam0) * HR[j, k] + ((lam0 / s0) * gR[j] * gR[k] if row else 0.0)
            M[j, j] += q[j]
            if has_lo[j]:
                M[j, j] += zl[j] / (d[j] - lo[j])
            if has_hi[j]:
                M[j, j] += zu[j] / (hi[j] - d[j])
        if ndet > 0:
            for k in range(ndet):
                wdet[k] = ld[k] / sd[k]
            _rank_update(Adet, wdet, M)
        for j in range(n):
            if fixed[j]:
                for k in range(n):
                    M[j, k] = 0.0
                    M[k, j] = 0.0
                M[j, j] = 1.0
        if not _factor(M, allidx, n, C, 1e-14):
            status = 3
            break
        # predictor (τ = 0) and corrector (Mehrotra):
        # M Δd = −∇F + τ(1/sl − 1/su) − ∇R (τ + λ0 rp)/s0 − Σ a_i (τ + λ_i r_i)/s_i
        tau = 0.0
        ap, ad = 1.0, 1.0
        ds0, dlam0 = 0.0, 0.0
        for phase in range(2):
            for j in range(n):
                v = -gF[j]
                if row:
                    v -= gR[j] * (tau + lam0 * rp) / s0
                if has_lo[j]:
                    v += tau / (d[j] - lo[j])
                if has_hi[j]:
                    v -= tau / (hi[j] - d[j])
                rhs[j] = v
            for k in range(ndet):
                f_k = (tau + ld[k] * rdet[k]) / sd[k]
                for j in range(n):
                    rhs[j] -= Adet[k, j] * f_k
            for j in range(n):
                if fixed[j]:
                    rhs[j] = 0.0
            _solve(C, n, rhs, dd)
            # slack and dual steps, and the largest step keeping them positive
            gdd = 0.0
            for j in range(n):
                gdd += gR[j] * dd[j]
            ds0 = -rp - gdd if row else 0.0
            dlam0 = (tau - lam0 * s0 - lam0 * ds0) / s0 if row else 0.0
            ap, ad = 1.0, 1.0
            if ds0 < 0.0:
                ap = min(ap, -s0 / ds0)
            if dlam0 < 0.0:
                ad = min(ad, -lam0 / dlam0)
            if ndet > 0:
                _matvec(Adet, dd, adv)
            for k in range(ndet):
                dsd[k] = -rdet[k] - adv[k]
                dld[k] = (tau - ld[k] * sd[k] - ld[k] * dsd[k]) / sd[k]
                if dsd[k] < 0.0:
                    ap = min(ap, -sd[k] / dsd[k])
                if dld[k] < 0.0:
                    ad = min(ad, -ld[k] / dld[k])
            for j in range(n):
                if has_lo[j]:
                    sl = d[j] - lo[j]
                    if dd[j] < 0.0:
                        ap = min(ap, -sl / dd[j])
                    dzl = (tau - zl[j] * sl - zl[j] * dd[j]) / sl
                    if dzl < 0.0:
                        ad = min(ad, -zl[j] / dzl)
                if has_hi[j]:
                    su = hi[j] - d[j]
                    if dd[j] > 0.0:
                        ap = min(ap, su / dd[j])
                    dzu = (tau - zu[j] * su + zu[j] * dd[j]) / su
                    if dzu < 0.0:
                        ad = min(ad, -zu[j] / dzu)
            if phase == 0:
                # Mehrotra's centring: τ = σ μ with σ = (μ_aff / μ)³
                mu_aff = (lam0 + ad * dlam0) * (s0 + ap * ds0) if row else 0.0
                for k in range(ndet):
                    mu_aff += (ld[k] + ad * dld[k]) * (sd[k] + ap * dsd[k])
                for j in range(n):
                    if has_lo[j]:
                        sl = d[j] - lo[j]
                        dzl = (0.0 - zl[j] * sl - zl[j] * dd[j]) / sl
                        mu_aff += (zl[j] + ad * dzl) * (sl + ap * dd[j])
                    if has_hi[j]:
                        su = hi[j] - d[j]
                        dzu = (0.0 - zu[j] * su + zu[j] * dd[j]) / su
                        mu_aff += (zu[j] + ad * dzu) * (su - ap * dd[j])
                mu_aff /= ncomp
                sigma = min(max((mu_aff / max(mu_avg, 1e-300)) ** 3, 1e-4), 0.9)
                tau = sigma * mu_avg
                if row and rp > 0.0:
                    # while the risk row is violated its slack must not collapse before the
                    # row is met (a step blocked by s0 → 0 against a bound stalls the method)
                    tau = max(tau, 0.1 * lam0 * rp)
        ap = min(0.995 * ap, 1.0)
        ad = min(0.995 * ad, 1.0)
        Rt = R
        F0 = _objective(q, rbar, eps, R, d)
        for _ls in range(20):
            for j in range(n):
                trial[j] = d[j] + ap * dd[j]
            Rt = _tails_fast(A, c, sig, trial, zt, model)
            if row:
                rpt = Rt - bt + (s0 + ap * ds0)
                if abs(rpt) <= max(abs(rp), 1e-3 * b) + (s0 + ap * ds0) or ap < 1e-8:
                    break
            elif _objective(q, rbar, eps, Rt, trial) <= F0 + 1e-12 * abs(F0) or ap < 1e-8:
                break
            ap *= 0.5
        for j in range(n):
            if has_lo[j]:
                sl = d[j] - lo[j]
                zl[j] += ad * (tau - zl[j] * sl - zl[j] * dd[j]) / sl
            if has_hi[j]:
                su = hi[j] - d[j]
                zu[j] += ad * (tau - zu[j] * su + zu[j] * dd[j]) / su
        for k in range(ndet):
            sd[k] = max(sd[k] + ap * dsd[k], 1e-300)
            ld[k] += ad * dld[k]
        if row:
            lam0 += ad * dlam0
            s0 = max(s0 + ap * ds0, 1e-300)
        du = 0.0  # the first input's move (every entry's when there is no distance: m = 0)
        for j in range(n):
            step_j = trial[j] - d[j]
            d[j] = trial[j]
            # keep a representable distance to the bounds (round-off would reach them)
            span = hi[j] - lo[j] if (has_lo[j] and has_hi[j]) else 1.0
            if has_lo[j] and d[j] - lo[j] < 1e-15 * span:
                d[j] = lo[j] + 1e-15 * span
            if has_hi[j] and hi[j] - d[j] < 1e-15 * span:
                d[j] = hi[j] - 1e-15 * span
            if j < m or m == 0:
                du = max(du, abs(step_j) / span)
        for i in range(L):
            z[i] = zt[i]
        R = Rt
        if du <= 1e-5 and (not row or R <= bt + 1e-5 * b) and it >= 1:
            status = 0
            break
    _admissible(A, c, sig, tol, lo, hi, m, r, bt, b, d, d_fb, z, zt, trial, model, dm)
    return status, d, _tails(A, c, sig, tol, lo, hi, 0.0, d, z, model), it + 1


@njit(cache=True, nogil=True)
def project_window(A, cw, sig, tol, lo, hi, m, w, r, b, d_start, eps, rho, maxit, model, dm, gain, pos, screen):
    """:func:`project` on a window of the free part (:meth:`StepRows.project
    <safety_filters.shields.step_rows.StepRows.project>`): A (L, k) the window's columns, cw the
    offset with the kept entries d_start[k:] moved to the right-hand side; the rows that cannot
    matter over the window's box left out first — deterministic rows whose worst margin
    ``cw − gain`` stays above their dm, random rows whose worst margin stays above ``screen``
    standard deviations (Gaussian model only; the distribution-free bounds never vanish). Returns
    :func:`project`'s (status, d, R, iterations) with d the whole free part (d_start[k:] kept)
    and R the window problem's risk. The same arrays as the screening in numpy, in one call."""
    L, k = A.shape
    n = d_start.size
    if cw.size != L or gain.size != L or pos.size != L or dm.size != L or k > n:
        raise ValueError("exact: cw, gain, pos and dm need one entry per row of A, d_start at least k")
    keep = np.empty(L, dtype=np.bool_)
    nk = 0
    for i in range(L):
        worst = cw[i] - gain[i]
        if pos[i]:
            keep[i] = worst < screen * sig[i] or model != 0
        else:
            keep[i] = worst < dm[i]
        if keep[i]:
            nk += 1
    d0 = d_start[:k].copy()
    if nk == L:
        status, dw, R, it = project(A, cw, sig, tol, lo, hi, m, w, r, b, d0, eps, rho, maxit, model, dm)
    else:
        A2, c2, s2, t2, m2 = np.empty((nk, k)), np.empty(nk), np.empty(nk), np.empty(nk), np.empty(nk)
        a = 0
        for i in range(L):
            if keep[i]:
                for j in range(k):
                    A2[a, j] = A[i, j]
                c2[a], s2[a], t2[a], m2[a] = cw[i], sig[i], tol[i], dm[i]
                a += 1
        status, dw, R, it = project(A2, c2, s2, t2, lo, hi, m, w, r, b, d0, eps, rho, maxit, model, m2)
    d = np.empty(n)
    for j in range(n):
        d[j] = dw[j] if j < k else d_start[j]
    return status, d, R, it


@njit(cache=True, nogil=True)
def avoidance_rows(pr, means, covs, Sr, normals, sep, n_new, mg, sg):
    """The linearised avoidance rows of the obstacle shield
    (:meth:`ObstacleShield._best_normals <safety_filters.shields.obstacles.ObstacleShield._best_normals>`)
    about two sets of normals, with numpy's elementwise arithmetic in one call: for the robot's
    mean positions pr (K, 2) and position covariances Sr (K, 2, 2), the obstacles' means (K, J, 2)
    and covariances (K, J, 2, 2) and separations sep (J,), n_new ← the unit vectors from each
    obstacle's mean to the robot's ((1, 0) where they meet), and for q = 0 (``normals``) and
    q = 1 (n_new) mg[q] ← nᵀ(p_r − μ_j) − sep_j, sg[q] ← √(max(nᵀ(Σ_j + Σ_r) n, 0))."""
    K, J = means.shape[0], means.shape[1]
    for k in range(K):
        for j in range(J):
            dx = pr[k, 0] - means[k, j, 0]
            dy = pr[k, 1] - means[k, j, 1]
            nrm = math.sqrt(dx * dx + dy * dy)
            if nrm > 1e-12:
                n_new[k, j, 0], n_new[k, j, 1] = dx / nrm, dy / nrm
            else:
                n_new[k, j, 0], n_new[k, j, 1] = 1.0, 0.0
            s00 = covs[k, j, 0, 0] + Sr[k, 0, 0]
            s01 = covs[k, j, 0, 1] + Sr[k, 0, 1]
            s11 = covs[k, j, 1, 1] + Sr[k, 1, 1]
            for q in range(2):
                if q == 0:
                    n0, n1 = normals[k, j, 0], normals[k, j, 1]
                else:
                    n0, n1 = n_new[k, j, 0], n_new[k, j, 1]
                mg[q, k, j] = n0 * dx + n1 * dy - sep[j]
                v = n0 * n0 * s00 + 2.0 * n0 * n1 * s01 + n1 * n1 * s11
                sg[q, k, j] = math.sqrt(v if (v >= 0.0 or v != v) else 0.0)  # (np.maximum(v, 0): NaN kept)


@njit(cache=True, nogil=True)
def avoidance_arrays(normals, H, Abar, EmuW, means, covs, Sr, sep, A, X, r, sig):
    """The obstacle shield's linearised avoidance rows as step rows
    (:meth:`ObstacleShield._avoidance_arrays <safety_filters.shields.obstacles.ObstacleShield._avoidance_arrays>`),
    row i = k J + j for the normal n = normals[k, j] of obstacle j at time k:
    A[i] ← −nᵀ H_pos(k), X[i] ← −nᵀ Ā_pos(k), r[i] ← −sep_j − nᵀ μ_j(k) + nᵀ (E μ_W)_pos(k),
    sig[i] ← √(max(nᵀ (Σ_j(k) + Σ_r(k)) n, 0)) — H (K, n, mK), Abar (K, n, n) and EmuW (K, n) the
    lifted matrices per time (the position is the state's first two entries); numpy's einsum
    arithmetic (the same sums in the same order: bit for bit), in one call."""
    K, J = normals.shape[0], normals.shape[1]
    nc, n = H.shape[2], Abar.shape[2]
    for k in range(K):
        for j in range(J):
            i = k * J + j
            n0, n1 = normals[k, j, 0], normals[k, j, 1]
            for c in range(nc):
                A[i, c] = -(n0 * H[k, 0, c] + n1 * H[k, 1, c])
            for c in range(n):
                X[i, c] = -(n0 * Abar[k, 0, c] + n1 * Abar[k, 1, c])
            r[i] = (-sep[j] - (n0 * means[k, j, 0] + n1 * means[k, j, 1])) + (n0 * EmuW[k, 0] + n1 * EmuW[k, 1])
            s00, s01 = covs[k, j, 0, 0] + Sr[k, 0, 0], covs[k, j, 0, 1] + Sr[k, 0, 1]
            s10, s11 = covs[k, j, 1, 0] + Sr[k, 1, 0], covs[k, j, 1, 1] + Sr[k, 1, 1]
            v = n0 * s00 * n0 + n0 * s01 * n1 + n1 * s10 * n0 + n1 * s11 * n1
            sig[i] = math.sqrt(v if (v >= 0.0 or v != v) else 0.0)  # (np.maximum(v, 0): NaN kept)


@njit(cache=True, nogil=True)
def _admissible(A, c, sig, tol, lo, hi, m, r, bt, b, d, d_fb, z, zt, trial, model, dm):
    """The interior point's admissible neighbour (in place in d, also returned): u_t snapped to
    r when that keeps R ≤ bt (the proposal accepted exactly); otherwise, when R(d) > b, the
    point of the segment toward the fallback (R(d_fb) ≤ b; R convex along it) where R = b
    (regula falsi, from the feasible side)."""
    n = d.size
    # snap the first input onto r when it is near (the barrier and the risk tie-break keep the
    # interior point a little off r; the snapped plan is kept only when its risk fits)
    close = True
    for j in range(m):
        span = hi[j] - lo[j] if (lo[j] > -1e300 and hi[j] < 1e300) else 1.0
        if abs(d[j] - min(max(r[j], lo[j]), hi[j])) > 1e-2 * span:
            close = False
    if close:
        for j in range(n):
            trial[j] = d[j]
        for j in range(m):
            trial[j] = min(max(r[j], lo[j]), hi[j])
        for j in range(m, n):  # entries the barrier holds just off a bound start on it
            if lo[j] > -1e300 and hi[j] < 1e300:
                span = hi[j] - lo[j]
                if trial[j] - lo[j] < 1e-3 * span:
                    trial[j] = lo[j]
                elif hi[j] - trial[j] < 1e-3 * span:
                    trial[j] = hi[j]
        if n > m:
            # a few Newton steps on the remainder with u_t = r: the least risk among the plans
            # that accept r (the squared distance has no kink at r, so the interior point
            # trades a little distance for risk; with the remainder re-optimised r may fit)
            L = A.shape[0]
            g, step, rhs, y, tr2 = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
            H, C = np.empty((n, n)), np.empty((n, n))
            free = np.empty(n, dtype=np.int64)
            z2 = np.empty(L)
            _descend(A, c, sig, tol, lo, hi, trial, m, trial, 0.0, np.int64(12), zt, z2, g, H, C, free, step, tr2, rhs,
                     y, np.bool_(False), model, -1.0)
        Rs = _tails(A, c, sig, tol, lo, hi, 0.0, trial, zt, model)
        if Rs <= bt and _det_tight(A, c, sig, trial, dm):
            for j in range(n):
                d[j] = trial[j]
            return d
    R = _tails(A, c, sig, tol, lo, hi, 0.0, d, z, model)
    if R <= b and _det_tight(A, c, sig, d, dm):
        return d
    if not (b < 1e299):
        return d  # no risk row (min_risk's phase 2): no budget to pull back into; the caller compares
    L = A.shape[0]
    if n > m:
        # a slightly inadmissible interior point: first the remainder alone (u_t kept, so the
        # distance does not change) — a few Newton steps on R over it
        for j in range(n):
            trial[j] = d[j]
        g2, st2, rh2, y2, tr2 = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        H2, C2 = np.empty((n, n)), np.empty((n, n))
        fr2 = np.empty(n, dtype=np.int64)
        z3 = np.empty(L)
        _descend(A, c, sig, tol, lo, hi, trial, m, trial, 0.0, np.int64(4), zt, z3, g2, H2, C2, fr2, st2, tr2, rh2, y2,
                 np.bool_(False), model, -1.0)
        if _tails(A, c, sig, tol, lo, hi, 0.0, trial, zt, model) <= b and _det_tight(A, c, sig, trial, dm):
            for j in range(n):
                d[j] = trial[j]
            return d
    # then a short step down the risk's gradient (the linear model's step, 1 % beyond,
    # doubled up to 4 times)
    g = np.empty(n)
    Hd = np.empty((n, n))
    _grad_hess(A, sig, z, g, Hd, False, model)
    gg = 0.0
    for j in range(n):
        gg += g[j] * g[j]
    if gg > 0.0 and R > bt:
        s_ = 1.01 * (R - bt) / gg
        for _k in range(5):
            for j in range(n):
                trial[j] = d[j] - s_ * g[j]
            _clip(trial, lo, hi)
            if _tails(A, c, sig, tol, lo, hi, 0.0, trial, zt, model) <= b and _det_tight(A, c, sig, trial, dm):
                for j in range(n):
                    d[j] = trial[j]
                return d
            s_ *= 2.0
    fb = d_fb.copy()
    _clip(fb, lo, hi)
    # θ: share of the fallback; f(1) ≤ 0
    t_in, f_in = 1.0, _tails(A, c, sig, tol, lo, hi, 0.0, fb, zt, model) - b
    if f_in > 0.0:
        return d  # the fallback itself is not admissible: nothing to pull back to
    # the deterministic rows are linear along the segment: the least θ that keeps each dm_i
    # inside (or as far inside as the fallback itself is)
    th0 = 0.0
    for i in range(A.shape[0]):
        if sig[i] > 0.0:
            continue
        ad, af = 0.0, 0.0
        for j in range(n):
            ad += A[i, j] * d[j]
            af += A[i, j] * fb[j]
        md, mf = c[i] - ad, c[i] - af
        need = min(dm[i], mf)
        if md < need:
            th0 = max(th0, (need - md) / (mf - md))
    if th0 > 0.0:
        th0 = min(th0 * (1.0 + 1e-12) + 1e-15, 1.0)
        for j in range(n):
            trial[j] = (1.0 - th0) * d[j] + th0 * fb[j]
        R = _tails(A, c, sig, tol, lo, hi, 0.0, trial, zt, model)
        if R <= b:
            for j in range(n):
                d[j] = trial[j]
            return d
    t_out, f_out = th0, R - b  # f(θ0) > 0: the segment's infeasible end
    side = 0
    for _k in range(30):
        th = (t_out * f_in - t_in * f_out) / (f_in - f_out)
        th = min(max(th, t_out + 1e-3 * (t_in - t_out)), t_in - 1e-3 * (t_in - t_out))
        for j in range(n):
            trial[j] = (1.0 - th) * d[j] + th * fb[j]
        ft = _tails(A, c, sig, tol, lo, hi, 0.0, trial, zt, model) - b
        if ft <= 0.0:
            t_in, f_in = th, ft
            if side == -1:
                f_out *= 0.5
            side = -1
            if f_in > -1e-9 * (b + 1e-300) or t_in - t_out < 1e-12:
                break
        else:
            t_out, f_out = th, ft
            if side == 1:
                f_in *= 0.5
            side = 1
    for j in range(n):
        d[j] = (1.0 - t_in) * d[j] + t_in * fb[j]
    return d


@njit(cache=True, nogil=True)
def min_risk(A, c, sig, tol, lo, hi, d0, n_fixed, rho, maxit, model, dm):
    """(d, R(d), iterations): the least exact risk over the box with the first ``n_fixed``
    entries kept at d0's (n_fixed = 0: the max-safety plan of a reset; n_fixed = m: the best
    remainder of a first input). Two phases from d0: projected Newton on the log-safety
    Σ −log Φ(z_i) (convex everywhere, so rows that are violated still pull — a start far from
    any safe plan is fine), then the interior-point method of :func:`project` on R itself
    (no risk row, no distance: objective R + ½ρ‖d − d_1‖²) from that point, where R is convex."""
    L, n = A.shape
    _check_shapes(A, c, sig, tol, lo, hi, d0)
    if dm.size != A.shape[0]:
        raise ValueError("exact: dm needs one entry per row of A")
    lo2, hi2 = lo.copy(), hi.copy()
    d = d0.copy()
    _clip(d, lo, hi)
    for j in range(min(n_fixed, n)):
        lo2[j] = hi2[j] = d[j]
    z, zt = np.empty(L), np.empty(L)
    g, step, trial, rhs, y = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    H, C = np.empty((n, n)), np.empty((n, n))
    free = np.empty(n, dtype=np.int64)
    _, it1 = _descend(A, c, sig, tol, lo2, hi2, d, np.int64(0), d, 0.0, np.int64(15), z, zt, g, H, C, free, step, trial,
                      rhs, y, np.bool_(model == 0), model, -1.0)
    empty = np.empty(0)
    _, d2, R2, it2 = project(A, c, sig, tol, lo2, hi2, np.int64(0), empty, empty, 1e300, d, 1.0, rho, maxit, model, dm)
    R1 = _tails(A, c, sig, tol, lo, hi, 0.0, d, z, model)
    if R2 <= R1 or not _det_tight(A, c, sig, d, dm):
        return d2, R2, it1 + it2
    return d, R1, it1 + it2


@njit(cache=True, nogil=True)
def step(A, c, sig, tol, lo, hi, btol, m, w, u, d_fb, b, eps, rho, maxit, solve, model, dm, known=-1.0):
    """One shield step's candidates in one call, cheapest first (the risks are :func:`risk`'s):

    1. the proposal u followed by the fallback's remainder — (1, d, R(d)) when R(d) ≤ b;
    2. when ``solve``: the projection (:func:`project`) — (2, d, R(d)) when R(d) ≤ b (the
       proposal accepted if d[:m] = u, else projected), (3, d, R(d)) when its candidate is
       still above b (the caller searches the segment toward it);
    3. (0, direct candidate, its risk) when nothing was solved.
    """
    L, n = A.shape
    _check_shapes(A, c, sig, tol, lo, hi, d_fb)
    if dm.size != A.shape[0]:
        raise ValueError("exact: dm needs one entry per row of A")
    if u.size != m or w.size != m or m > n:
        raise ValueError("exact: u and w need m <= n entries")
    d = d_fb.copy()
    for j in range(m):
        d[j] = u[j]
    z = np.empty(L)
    # (known ≥ 0: the caller's R(d) of this same candidate — StepRows.accept's — not evaluated again)
    R = known if known >= 0.0 else _tails(A, c, sig, tol, lo, hi, btol, d, z, model)
    if R <= b:
        return 1, d, R, 0
    if not solve:
        return 0, d, R, 0
    dfb = d_fb.copy()  # writable: one specialisation of the solver for every caller
    status, d2, _, it = project(A, c, sig, tol, lo, hi, m, w, u, b, dfb, eps, rho, maxit, model, dm)
    R2 = _tails(A, c, sig, tol, lo, hi, btol, d2, z, model)
    return (2 if R2 <= b else 3), d2, R2, it


@njit(cache=True, nogil=True)
def _keep_bound(A, c, sig, tol, lo, hi, Q, u, m, d, z, model):
    """:meth:`StepRows.least_risk_bound <safety_filters.shields.step_rows.StepRows.least_risk_bound>`
    on packed rows: R at the offset c + shift with d = (u, v) written into ``d`` (Q = (dm, shift,
    v), :func:`decide`'s) — each row at its largest margin over the box of d's entries after
    the first m, a lower bound of the least risk of the plans that start with u."""
    L, n = A.shape
    c2 = np.empty(L)
    for i in range(L):
        c2[i] = c[i] + Q[L + i]
    for j in range(n):
        d[j] = u[j] if j < m else Q[2 * L + j - m]
    return _tails(A, c2, sig, tol, lo, hi, INPUT_TOL, d, z, model)


@njit(cache=True, nogil=True)
def decide(P, D, Q, c, cand, d_fb, b, fb_risk, keep, w, eps, rho, maxit, match_tol, ex):
    """The rest of a step-path decision of :meth:`Shield.filter
    <safety_filters.shields.base.Shield.filter>` after :func:`accept`'s code 2, in one call on
    packed rows whose window is the whole free part (exact solver, weighted L2, no
    refinement): the same solves and choices, in the same order and with the same numbers, as
    the keep-slack bound (:func:`_keep_bound`; ``keep``: a ``"keep-slack"`` override,
    R_t(φ_t) = ``fb_risk`` in (MIN_BUDGET, b)) and, where it exceeds b, :func:`step` with the
    budget R_t(φ_t) — else :func:`step` within b, the keep-slack solve after a projection, and the
    keep-slack choice (the fallback where the solve's input is farther from the proposal than
    the fallback's own). ``cand``: accept's output (the clipped proposal u, the direct
    candidate, its risk > b); Q = (dm, shift, v): the deterministic rows' margins, each row's
    largest −a_iᵀ d_rest + a_iᵀ v over the box of d's entries after the first m, and v, a point
    of that box (:meth:`StepRows._rest <safety_filters.shields.step_rows.StepRows._rest>`).
    Returns (code, d, R, intervened), the executed input in ``ex``:

    * 5: d accepted with a re-optimised remainder (its first input u), R = R(d);
    * 6: d projected, R = R(d);
    * 7: the fallback kept (the keep-slack solve's input was farther), R = ``fb_risk`` (d a
      placeholder: the plan is the fallback);
    * 9: a segment search or an unsolvable budget: the caller's general path (d, R
      placeholders, ``ex`` not set).

    ``intervened``: the executed input differs from u by more than ``match_tol`` (as the caller
    measures it).
    """
    A, X, rhs, sig, tol, lo, hi = _unpack(P, D)
    L, n = A.shape
    m = D[3]
    model = D[4]
    _check_shapes(A, c, sig, tol, lo, hi, d_fb)
    if Q.size != 2 * L + n - m or w.size != m or cand.size != m + n + 1 or ex.size != m:
        raise ValueError("exact: Q needs 2 L + n − m entries, w and ex m, cand m + n + 1")
    u = cand[:m].copy()
    dm = Q[:L]
    z = np.empty(L)
    # the keep-slack bound: where it proves that no plan starting with u fits b, the override
    # needs only the keep-slack solve
    proved = keep and _keep_bound(A, c, sig, tol, lo, hi, Q, u, m, np.empty(n), z, model) > b
    if not proved:
        # the projection within b (step's; the direct candidate's risk is above b)
        if not (b > MIN_BUDGET):  # (nothing to project: the caller's LP path)
            return 9, u, fb_risk, False
        _, d, _, _ = project(A, c, sig, tol, lo, hi, m, w, u, b, d_fb.copy(), eps, rho, maxit, model, dm)
        R = _tails(A, c, sig, tol, lo, hi, INPUT_TOL, d, z, model)
        if not (R <= b):  # (a NaN risk fails too, as in step)
            return 9, d, R, False  # the segment toward d: the caller's
        if _gap(d, u, m) <= match_tol:
            return 5, d, R, _executed(d, u, lo, hi, m, match_tol, ex, True)
        if not keep:
            return 6, d, R, _executed(d, u, lo, hi, m, match_tol, ex, True)
    # an override: the keep-slack solve, with the budget R_t(φ_t)
    _, d, _, _ = project(A, c, sig, tol, lo, hi, m, w, u, fb_risk, d_fb.copy(), eps, rho, maxit, model, dm)
    R = _tails(A, c, sig, tol, lo, hi, INPUT_TOL, d, z, model)
    if not (R <= fb_risk):  # still above it: the segment toward d, the caller's
        return 9, d, R, False
    # the keep-slack choice: the fallback where the solve's (clipped) input is farther
    dist, dist_fb = 0.0, 0.0
    for j in range(m):
        v = d[j]
        v = lo[j] if v < lo[j] else (hi[j] if v > hi[j] else v)
        dist += w[j] * (v - u[j]) ** 2
        dist_fb += w[j] * (d_fb[j] - u[j]) ** 2
    if dist > dist_fb:
        return 7, u, fb_risk, _executed(d_fb, u, lo, hi, m, match_tol, ex, False)
    return (5 if _gap(d, u, m) <= match_tol else 6), d, R, _executed(d, u, lo, hi, m, match_tol, ex, True)


@njit(cache=True, nogil=True)
def _gap(d, u, m):
    """max_j |d_j − u_j| over the first m entries."""
    gap = 0.0
    for j in range(m):
        gap = max(gap, abs(d[j] - u[j]))
    return gap


@njit(cache=True, nogil=True)
def _executed(d, u, lo, hi, m, match_tol, ex, clip):
    """:func:`decide`'s executed input — d's first m entries, clipped to the box when ``clip``
    (a solved plan; the fallback's own input is in the box) — into ex; returns whether it
    differs from the clipped proposal u by more than ``match_tol``."""
    gap = 0.0
    for j in range(m):
        v = d[j]
        if clip:
            v = lo[j] if v < lo[j] else (hi[j] if v > hi[j] else v)
        ex[j] = v
        gap = max(gap, abs(v - u[j]))
    return gap > match_tol
