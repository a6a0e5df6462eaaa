r"""Gaussian probabilities of polytopes by Genz's method for linear constraints.

This module computes

.. math::

    p = \mathbb{P}\{G X \le h\}, \qquad X \sim \mathcal{N}(\mu, \Sigma),

for a polytope :math:`\{x : G x \le h\}` with :math:`L` facets in :math:`\mathbb{R}^d` and a
positive *semi*-definite covariance :math:`\Sigma` (singular covariances, more facets than
dimensions and deterministic components are all allowed).  It is a vectorised,
batched re-implementation of the method of Alan Genz's MATLAB routine ``qscmvnv``
("quasi-Monte Carlo for singular constrained MVN", A. Genz 2004/2014; see also A. Genz and
F. Bretz, *Computation of Multivariate Normal and t Probabilities*, Springer LNS 195, 2009,
§2.3 and §4.1.3), which SReachTools calls in ``RandomVector.getProbPolyhedron``.

Method
------
1. **Rank-r factor.**  :math:`\Sigma` is scaled to a correlation matrix
   :math:`R = D^{-1}\Sigma D^{-1}`, :math:`D = \operatorname{diag}(\Sigma)^{1/2}` (components with zero
   variance are deterministic), and :math:`R = V \Lambda V^\top` is computed with
   ``numpy.linalg.eigh`` (:func:`sreach_gym.models.validation.psd_factor`, the factorisation
   every model class uses).  Eigenvalues :math:`\lambda_i \le 10^{-10}` of :math:`R` (unit
   diagonal: relative to each coordinate's own variance, never to the largest eigenvalue of
   :math:`\Sigma`) are taken as zero (Genz's singularity tolerance), which gives
   :math:`X = \mu + C Z` with :math:`C = D V_+ \Lambda_+^{1/2}` (:math:`d\times r`) and
   :math:`Z \sim \mathcal{N}(0, I_r)`.
   Hence :math:`G X \le h \iff A Z \le b` with :math:`A = G C` and :math:`b = h - G\mu`.
2. **Deterministic constraints.**  A row with :math:`\|a_i\| \le 10^{-10}\|G_i D\|` (its
   own scale) does not depend on :math:`Z`: every query with
   :math:`b_i < -10^{-10}(|h_i| + |G_i||\mu|)` has probability exactly 0, and the row is
   dropped otherwise.
3. **Reduction to an r-dimensional lower-echelon system.**  Rows are normalised,
   :math:`\hat a_i = a_i/\|a_i\|`, :math:`\hat b_i = b_i/\|a_i\|`.  A greedy sequence of Householder
   reflections acting on the columns (an orthogonal change of variables
   :math:`Z' = Q^\top Z`, again standard normal) and a row permutation bring the system to
   lower-echelon form: after step :math:`k` the chosen row has the form
   :math:`(\ast, \dots, \ast, \alpha_k, 0, \dots, 0)`, and every row whose remaining part
   :math:`\hat a_i[k+1:]` has norm :math:`\le 10^{-10}` is *folded* into variable :math:`k`:
   dividing by its last coefficient :math:`\tilde a_{ik}` gives the bound

   .. math::

       Z'_k \le \beta_i - c_i^\top Z'_{1:k-1} \ (\tilde a_{ik} > 0), \qquad
       Z'_k \ge \beta_i - c_i^\top Z'_{1:k-1} \ (\tilde a_{ik} < 0),

   with :math:`\beta_i = \hat b_i/\tilde a_{ik}` and :math:`c_i = \tilde a_{i,1:k-1}/\tilde a_{ik}`.
   Several bounds on one variable combine as the max of the lower and the min of the upper
   bounds.  The number :math:`m \le r` of steps is the dimension of the integral (not
   :math:`L`).  **Variable ordering** (Gibson, Glasbey and Elston 1994; Genz's ``qscmvnv``
   and ``mvndst``): at step :math:`k`, for every candidate set of (anti)parallel rows, the
   standardised interval :math:`[\ell, u]` of the new variable is computed at a
   *representative* right-hand side :math:`\bar b` with the previous variables fixed at
   their truncated-normal conditional means :math:`y_{1:k-1}`; the candidate with the
   smallest :math:`\Phi(u) - \Phi(\ell)` is chosen, and :math:`y_k = (\varphi(\ell) -
   \varphi(u))/(\Phi(u) - \Phi(\ell))` is computed from all rows folded at that step.  For a batch of
   queries the ordering must be common to the batch: :math:`\bar b` is the average of the
   normalised :math:`\hat b` (clipped to :math:`[-8, 8]`) over the queries that are not
   deterministically violated.  The ordering only affects the variance, never the value
   that is estimated; an integrator therefore reuses its last reduction while
   :math:`\bar b` moves by at most 0.25 (optimiser loops).  Rows equal up to sign (the two
   faces of a slab, duplicates) form one candidate, so that box constraints are scored
   by their two-sided interval.
4. **Separation of variables.**  With :math:`w \in [0, 1]^{m-1}`, for :math:`k = 1..m`:
   :math:`\ell_k, u_k` from the folded rows given :math:`z_{1:k-1}`;
   :math:`e_k = \Phi(u_k) - \Phi(\ell_k)`; :math:`z_k = \Phi^{-1}(\Phi(\ell_k) + w_k e_k)`.  The
   integrand is :math:`f(w) = \prod_k e_k` and :math:`p = \int_{[0,1]^{m-1}} f`.  One-sided
   intervals need a single ``ndtr`` (:math:`e = \Phi(u)`, :math:`z = \Phi^{-1}(w e)`, or
   :math:`e = \Phi(-\ell)`, :math:`z = -\Phi^{-1}((1 - w) e)`); two-sided ones with
   :math:`\ell_k > 3` are evaluated through the complementary tail
   (:math:`e_k = \Phi(-\ell_k) - \Phi(-u_k)`, :math:`z_k = -\Phi^{-1}(\Phi(-\ell_k) - w_k e_k)`),
   the same function computed without cancellation, so tiny probabilities keep their
   relative accuracy.  The argument of :math:`\Phi^{-1}` is clipped to
   :math:`[2^{-1022}, 1 - 2^{-53}]`.  Where both bounds lie beyond :math:`\pm 8.5`,
   :math:`e_k = 1` and :math:`z_k = \Phi^{-1}(w_k)` to double precision, which is used as a
   shortcut (typical of tubes whose width is large compared with the one-step noise).
   Everything is vectorised over (queries × points) with ``scipy.special.ndtr``/``ndtri``
   in cache-sized blocks; Python loops run only over the :math:`m` variables.  With
   :math:`m = 1` the integral is a closed form (error 0).
5. **Randomised QMC.**  ``sequence="lattice"``: an embedded (extensible) base-2 rank-1
   lattice of up to :math:`2^{20}` points per randomisation, built by the fast
   component-by-component construction of Cools, Kuo and Nuyens (SIAM J. Sci. Comput. 28,
   2006) for the weighted Korobov space with :math:`\alpha = 2` and product weights
   :math:`\gamma_j = j^{-2}` (criterion: the worst ratio, over :math:`2^6 \le n \le 2^{20}`, of
   the squared worst-case error to the best one for that :math:`n`).  The points are taken in
   radical-inverse order (every prefix is a low-discrepancy set and the first
   :math:`2^m` points are the :math:`2^m`-point lattice), so each adaptive round only
   evaluates new points.
   Each randomisation is an independent uniform shift modulo 1 followed by the baker's
   (tent) transform :math:`x \mapsto |2x - 1|`.  ``sequence="sobol"``: independent
   scrambled Sobol' sequences (``scipy.stats.qmc.Sobol``, linear matrix scrambling and a
   digital shift) with a fresh random digital shift per call, so that an integrator can
   reuse its engines (their set-up costs 0.2-2 ms).  In our tests both sequences needed
   similar numbers of points for polytopes with many facets; Sobol' was better for box
   tubes at small point counts.  With :math:`R`
   randomisations of :math:`n` points the estimate is the mean of the :math:`R` rule means
   and its error the half-width of a two-sided 99.5 % Student-t interval,
   :math:`t_{R-1}(0.9975)\, s/\sqrt{R}` (3.69 standard errors for :math:`R = 10`).  The
   number of points grows geometrically (by a factor between 1.25 and 8 predicted from the
   smallest error of the queries still active) until the error is :math:`\le` ``accuracy``
   for every query of a batch; queries that have met it are frozen.  If ``max_points`` is
   reached first, the error actually achieved is reported and an :class:`AccuracyWarning`
   is issued.

6. **A reported error that covers.**  Three standard errors do not make a 99 % bound: with
   10 randomisations the standard error is itself known to about ±25 % (normal replicates
   exceed 3 s.e. in 1.5 % of runs), stopping at the first round whose estimated error is
   below ``accuracy`` selects underestimates, and the rule means of a randomly shifted
   lattice are far from normal when the integral has few effective dimensions (a polygon in
   :math:`\mathbb{R}^2`; a tube whose bounds are mostly far).  With 3 s.e., over 200 seeds
   (``benchmarks/bench_genz_coverage.py``), the true error exceeded the reported one in
   3.0 % / 2.5 % of the runs (``accuracy`` 1e-3 / 1e-4) for 40 half-spaces in
   :math:`\mathbb{R}^{10}`, 4.5 % / 4.5 % for a CWH tube and 2.5 % / 2.5 % for a hexagon.
   Two changes close the gap: the Student-t quantile above, and the slack the caller
   granted is used — an error estimate ``e`` below the accuracy is reported as
   :math:`\min(\text{accuracy}, 2e)` (never above the accuracy that was asked for; above
   it, ``e`` itself).  Coverage is then 100 % / 99.5 %, 100 % / 100 % and 99.5 % / 99.5 %
   on the same seeds, for 1.2-1.3 times the points (median over the seeds: 111 880 →
   143 175 at 1e-3 and 7.44 M → 9.18 M at 1e-4 for the half-spaces).
   :attr:`PolytopeProbability.lower` subtracts the reported error, as SReachTools does.

Fixed points
------------
:meth:`GaussianPolytopeIntegrator.fixed_points` freezes the ordering and the QMC points,
so that the estimate is a deterministic, continuous and piecewise-smooth function of the
mean (kinks only where the active bound of a variable switches between two rows).  Its
gradient with respect to the mean (or ``h``) is computed exactly by reverse-mode
differentiation of the conditional-product estimator (no finite differences).
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import special

from sreach_gym.models.validation import psd_factor

__all__ = [
    "AccuracyWarning",
    "EmbeddedLatticeCBC",
    "FixedPointsEstimator",
    "GaussianPolytopeIntegrator",
    "PolytopeProbability",
    "gaussian_polytope_probability",
    "korobov_kernel",
    "lattice_generating_vector",
]

# Tolerances (see the module docstring).
_RANK_TOL = 1e-10  # eigenvalues of the correlation matrix (unit diagonal) <= tol are zero
_SYM_TOL = 1e-8  # |cov_ij - cov_ji| <= tol * sqrt(cov_ii cov_jj)
_DET_ROW_TOL = 1e-10  # ||G_i C|| <= tol * ||G_i D|| sqrt(lambda_max)  =>  deterministic row
_DET_B_TOL = 1e-10  # deterministic row violated if b_i < -tol (|h_i| + |G_i| |mu|)
_FOLD_TOL = 1e-10  # residual norm of a unit row below which it is folded
_PARALLEL_DECIMALS = 9  # rows equal up to sign at this rounding are grouped for ordering
_ORDER_CLIP = 8.0  # representative normalised right-hand sides are clipped to +-8
_REUSE_ORDER = 0.25  # reuse the last ordering if the representative moved at most this

# Safe range for the argument of ndtri: ndtri(tiny) ~ -37.5, ndtri(1 - 2**-53) ~ 8.2.
_T_LO = np.finfo(float).tiny
_T_HI = 1.0 - 2.0**-53

_LOG2_NMAX = 20  # lattice: at most 2**20 points per randomisation
_CHUNK_ELEMS = 1 << 18  # ~2 MiB per (rows x columns) work array, to stay in cache
_CHUNK_MIN, _CHUNK_MAX = 1 << 10, 1 << 15  # columns (queries x points) per evaluation
_DEFAULT_MIN_PER_RAND = 1 << 8
_GROWTH_EXP = 1.25  # next n = n * (err / accuracy) ** _GROWTH_EXP (assumed decay n ** -0.8)
_DEFAULT_MAX_PER_RAND = 1 << _LOG2_NMAX
_ERROR_CONFIDENCE = 0.995  # two-sided level of the Student-t interval behind ``error``
_SLACK_INFLATION = 2.0  # an error below the accuracy is reported as min(accuracy, 2 x error)


def _error_factor(R):
    """Student-t quantile t_{R-1}(1 - (1 - 0.995)/2) multiplying the standard error of the
    mean of R randomisations (3.69 for R = 10; 3 standard errors would cover only 98.5 %
    of normal replicates at R = 10, before any stopping bias)."""
    return float(special.stdtrit(R - 1, 0.5 + 0.5 * _ERROR_CONFIDENCE))


def _reported_error(err, accuracy):
    """The error reported after the adaptive loop: ``max(err, min(accuracy, 2 err))``.

    Stopping at the first round whose estimated error is below the accuracy selects
    underestimates, and randomly shifted lattices in few effective dimensions have strongly
    non-normal replicate means; both are absorbed by using the slack the caller granted:
    an error estimate below ``accuracy`` is raised towards it (at most doubled), which
    never exceeds the requested accuracy.
    """
    return np.maximum(err, np.minimum(accuracy, _SLACK_INFLATION * err))


class AccuracyWarning(RuntimeWarning):
    """The requested accuracy was not reached within ``max_points``."""


# ----------------------------------------------------------------------------------------
# Result
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolytopeProbability:
    """Estimate of :math:`\\mathbb{P}\\{G X \\le h\\}` with its error.

    Attributes
    ----------
    probability : float or ndarray, shape (K,)
        The estimate (a float for a single query).
    error : float or ndarray, shape (K,)
        Half-width of a two-sided 99.5 % Student-t interval over the randomisations
        (3.69 standard errors for 10 randomisations), raised to ``min(accuracy, 2 error)``
        when it is below the accuracy (module docstring, step 6); 0 where the value is
        exact.
    n_points : int
        QMC points per query used in the end, all randomisations together (the largest
        count over a batch; 0 when no query needed integration).
    """

    probability: np.ndarray | float
    error: np.ndarray | float
    n_points: int

    @property
    def lower(self):
        """Conservative value :math:`\\max(p - \\text{error}, 0)`."""
        out = np.maximum(np.asarray(self.probability) - np.asarray(self.error), 0.0)
        return float(out) if np.ndim(self.probability) == 0 else out

    @property
    def upper(self):
        """:math:`\\min(p + \\text{error}, 1)`."""
        out = np.minimum(np.asarray(self.probability) + np.asarray(self.error), 1.0)
        return float(out) if np.ndim(self.probability) == 0 else out


# ----------------------------------------------------------------------------------------
# Embedded rank-1 lattice (fast CBC, Cools-Kuo-Nuyens 2006)
# ----------------------------------------------------------------------------------------


def korobov_kernel(x):
    """Korobov kernel for alpha = 2: ``2 pi^2 B_2(x)`` with ``B_2(x) = x^2 - x + 1/6``."""
    return (2.0 * math.pi**2) * (x * x - x + 1.0 / 6.0)


class EmbeddedLatticeCBC:
    r"""Component-by-component construction of an embedded base-2 lattice sequence.

    The squared worst-case error of the ``2**m``-point rule with generating vector ``z`` in
    the weighted Korobov space (alpha = 2, product weights ``gamma_j``) is

    .. math::

        P_m(z) = -1 + 2^{-m}\sum_{k=0}^{2^m - 1}\prod_j \bigl(1 + \gamma_j\,\omega(\{k z_j / 2^m\})\bigr).

    Component ``s`` is chosen among the odd residues modulo ``N = 2**M`` to minimise
    :math:`\max_{m_0 \le m \le M} P_m(z)/\min_{z'} P_m(z')`.  The sum over ``k`` is split by
    the 2-adic valuation of ``k``; for each valuation the odd residues modulo
    :math:`2^{m'}` form the group :math:`\{\pm 5^a\}` and, since :math:`\omega(x) = \omega(1-x)`,
    the sum is a circular correlation of length :math:`2^{m'-2}` evaluated with the FFT.  The
    partial sums over valuations give :math:`P_m` for every :math:`m` at once.  Cost per
    component: :math:`O(N \log N)`.
    """

    def __init__(self, log2_n=_LOG2_NMAX, log2_min=6):
        M = int(log2_n)
        n = 1 << M
        self.M, self.log2_min = M, int(log2_min)
        L = n >> 2
        pw = np.ones(L, dtype=np.int64)  # 5**a mod 2**M, a = 0..L-1
        c, mult = 1, 5
        while c < L:
            pw[c : 2 * c] = (pw[:c] * mult) & (n - 1)
            mult = (mult * mult) & (n - 1)
            c *= 2
        self._pw = pw
        self._levels = []
        for mp in range(1, M + 1):  # sub-modulus 2**mp <-> valuation v = M - mp
            v = M - mp
            if mp == 1:
                self._levels.append((mp, np.array([1 << v]), None, None))
                continue
            mask = (1 << mp) - 1
            p = pw[: 1 << (mp - 2)] & mask
            self._levels.append(
                (mp, p << v, ((-p) & mask) << v, np.fft.rfft(korobov_kernel(p / float(1 << mp))))
            )
        self._q = np.ones(n)
        self._k = np.arange(n, dtype=np.int64)
        self.z = []

    @staticmethod
    def weight(j):
        """Product weight of coordinate ``j`` (1-based)."""
        return 1.0 / (j * j)

    def _update(self, zj, g):
        n = 1 << self.M
        self._q *= 1.0 + g * korobov_kernel(((self._k * zj) & (n - 1)) / float(n))

    def extend(self, dim):
        """Extend the generating vector to ``dim`` components."""
        M, q = self.M, self._q
        L = (1 << M) >> 2
        while len(self.z) < dim:
            j = len(self.z) + 1
            g = self.weight(j)
            cum = np.full(L, q[0] * korobov_kernel(0.0))
            crit = np.zeros(L)
            for mp, ip, im, om in self._levels:
                if mp == 1:
                    T = np.array([q[ip[0]] * korobov_kernel(0.5)])
                else:
                    Q = q[ip] + q[im]
                    T = np.fft.irfft(np.conj(np.fft.rfft(Q)) * om, n=Q.size)
                cum = (cum.reshape(-1, T.size) + T).ravel()
                if mp >= self.log2_min:
                    base = q[:: 1 << (M - mp)].sum()
                    P = (base + g * cum) / float(1 << mp) - 1.0
                    np.maximum(crit, P / P.min(), out=crit)
            zj = int(self._pw[int(np.argmin(crit))])
            self.z.append(zj)
            self._update(zj, g)
        return np.array(self.z[:dim], dtype=np.int64)

    def seed(self, z):
        """Start from known leading components ``z`` (recomputes the running products)."""
        for j, zj in enumerate(z, start=1):
            self.z.append(int(zj))
            self._update(int(zj), self.weight(j))


# First components computed by ``EmbeddedLatticeCBC().extend`` (M = 20, m0 = 6,
# gamma_j = j**-2); a unit test recomputes a prefix.  Longer vectors are computed on demand.
_LATTICE_TABLE = np.array(
    [
        1, 433461, 52677, 804517, 13949, 647401, 551805, 833425, 449645, 680537, 249813,
        837089, 819889, 496121, 6077, 84405, 188697, 909385, 650513, 697497, 194041, 19733,
        22249, 636741, 384729, 69101, 628589, 208737, 120109, 164705, 70813, 39889, 694669,
        85025, 376681, 956141, 155781, 737677, 599389, 805129, 490173, 290153, 208169,
        1005533, 332477, 157613, 452897, 391377, 414689, 1007581, 920937, 447805, 953977,
        575521, 723569, 506849, 847605, 554321, 126761, 516637, 219405, 445137, 808941,
        255441, 535085, 794273, 959925, 536973, 150485, 1009501, 455337, 506345, 663221,
        494889, 242697, 852793, 626057, 819337, 480277, 11417, 673285, 509137, 285461,
        565429, 424777, 417605, 787757, 110673, 369181, 569177, 334341, 280989, 146677,
        741437, 900349, 484573, 567417, 317289, 652005, 995261
    ],
    dtype=np.int64,
)
_cbc_state = None
_lattice_cache = _LATTICE_TABLE


def lattice_generating_vector(dim):
    """Generating vector of the embedded lattice used by ``sequence="lattice"``.

    Parameters
    ----------
    dim : int
        Number of components.

    Returns
    -------
    z : ndarray of int64, shape (dim,)
        Odd integers modulo ``2**20``; the ``2**m``-point rule is
        :math:`\\{k z / 2^m\\}`, :math:`k = 0..2^m - 1`.
    """
    global _cbc_state, _lattice_cache
    dim = int(dim)
    if dim <= _lattice_cache.size:
        return _lattice_cache[:dim].copy()
    if _cbc_state is None:
        _cbc_state = EmbeddedLatticeCBC()
        _cbc_state.seed(_lattice_cache)
    _lattice_cache = _cbc_state.extend(dim)
    return _lattice_cache.copy()


def _bit_reverse(i, bits):
    """Reverse the lowest ``bits`` bits of non-negative integers ``i`` (< 2**32)."""
    x = i.astype(np.uint64)
    x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
    x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
    x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
    x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
    x = ((x >> 16) & 0x0000FFFF) | ((x & 0x0000FFFF) << 16)
    return (x >> np.uint64(32 - bits)).astype(np.int64)


class _LatticeSequence:
    """Randomly shifted, tent-transformed embedded lattice, in radical-inverse order."""

    max_points = 1 << _LOG2_NMAX

    def __init__(self, dim, n_rand, rng):
        self.dim, self.n_rand = dim, n_rand
        self.z = lattice_generating_vector(dim)
        self.shift = rng.random((n_rand, dim))
        self.cursor = 0

    def draw(self, count):
        """Next ``count`` points of every randomisation, shape (dim, n_rand, count)."""
        i = np.arange(self.cursor, self.cursor + count, dtype=np.int64)
        self.cursor += count
        M = _LOG2_NMAX
        j = _bit_reverse(i, M)  # index of point i in the 2**M-point lattice
        base = ((self.z[:, None] * j[None, :]) & ((1 << M) - 1)) * (1.0 / (1 << M))
        x = base[:, None, :] + self.shift.T[:, :, None]
        x -= np.floor(x)
        x *= 2.0
        x -= 1.0
        return np.abs(x, out=x)


class _SobolSequence:
    """Independently randomised scrambled Sobol' sequences (``scipy.stats.qmc.Sobol``).

    Randomisation ``s`` is an engine with its own linear matrix scrambling and digital
    shift (Matousek's LMS + shift), times a fresh random digital shift drawn for every
    sequence.  The engines (whose set-up dominates the cost for small problems) may be
    reused through ``engines``: conditionally on the scrambling matrices the fresh digital
    shifts still make every point uniform and the randomisations independent, so the
    estimate stays unbiased and its error estimate valid, and the variance is that of
    the scrambled net on average over the matrices.
    """

    max_points = 1 << 30
    _BITS = 30

    def __init__(self, dim, n_rand, rng, engines=None):
        from scipy.stats import qmc

        self.dim, self.n_rand = dim, n_rand
        if engines is None or len(engines) != n_rand:
            engines = [qmc.Sobol(dim, scramble=True, bits=self._BITS, rng=g) for g in rng.spawn(n_rand)]
        else:
            for eng in engines:
                eng.reset()
        self.engines = engines
        self.shift = rng.integers(0, 1 << self._BITS, size=(n_rand, dim), dtype=np.int64)

    def draw(self, count):
        """Next ``count`` points of every randomisation, shape (dim, n_rand, count)."""
        out = np.empty((self.dim, self.n_rand, count))
        scale = float(1 << self._BITS)
        with warnings.catch_warnings():
            # the points are drawn in successive blocks; their union is balanced
            warnings.filterwarnings("ignore", message=".*balance properties of Sobol")
            for s, eng in enumerate(self.engines):
                x = (eng.random(count).T * scale).astype(np.int64)  # exact: k / 2**30
                x ^= self.shift[s][:, None]
                out[:, s, :] = x
        out *= 1.0 / scale
        return out


_SEQUENCES = {"lattice": _LatticeSequence, "sobol": _SobolSequence}


# ----------------------------------------------------------------------------------------
# Integrand
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Reduction:
    """Lower-echelon constraint system (see step 3 of the module docstring).

    Row ``j`` of the reduced system is kept row ``perm[j]``; its bound on its variable is
    ``beta_j - coef[k][j - start[k]] @ z[:k]`` with ``beta_j = rho[j] * (h - G mu)[row]``.
    Rows ``start[k] : start[k] + n_up[k]`` are upper bounds of variable ``k`` and rows
    ``start[k] + n_up[k] : start[k + 1]`` lower bounds.
    """

    m: int
    perm: np.ndarray
    rho: np.ndarray
    start: np.ndarray
    n_up: np.ndarray
    coef: tuple

    @property
    def chunk(self):
        """Columns (queries x points) per evaluation, so that work arrays fit in cache."""
        rows = max(self.m, int(np.max(np.diff(self.start), initial=1)))
        return int(min(_CHUNK_MAX, max(_CHUNK_MIN, _CHUNK_ELEMS // rows)))


def _truncated_mean(lo, up):
    """Mean of the standard normal truncated to [lo, up] (robust scalar helper)."""
    if up <= lo:  # empty at the representative: any point between the bounds
        return up if math.isfinite(up) else lo
    if lo > 0.0:
        return -_truncated_mean(-up, -lo)
    mass = special.ndtr(up) - special.ndtr(lo)
    if mass < 1e-300:
        return up  # lo <= 0 and a negligible mass: the interval is far in the lower tail
    phi = lambda x: 0.0 if math.isinf(x) else math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)
    return min(max((phi(lo) - phi(up)) / mass, lo), up)


def _std_interval_prob(lo, up):
    """Vectorised :math:`\\Phi(u) - \\Phi(\\ell)` without cancellation (0 if empty)."""
    flip = lo > 0
    a = np.where(flip, -up, lo)
    b = np.where(flip, -lo, up)
    return np.maximum(special.ndtr(b) - special.ndtr(a), 0.0)


def _reduce(Ahat, groups, bbar):
    """Greedy orthogonal reduction of ``Ahat Z <= bbar`` to lower-echelon form.

    Parameters
    ----------
    Ahat : ndarray, shape (L, r)
        Unit rows.
    groups : tuple (order, starts, orient)
        Rows sorted by group of (anti)parallel rows, the start of each group in that order,
        and the orientation (+1/-1) of each row relative to its group.
    bbar : ndarray, shape (L,)
        Representative normalised right-hand sides (finite), used only for the ordering.

    Returns
    -------
    _Reduction
    """
    L, r = Ahat.shape
    g_order, g_start, orient = groups
    pos, neg = orient > 0, orient < 0
    A = Ahat.copy()
    active = np.ones(L, dtype=bool)
    y = np.zeros(r)
    var_rows, coefs, rhos, n_ups, m = [], [], [], [], 0
    for k in range(r):
        if not active.any():
            break
        # Standardised bound of each row on U = a_i[k:] Z[k:] / ||a_i[k:]|| (folded rows
        # are zero beyond their variable and are masked).
        Rk = A[:, k:]
        sig = np.sqrt(np.einsum("ij,ij->i", Rk, Rk))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (bbar - A[:, :k] @ y[:k]) / sig
        up = np.where(active & pos, t, np.inf)[g_order]
        lo = np.where(active & neg, -t, -np.inf)[g_order]
        up_g = np.minimum.reduceat(up, g_start)
        lo_g = np.maximum.reduceat(lo, g_start)
        present = np.logical_or.reduceat(active[g_order], g_start)
        score = np.where(present, _std_interval_prob(lo_g, up_g), np.inf)
        g_star = int(np.argmin(score))
        members = g_order[g_start[g_star] : (g_start[g_star + 1] if g_star + 1 < g_start.size else L)]
        i_star = int(members[active[members]][0])
        # Householder reflector H (columns k:) with A[i_star, k:] H = alpha e_1; folded rows
        # are zero on these columns and are not changed.
        v = A[i_star, k:].copy()
        if v.size > 1:
            alpha = -math.copysign(float(np.linalg.norm(v)), v[0])
            v[0] -= alpha
            vv = float(v @ v)
            if vv > 0.0:
                A[:, k:] -= np.outer(Rk @ v * (2.0 / vv), v)
            A[i_star, k] = alpha
            A[i_star, k + 1 :] = 0.0
        Rn = A[:, k + 1 :]
        res = np.einsum("ij,ij->i", Rn, Rn)
        fold = np.flatnonzero(active & (res <= _FOLD_TOL**2))
        A[fold, k + 1 :] = 0.0
        active[fold] = False
        lead = A[fold, k]
        lead = np.where(lead == 0.0, np.finfo(float).tiny, lead)
        upper = lead > 0
        order = np.argsort(~upper, kind="stable")  # upper bounds first
        fold, lead = fold[order], lead[order]
        nu = int(upper.sum())
        var_rows.append(fold)
        coefs.append(np.ascontiguousarray(A[fold, :k] / lead[:, None]))
        rhos.append(1.0 / lead)
        n_ups.append(nu)
        # Truncated-normal conditional mean of the new variable at the representative b.
        bnd = (bbar[fold] - A[fold, :k] @ y[:k]) / lead
        u_k = float(bnd[:nu].min()) if nu else math.inf
        l_k = float(bnd[nu:].max()) if nu < fold.size else -math.inf
        y[k] = _truncated_mean(l_k, u_k)
        m += 1
    sizes = np.array([rows.size for rows in var_rows], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    perm = np.concatenate(var_rows) if var_rows else np.zeros(0, dtype=np.int64)
    rho = np.concatenate(rhos) if rhos else np.zeros(0)
    return _Reduction(m, perm, rho, start, np.array(n_ups, dtype=np.int64), tuple(coefs))


def _bounds(red, k, betaT, Z, argext=False):
    """Lower/upper bounds of variable ``k``, broadcastable to (K, P); None where absent.

    With ``argext`` also returns the indices (within the upper / lower rows) of the active
    bounds, for the adjoint.
    """
    s0, s1, nu = red.start[k], red.start[k + 1], red.n_up[k]
    bk = betaT[s0:s1]  # (n_k, K)
    if k == 0:
        bnd = bk[:, :, None]
    else:
        K, P = Z.shape[1], Z.shape[2]
        S = (red.coef[k] @ Z[:k].reshape(k, K * P)).reshape(-1, K, P)
        bnd = np.subtract(bk[:, :, None], S, out=S)
    n_k = s1 - s0
    lo = up = iu = il = None
    if nu:
        if argext:
            iu = np.argmin(bnd[:nu], axis=0)
            up = np.take_along_axis(bnd[:nu], iu[None], axis=0)[0]
        else:
            up = bnd[0] if nu == 1 else bnd[:nu].min(axis=0)
    if nu < n_k:
        if argext:
            il = np.argmax(bnd[nu:], axis=0)
            lo = np.take_along_axis(bnd[nu:], il[None], axis=0)[0]
        else:
            lo = bnd[nu] if n_k - nu == 1 else bnd[nu:].max(axis=0)
    return lo, up, iu, il


# Two-sided intervals with lo above this are evaluated on the complementary tail.
_FLIP_AT = 3.0


def _step(lo, up, w):
    """One conditioning step: ``e = Phi(up) - Phi(lo)`` and ``z = Phi^-1(Phi(lo) + w e)``.

    ``lo``/``up`` is None for a missing bound (-inf/+inf) and ``w`` is None for the last
    variable (no point needed).  One-sided intervals use a single ``ndtr``:
    ``e = Phi(up)``, ``z = Phi^-1(w e)`` and ``e = Phi(-lo)``, ``z = -Phi^-1((1 - w) e)``.
    Two-sided intervals with ``lo > 3`` are evaluated on the complementary tail,
    ``e = Phi(-lo) - Phi(-up)``, ``z = -Phi^-1(Phi(-lo) - w e)`` (the same function
    without cancellation).  The argument of ``ndtri`` is clipped to [tiny, 1 - 2**-53].
    """
    if lo is None:  # z <= up
        e = special.ndtr(up)
        if w is None:
            return e, None
        t = w * e
        np.clip(t, _T_LO, _T_HI, out=t)
        return e, special.ndtri(t)
    if up is None:  # z >= lo
        e = special.ndtr(np.negative(lo))
        if w is None:
            return e, None
        t = (1.0 - w) * e
        np.clip(t, _T_LO, _T_HI, out=t)
        z = special.ndtri(t)
        return e, np.negative(z, out=z)
    lo, up = np.broadcast_arrays(lo, up)
    pa = special.ndtr(lo)
    e = special.ndtr(up)
    e -= pa
    far = np.flatnonzero(lo > _FLIP_AT)
    if far.size:
        lo_f, up_f = lo.reshape(-1)[far], up.reshape(-1)[far]
        pa_f = special.ndtr(-lo_f)
        e_f = pa_f - special.ndtr(-up_f)
        e.reshape(-1)[far] = e_f
    np.maximum(e, 0.0, out=e)
    if w is None:
        return e, None
    t = w * e
    t += pa
    np.clip(t, _T_LO, _T_HI, out=t)
    z = special.ndtri(t)
    if far.size:
        shape = z.shape
        lo_b = np.broadcast_to(lo, shape).reshape(-1)
        fz = np.flatnonzero(lo_b > _FLIP_AT)
        lf = lo_b[fz]
        uf = np.broadcast_to(up, shape).reshape(-1)[fz]
        wf = np.broadcast_to(w, shape).reshape(-1)[fz]
        pf = special.ndtr(-lf)
        ef = np.maximum(pf - special.ndtr(-uf), 0.0)
        z.reshape(-1)[fz] = -special.ndtri(np.clip(pf - wf * ef, _T_LO, _T_HI))
    return e, z


# Phi(-8.5) < 1e-17: an interval reaching beyond +-8.5 on each side has e = 1 and
# z = Phi^-1(w) to double precision.
_WIDE = 8.5


class _PointBlock:
    """QMC points shared by every query of a call, with lazily computed ``Phi^-1(w)`` rows.

    ``hint[k]`` remembers whether the wide-interval shortcut paid off for variable ``k``
    (it is then tried on every block; otherwise only on every 8th block).  With
    ``hint="always"`` the shortcut is always tried, so that the result does not depend on
    the history (fixed-points estimator); with ``hint=None`` never.
    """

    def __init__(self, W, hint=None, index=0):
        self.W = W
        self.P = 1 if W is None else W.shape[1]
        self._zw = [None] * (0 if W is None else W.shape[0])
        self.hint = hint
        self.index = index

    def zw(self, k):
        if self._zw[k] is None:
            self._zw[k] = special.ndtri(np.clip(self.W[k], _T_LO, _T_HI))
        return self._zw[k]

    def try_wide(self, k):
        if self.hint is None or isinstance(self.hint, str):
            return self.hint is not None
        return bool(self.hint[k]) or self.index % 8 == 0

    def record(self, k, used):
        if self.hint is not None and not isinstance(self.hint, str):
            self.hint[k] = used


def _step_wide(lo, up, block, k, last):
    """:func:`_step` for full (K, P) bounds with the wide-interval shortcut.

    Where both bounds lie beyond +-8.5 (a missing bound counts as infinite), ``e = 1`` and
    ``z = Phi^-1(w)`` (shared by all queries); the other points go through :func:`_step`.
    This is exact to double precision and makes box tubes with small conditional
    variances several times cheaper.
    """
    w = None if last else block.W[k]
    if lo is None:
        wide = up > _WIDE
    elif up is None:
        wide = lo < -_WIDE
    else:
        wide = lo < -_WIDE
        wide &= up > _WIDE
    narrow = np.flatnonzero(~wide)
    use = narrow.size <= wide.size // 2
    block.record(k, use)
    if not use:
        return _step(lo, up, w)
    e = np.ones(wide.shape)
    z = None
    if w is not None:
        z = np.empty(wide.shape)
        z[...] = block.zw(k)
    if narrow.size:
        e_n, z_n = _step(
            None if lo is None else lo.reshape(-1)[narrow],
            None if up is None else up.reshape(-1)[narrow],
            None if w is None else w[narrow % block.P],
        )
        e.reshape(-1)[narrow] = e_n
        if z is not None:
            z.reshape(-1)[narrow] = z_n
    return e, z


def _integrand(red, betaT, W):
    """Integrand values, shape (K, P).

    Parameters
    ----------
    betaT : ndarray, shape (L_red, K)
        Folded right-hand sides ``rho * b`` in reduced-row order.
    W : ndarray, shape (m - 1, P), or _PointBlock, or None
        Points in [0, 1]^(m-1); None if ``m == 1``.
    """
    block = W if isinstance(W, _PointBlock) else _PointBlock(W)
    m, K, P = red.m, betaT.shape[1], block.P
    Z = np.empty((max(m - 1, 0), K, P))
    prod = None
    for k in range(m):
        lo, up, _, _ = _bounds(red, k, betaT, Z)
        last = k == m - 1
        if k > 0 and block.try_wide(k):
            e, z = _step_wide(lo, up, block, k, last)
        else:
            e, z = _step(lo, up, None if last else block.W[k])
        if z is not None:
            Z[k] = z
        prod = np.broadcast_to(e, (K, P)).copy() if prod is None else np.multiply(prod, e, out=prod)
    return prod


def _integrand_and_adjoint(red, betaT, W):
    """Integrand values (K, P) and the sum over points of d f / d beta, shape (L_red, K).

    Reverse-mode differentiation of the conditional product (see
    :meth:`FixedPointsEstimator.value_and_grad`).
    """
    m, K = red.m, betaT.shape[1]
    P = 1 if W is None else W.shape[1]
    Z = np.empty((max(m - 1, 0), K, P))
    tape, es = [], []
    for k in range(m):
        lo, up, iu, il = _bounds(red, k, betaT, Z, argext=True)
        e, z = _step(lo, up, W[k] if k < m - 1 else None)
        if z is not None:
            Z[k] = z
        tape.append((lo, up, iu, il))
        es.append(np.broadcast_to(e, (K, P)))
    # prefix / suffix products: d prod / d e_k = prod_{j != k} e_j
    pre = [np.ones((K, P))]
    for e in es[:-1]:
        pre.append(pre[-1] * e)
    prod = pre[-1] * es[-1]
    suf = np.ones((K, P))
    zbar = np.zeros_like(Z)
    bbar = np.zeros((red.start[-1], K))
    c0 = 1.0 / math.sqrt(2.0 * math.pi)
    for k in range(m - 1, -1, -1):
        lo, up, iu, il = tape[k]
        ebar = pre[k] * suf
        alive = es[k] > 0
        ubar = lbar = None
        if up is not None:  # d/du: e -> phi(u); z -> w phi(u) / phi(z)
            ubar = ebar * (c0 * np.exp(-0.5 * up * up))
            if k < m - 1:
                z = Z[k]
                ubar += zbar[k] * W[k] * np.exp(0.5 * (z * z - up * up))
            ubar = np.where(alive, ubar, 0.0)
        if lo is not None:  # d/dl: e -> -phi(l); z -> (1 - w) phi(l) / phi(z)
            lbar = ebar * (-c0 * np.exp(-0.5 * lo * lo))
            if k < m - 1:
                z = Z[k]
                lbar += zbar[k] * (1.0 - W[k]) * np.exp(0.5 * (z * z - lo * lo))
            lbar = np.where(alive, lbar, 0.0)
        s0, s1, nu = red.start[k], red.start[k + 1], red.n_up[k]
        Wt = np.zeros((s1 - s0, K, P))
        if iu is not None:
            np.put_along_axis(Wt[:nu], np.broadcast_to(iu, (K, P))[None], ubar[None], axis=0)
        if il is not None:
            np.put_along_axis(Wt[nu:], np.broadcast_to(il, (K, P))[None], lbar[None], axis=0)
        bbar[s0:s1] += Wt.sum(axis=-1)
        if k > 0:
            zbar[:k] -= (red.coef[k].T @ Wt.reshape(s1 - s0, K * P)).reshape(k, K, P)
        suf = suf * es[k]
    return prod, bbar


# ----------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------


def _float_array(x, name):
    try:
        a = np.asarray(x)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise TypeError(f"{name}: expected an array of real numbers") from exc
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise TypeError(f"{name}: expected an array of real numbers, got dtype {a.dtype}")
    if np.iscomplexobj(a):
        raise TypeError(f"{name}: complex values are not allowed")
    return a.astype(float)


def _check_int(x, name, minimum):
    if isinstance(x, bool) or not isinstance(x, numbers.Integral):
        raise TypeError(f"{name}: expected an integer, got {type(x).__name__}")
    if x < minimum:
        raise ValueError(f"{name}: must be >= {minimum}, got {x}")
    return int(x)


def _check_accuracy(accuracy):
    if isinstance(accuracy, bool) or not isinstance(accuracy, numbers.Real):
        raise TypeError(f"accuracy: expected a real number, got {type(accuracy).__name__}")
    if not 0.0 < accuracy < 1.0:
        raise ValueError(f"accuracy: must lie in (0, 1), got {accuracy}")
    return float(accuracy)


def _as_rng(rng):
    if rng is None or isinstance(rng, (np.random.Generator, np.random.SeedSequence)):
        return np.random.default_rng(rng)
    if isinstance(rng, numbers.Integral) and not isinstance(rng, bool):
        if rng < 0:
            raise ValueError(f"rng: a seed must be non-negative, got {rng}")
        return np.random.default_rng(int(rng))
    raise TypeError(f"rng: expected a numpy.random.Generator, an int seed or None, got {type(rng).__name__}")


def _per_rand_points(total, n_rand, name, cap, pow2=False):
    """Points per randomisation: ``ceil(total / n_rand)``, optionally up to a power of two."""
    per = max(1, -(-total // n_rand))
    if pow2:
        per = 1 << (per - 1).bit_length()
    if per > cap:
        raise ValueError(f"{name}: at most {cap * n_rand} points are available ({cap} per randomisation)")
    return per


def _factor_cov(cov, d):
    """Validate ``cov`` and return (C, D): X = mu + C Z (module docstring, step 1).

    The factor is the project's one equilibrated factorisation
    (:func:`sreach_gym.models.validation.psd_factor`) with Genz's tolerances: every decision
    is made at each coordinate's own scale, so a coordinate with a tiny variance next to a
    huge one keeps it.
    """
    cov = _float_array(cov, "cov")
    if cov.ndim == 0 and d == 1:
        cov = cov.reshape(1, 1)
    if cov.shape != (d, d):
        raise ValueError(f"cov: expected shape ({d}, {d}) to match G, got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError("cov: contains NaN or infinite values")
    if d == 0:
        return np.zeros((0, 0)), np.zeros(0)
    cov, C, _ = psd_factor(cov, "cov", symmetry_tol=_SYM_TOL, eigenvalue_tol=_RANK_TOL)
    return C, np.sqrt(np.diag(cov))


# ----------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------


class GaussianPolytopeIntegrator:
    r"""Reusable integrator for :math:`\mathbb{P}\{G X \le h\}`, :math:`X \sim \mathcal{N}(\mu, \Sigma)`.

    Everything that depends only on ``(G, cov)`` is computed once: the rank-r factor
    :math:`C`, the deterministic rows, the normalised constraint rows and the groups of
    (anti)parallel rows.  Each call of :meth:`probability` then chooses the variable
    ordering and the lower-echelon system for its batch (``O(L r^2)``; reused while the
    batch's representative right-hand side stays within 0.25 of the previous one) and does
    the QMC sums.  See the module docstring for the method.

    Attributes
    ----------
    C : ndarray, shape (d, r)
        Factor with ``X = mean + C Z``, ``Z ~ N(0, I_r)``.
    rank : int
        ``r``, the numerical rank of ``cov``.

    Parameters
    ----------
    G : array_like, shape (L, d)
        Facet normals (``L`` may be 0).
    cov : array_like, shape (d, d)
        Positive semidefinite covariance (may be singular).
    h, mean : array_like, optional
        Default right-hand side(s) ``(L,)`` or ``(K, L)`` and mean(s) ``(d,)`` or ``(K, d)``
        for :meth:`probability` and :meth:`fixed_points` (mean defaults to 0).
    rng : numpy.random.Generator, int or None
        Source of the QMC randomisations; each call draws new ones from it, so a fixed seed
        makes a sequence of calls reproducible.
    n_randomizations : int, default 10
        Independent randomisations (>= 2) behind the error estimate.
    sequence : {"lattice", "sobol"}
        Randomly shifted embedded rank-1 lattice with the baker's transform, or
        scrambled Sobol'.
    reorder : {"batch", "fixed"}
        ``"batch"``: variable ordering chosen at the representative right-hand side of each
        call; ``"fixed"``: chosen once here at the default ``h``/``mean`` (or at
        :math:`\bar b = 0` without a default ``h``).

    Examples
    --------
    >>> import numpy as np
    >>> G = np.vstack([np.eye(2), -np.eye(2)])
    >>> integ = GaussianPolytopeIntegrator(G, np.array([[1.0, 0.5], [0.5, 1.0]]), rng=0)
    >>> res = integ.probability(np.zeros(2), np.ones(4), accuracy=1e-4)
    >>> abs(res.probability - 0.497972) < 1e-4
    True
    """

    def __init__(self, G, cov, *, h=None, mean=None, rng=None, n_randomizations=10,
                 sequence="lattice", reorder="batch"):
        G = _float_array(G, "G")
        if G.ndim != 2:
            raise ValueError(f"G: expected a 2-D array (L, d), got shape {G.shape}")
        if not np.all(np.isfinite(G)):
            raise ValueError("G: contains NaN or infinite values")
        self.G = G
        self.L, self.d = G.shape
        self.n_randomizations = _check_int(n_randomizations, "n_randomizations", 2)
        if not isinstance(sequence, str) or sequence not in _SEQUENCES:
            raise ValueError(f"sequence: expected 'lattice' or 'sobol', got {sequence!r}")
        if reorder not in ("batch", "fixed"):
            raise ValueError(f"reorder: expected 'batch' or 'fixed', got {reorder!r}")
        self.sequence, self.reorder = sequence, reorder
        self._rng = _as_rng(rng)
        C, D = _factor_cov(cov, self.d)
        self.C = C
        self.rank = C.shape[1]
        A = G @ C
        norms = np.sqrt(np.einsum("ij,ij->i", A, A))
        scale = np.linalg.norm(G * D[None, :], axis=1)  # the row's own scale, ||G_i D||
        det = norms <= _DET_ROW_TOL * scale
        self._det = np.flatnonzero(det)
        self._kept = np.flatnonzero(~det)
        self._norms = norms[self._kept]
        self._Ahat = A[self._kept] / self._norms[:, None] if self._kept.size else np.zeros((0, self.rank))
        self._groups = self._parallel_groups(self._Ahat)
        self._h = None if h is None else self._check_h(h)
        self._mean = None if mean is None else self._check_mean(mean)
        self._fixed_red = None
        self._red_cache = None
        self._sobol_engines = {}  # scrambled Sobol' engines by dimension, reused by calls
        if reorder == "fixed":
            self._fixed_red = self._reduction_at(self._reference_bhat(self._mean, self._h))

    # -- setup helpers ------------------------------------------------------------------

    @staticmethod
    def _parallel_groups(Ahat):
        """Group rows equal up to sign (e.g. the two faces of a slab) for the ordering.

        Returns (order, starts, orient): the rows sorted by group, the first position of
        each group in that order, and each row's sign relative to its group.
        """
        L, r = Ahat.shape
        if L == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
        big = np.abs(Ahat) > 1e-8
        first = np.argmax(big, axis=1)
        sgn = np.sign(Ahat[np.arange(L), first])
        sgn[sgn == 0] = 1.0
        canon = np.ascontiguousarray(np.round(Ahat * sgn[:, None], _PARALLEL_DECIMALS) + 0.0)
        keys = canon.view(np.dtype((np.void, canon.dtype.itemsize * r))).reshape(-1)
        _, gid = np.unique(keys, return_inverse=True)
        gid = gid.reshape(-1)
        order = np.argsort(gid, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(gid[order]) != 0])
        return order, starts, sgn

    def _check_mean(self, mean):
        mean = _float_array(mean, "mean")
        if mean.ndim not in (1, 2) or mean.shape[-1] != self.d:
            raise ValueError(f"mean: expected shape ({self.d},) or (K, {self.d}), got {mean.shape}")
        if not np.all(np.isfinite(mean)):
            raise ValueError("mean: contains NaN or infinite values")
        return mean

    def _check_h(self, h):
        h = _float_array(h, "h")
        if h.ndim not in (1, 2) or h.shape[-1] != self.L:
            raise ValueError(f"h: expected shape ({self.L},) or (K, {self.L}), got {h.shape}")
        if np.any(np.isnan(h)):
            raise ValueError("h: contains NaN")
        return h

    def _queries(self, mean, h):
        """Validated (mean (K, d), h (K, L), single) for a call."""
        mean = self._mean if mean is None else self._check_mean(mean)
        if mean is None:
            mean = np.zeros(self.d)
        h = self._h if h is None else self._check_h(h)
        if h is None:
            raise ValueError("h: required (no default h was given to the integrator)")
        single = mean.ndim == 1 and h.ndim == 1
        if mean.ndim == 2 and h.ndim == 2 and mean.shape[0] != h.shape[0]:
            raise ValueError(f"mean, h: batch sizes differ ({mean.shape[0]} and {h.shape[0]})")
        K = max(mean.shape[0] if mean.ndim == 2 else 1, h.shape[0] if h.ndim == 2 else 1)
        return np.broadcast_to(np.atleast_2d(mean), (K, self.d)), np.broadcast_to(np.atleast_2d(h), (K, self.L)), single

    def _split(self, mean, h):
        """Deterministic violations and normalised right-hand sides of the kept rows."""
        K = mean.shape[0]
        alive = np.ones(K, dtype=bool)
        if self._det.size:
            Gd = self.G[self._det]
            with np.errstate(over="ignore", invalid="ignore"):  # ±inf margins decide the row
                b = h[:, self._det] - mean @ Gd.T
                tol = _DET_B_TOL * (np.abs(h[:, self._det]) + np.abs(mean) @ np.abs(Gd).T)
            if np.any(np.isnan(b)):
                raise ValueError("mean: G·mean overflows float64 on a deterministic row (the mean is too "
                                 "large for the polytope's scale)")
            alive &= ~np.any(b < -np.where(np.isfinite(tol), tol, 0.0), axis=1)
        return alive

    def _reference_bhat(self, mean, h):
        if h is None or self._kept.size == 0:
            return np.zeros(self._kept.size)
        mean = np.zeros(self.d) if mean is None else mean
        mean2, h2 = np.atleast_2d(mean), np.atleast_2d(h)
        with np.errstate(over="ignore", invalid="ignore"):
            b = h2[:, self._kept] - mean2 @ self.G[self._kept].T
            bhat = np.clip(b / self._norms, -_ORDER_CLIP, _ORDER_CLIP)
        return np.where(np.isnan(bhat), 0.0, bhat).mean(axis=0)

    def _reduction_at(self, bbar):
        """Reduced system ordered at ``bbar``; reuses the previous one if ``bbar`` moved little.

        The ordering only affects the variance, so reusing the reduction of a nearby
        representative (max change of the normalised right-hand sides below
        ``_REUSE_ORDER``) is exact and saves the ``O(L r^2)`` work in optimiser loops.
        """
        cached = self._red_cache
        if cached is not None and np.max(np.abs(cached[0] - bbar), initial=0.0) <= _REUSE_ORDER:
            return cached[1]
        red = _reduce(self._Ahat, self._groups, bbar)
        self._red_cache = (np.array(bbar, copy=True), red)
        return red

    def _beta_T(self, red, mean, h):
        """Folded right-hand sides, shape (L_red, K)."""
        rows = self._kept[red.perm]
        with np.errstate(over="ignore"):  # a bound beyond float range is an infinite one
            b = h[:, rows] - mean @ self.G[rows].T
            return np.ascontiguousarray(((b / self._norms[red.perm]) * red.rho).T)

    # -- evaluation -----------------------------------------------------------------------

    def probability(self, mean=None, h=None, *, accuracy=1e-3, min_points=None, max_points=None, rng=None):
        r"""Estimate :math:`\mathbb{P}\{G X \le h\}` for one query or a batch.

        Parameters
        ----------
        mean : array_like, shape (d,) or (K, d), optional
            Mean(s); defaults to the integrator's ``mean`` (or 0).
        h : array_like, shape (L,) or (K, L), optional
            Right-hand side(s); defaults to the integrator's ``h``.  ``+inf`` disables a
            facet, ``-inf`` gives probability 0.
        accuracy : float in (0, 1), default 1e-3
            Target for the reported error of every query (module docstring, steps 5-6).
        min_points, max_points : int, optional
            Points per query, all randomisations together, of the first round and the
            cap (defaults ``256 * n_randomizations`` and ``2**20 * n_randomizations``, which
            is also the largest lattice), rounded up to a multiple of ``n_randomizations``.
        rng : numpy.random.Generator, int or None, optional
            Overrides the integrator's generator for this call.

        Returns
        -------
        PolytopeProbability
        """
        accuracy = _check_accuracy(accuracy)
        mean, h, single = self._queries(mean, h)
        R = self.n_randomizations
        gen = self._rng if rng is None else _as_rng(rng)
        cap = _SEQUENCES[self.sequence].max_points
        n0 = _per_rand_points(_check_int(min_points, "min_points", 1) if min_points is not None
                              else _DEFAULT_MIN_PER_RAND * R, R, "min_points", cap)
        nmax = min(_DEFAULT_MAX_PER_RAND, cap) * R if max_points is None else _check_int(max_points, "max_points", 1)
        nmax = _per_rand_points(min(nmax, cap * R), R, "max_points", cap)
        if nmax < n0:
            raise ValueError(f"max_points: must be >= min_points ({n0 * R}), got {nmax * R}")
        K = mean.shape[0]
        prob = np.zeros(K)
        err = np.zeros(K)
        alive = self._split(mean, h)
        n_used = 0
        live = np.flatnonzero(alive)
        if live.size:
            if self._kept.size == 0:
                prob[live] = 1.0
            else:
                red = self._fixed_red or self._reduction_at(self._reference_bhat(mean[live], h[live]))
                betaT = self._beta_T(red, mean[live], h[live])
                p, e, n_used = self._adaptive(red, betaT, accuracy, n0, nmax, gen)
                prob[live], err[live] = p, e
        if single:
            return PolytopeProbability(float(prob[0]), float(err[0]), int(n_used))
        return PolytopeProbability(prob, err, int(n_used))

    def _adaptive(self, red, betaT, accuracy, n0, nmax, gen):
        """Adaptive randomised-QMC loop; returns (estimate, error, points per query).

        The point sets are extensible (radical-inverse lattice order, Sobol' order), so a
        round only evaluates new points.  After a round with ``n`` points per
        randomisation and smallest error ``err`` among the queries that are still active,
        the next total is ``n * clip(1.05 (err / accuracy)**1.25, 1.25, 8)`` (an error
        decay of ``n**-0.8`` is assumed; a slower decay only costs an extra round), capped
        at ``nmax``.  Queries whose error is at most ``accuracy`` are frozen.
        """
        K = betaT.shape[1]
        if red.m == 1:  # closed form
            return np.clip(_integrand(red, betaT, None)[:, 0], 0.0, 1.0), np.zeros(K), 0
        R = self.n_randomizations
        if self.sequence == "sobol":
            seq = _SobolSequence(red.m - 1, R, gen, self._sobol_engines.get(red.m - 1))
            self._sobol_engines[red.m - 1] = seq.engines
        else:
            seq = _LatticeSequence(red.m - 1, R, gen)
        sums = np.zeros((K, R))
        n_q = np.zeros(K, dtype=np.int64)
        act = np.arange(K)
        n_have, n_new = 0, n0
        est = np.zeros(K)
        err = np.full(K, np.inf)
        while True:
            sums[act] += self._sums(red, betaT[:, act], seq, n_new)
            n_have += n_new
            n_q[act] = n_have
            means = sums[act] / n_have
            est[act] = means.mean(axis=1)
            err[act] = _error_factor(R) * means.std(axis=1, ddof=1) / math.sqrt(R)
            done = err[act] <= accuracy
            act = act[~done]
            if act.size == 0 or n_have >= nmax:
                break
            # smallest predicted need among the active queries: nobody overshoots, and
            # queries that need more simply take more (cheap) rounds
            growth = min(8.0, max(1.25, 1.05 * (float(err[act].min()) / accuracy) ** _GROWTH_EXP))
            n_new = min(nmax, int(math.ceil(n_have * growth))) - n_have
        if act.size:
            warnings.warn(
                f"accuracy {accuracy:g} not reached for {act.size} of {K} queries with "
                f"{n_have * R} points per query (largest error {err[act].max():.3g}); "
                "the error actually achieved is reported",
                AccuracyWarning,
                stacklevel=3,
            )
        return np.clip(est, 0.0, 1.0), _reported_error(err, accuracy), int(n_q.max() * R)

    @staticmethod
    def _sums(red, betaT, seq, count):
        """Sums of the integrand over the next ``count`` points, shape (K, R)."""
        K = betaT.shape[1]
        R = seq.n_rand
        out = np.zeros((K, R))
        chunk = red.chunk
        cmax = max(1, chunk // R)
        hint = np.ones(red.m, dtype=bool)
        for i, p0 in enumerate(range(0, count, cmax)):
            c = min(cmax, count - p0)
            block = _PointBlock(seq.draw(c).reshape(seq.dim, R * c), hint, i)
            kc = max(1, chunk // (R * c))
            for q0 in range(0, K, kc):
                f = _integrand(red, betaT[:, q0 : q0 + kc], block)
                out[q0 : q0 + kc] += f.reshape(-1, R, c).sum(axis=-1)
        return out

    def fixed_points(self, n_points, rng=None, *, mean=None, h=None):
        r"""An estimator with frozen ordering and QMC points (a smooth function of the mean).

        Parameters
        ----------
        n_points : int
            Points per query, all randomisations together (rounded up to a power of two
            per randomisation, so that each randomisation is a complete lattice / net).
        rng : numpy.random.Generator, int or None, optional
            Source of the randomisations (defaults to the integrator's generator).
        mean, h : array_like, optional
            Reference at which the variable ordering is chosen (defaults: the integrator's),
            and the default ``h`` of the estimator.

        Returns
        -------
        FixedPointsEstimator
        """
        n_points = _check_int(n_points, "n_points", 1)
        gen = self._rng if rng is None else _as_rng(rng)
        mean_ref = self._mean if mean is None else self._check_mean(mean)
        h_ref = self._h if h is None else self._check_h(h)
        red = self._fixed_red or self._reduction_at(self._reference_bhat(mean_ref, h_ref))
        return FixedPointsEstimator(self, red, n_points, gen, h_ref)


class FixedPointsEstimator:
    r"""The QMC estimate with fixed points: :math:`\hat p(\mu) = \frac1{Rn}\sum_{s,j} f(w_{sj}; b(\mu))`.

    Created by :meth:`GaussianPolytopeIntegrator.fixed_points`.  The same points and the same
    variable ordering are used for every call, so :math:`\hat p` is a deterministic,
    continuous, piecewise-smooth function of the mean and of ``h`` (suitable for an
    optimiser); :attr:`error` of a call is the Student-t half-width over the randomisations
    (step 5 of the module docstring; no accuracy, so no slack is used).

    Attributes
    ----------
    n_points : int
        Points per query, all randomisations together.
    """

    def __init__(self, integrator, red, n_points, gen, h_default):
        self._integ, self._red, self._h = integrator, red, h_default
        R = integrator.n_randomizations
        self._R = R
        cap = _SEQUENCES[integrator.sequence].max_points
        self._n = _per_rand_points(n_points, R, "n_points", cap, pow2=True) if red.m > 1 else 1
        self.n_points = self._n * R if red.m > 1 else 0
        # Point blocks of c points per randomisation, laid out (m - 1, R * c); their
        # Phi^-1(w) rows (wide-interval shortcut) are cached for the estimator's lifetime.
        self._c = min(self._n, max(1, red.chunk // R))
        self._blocks = [_PointBlock(None)]
        if red.m > 1:
            W = _SEQUENCES[integrator.sequence](red.m - 1, R, gen).draw(self._n)  # (m - 1, R, n)
            self._blocks = [
                _PointBlock(np.ascontiguousarray(W[:, :, p0 : p0 + self._c]).reshape(red.m - 1, -1), "always", i)
                for i, p0 in enumerate(range(0, self._n, self._c))
            ]

    def _prepare(self, mean, h):
        integ = self._integ
        mean, h, single = integ._queries(mean, self._h if h is None else h)
        alive = integ._split(mean, h)
        return mean, h, single, alive

    def _run(self, mean, h, grad):
        integ, red = self._integ, self._red
        mean, h, single, alive = self._prepare(mean, h)
        K = mean.shape[0]
        prob, err = np.zeros(K), np.zeros(K)
        gb = np.zeros((K, red.start[-1])) if grad else None
        live = np.flatnonzero(alive)
        if live.size and integ._kept.size == 0:
            prob[live] = 1.0
        elif live.size:
            betaT = integ._beta_T(red, mean[live], h[live])
            R, n = self._R, self._n
            closed = red.m <= 1
            sums = np.zeros((live.size, R))
            kc = max(1, red.chunk // (R * self._c))
            for q0 in range(0, live.size, kc):
                bq = betaT[:, q0 : q0 + kc]
                acc_g = np.zeros((red.start[-1], bq.shape[1]))
                for block in self._blocks:
                    if grad:
                        f, bb = _integrand_and_adjoint(red, bq, block.W)
                        acc_g += bb
                    else:
                        f = _integrand(red, bq, block)
                    if closed:
                        sums[q0 : q0 + kc] += f  # closed form: f is (kc, 1), broadcast to R
                    else:
                        sums[q0 : q0 + kc] += f.reshape(-1, R, block.P // R).sum(axis=-1)
                if grad:
                    gb[live[q0 : q0 + kc]] = (acc_g / (1 if closed else n * R)).T
            means = sums / n
            prob[live] = means.mean(axis=1)
            if not closed:
                err[live] = _error_factor(R) * means.std(axis=1, ddof=1) / math.sqrt(R)
        out = PolytopeProbability(float(prob[0]), float(err[0]), self.n_points) if single \
            else PolytopeProbability(prob, err, self.n_points)
        if not grad:
            return out
        # beta_j = rho_j (h_row - G_row mu) / ||a_row||  =>  chain rule
        scale = red.rho / integ._norms[red.perm]
        dh_red = gb * scale[None, :]
        rows = integ._kept[red.perm]
        dmean = -dh_red @ integ.G[rows]
        dh = np.zeros((K, integ.L))
        np.add.at(dh.T, rows, dh_red.T)
        return out, dmean, dh, single

    def __call__(self, mean=None, h=None):
        """Estimate at ``mean`` (``(d,)`` or ``(K, d)``) and ``h``; returns :class:`PolytopeProbability`."""
        return self._run(mean, h, grad=False)

    def value_and_grad(self, mean=None, h=None, wrt="mean"):
        r"""Estimate and its exact gradient.

        The gradient is obtained by reverse-mode differentiation of the conditional
        product :math:`f = \prod_k e_k` with :math:`e_k = \Phi(u_k) - \Phi(\ell_k)` and
        :math:`z_k = \Phi^{-1}((1 - w_k)\Phi(\ell_k) + w_k\Phi(u_k))`:
        :math:`\partial e_k/\partial u_k = \varphi(u_k)`,
        :math:`\partial e_k/\partial \ell_k = -\varphi(\ell_k)`,
        :math:`\partial z_k/\partial u_k = w_k\varphi(u_k)/\varphi(z_k)`,
        :math:`\partial z_k/\partial \ell_k = (1 - w_k)\varphi(\ell_k)/\varphi(z_k)`, and the
        active bounds are affine in the right-hand sides and in :math:`z_{1:k-1}`.  It is the
        exact derivative of the fixed-points estimate wherever the active rows do not switch.

        Parameters
        ----------
        mean, h : array_like, optional
            As in :meth:`__call__`.
        wrt : {"mean", "h"}
            Differentiate with respect to the mean (result ``(d,)`` or ``(K, d)``) or ``h``
            (``(L,)`` or ``(K, L)``).

        Returns
        -------
        result : PolytopeProbability
        grad : ndarray
        """
        if wrt not in ("mean", "h"):
            raise ValueError(f"wrt: expected 'mean' or 'h', got {wrt!r}")
        out, dmean, dh, single = self._run(mean, h, grad=True)
        g = dmean if wrt == "mean" else dh
        return out, (g[0] if single else g)


def gaussian_polytope_probability(G, h, mean, cov, *, accuracy=1e-3, rng=None, n_randomizations=10,
                                  min_points=None, max_points=None, sequence="lattice"):
    r"""Probability that a Gaussian vector lies in a polytope, :math:`\mathbb{P}\{G X \le h\}`.

    Genz's method for linear constraints with a possibly singular covariance (see the
    module docstring): rank-r factor, reduction to an r-dimensional lower-echelon system,
    separation of variables and randomised quasi-Monte Carlo with a Student-t error bound.

    Parameters
    ----------
    G : array_like, shape (L, d)
        Facet normals.
    h : array_like, shape (L,) or (K, L)
        Right-hand sides (a batch of shifts with ``K`` rows).
    mean : array_like, shape (d,) or (K, d)
        Mean(s) of ``X`` (a batch with ``K`` rows; must match ``h`` if both are batched).
    cov : array_like, shape (d, d)
        Positive semidefinite covariance, possibly singular.
    accuracy : float in (0, 1), default 1e-3
        Target for the reported error of every query (a 99.5 % Student-t half-width over
        the randomisations, see the module docstring, steps 5-6).
    rng : numpy.random.Generator, int or None
        Randomisation source; a fixed seed gives a reproducible result.
    n_randomizations : int, default 10
        Independent randomisations of the point set (>= 2).
    min_points, max_points : int, optional
        Points per query over all randomisations in the first round (default
        ``256 * n_randomizations``) and at most (default ``2**20 * n_randomizations``).
    sequence : {"lattice", "sobol"}
        QMC point set.

    Returns
    -------
    PolytopeProbability
        ``probability`` and ``error`` are floats for a single query and ``(K,)`` arrays
        for a batch.

    Examples
    --------
    >>> import numpy as np
    >>> res = gaussian_polytope_probability(np.array([[1.0]]), np.array([0.0]), np.zeros(1), np.eye(1))
    >>> res.probability, res.error
    (0.5, 0.0)
    """
    integ = GaussianPolytopeIntegrator(G, cov, rng=rng, n_randomizations=n_randomizations, sequence=sequence)
    return integ.probability(mean, h, accuracy=accuracy, min_points=min_points, max_points=max_points)
