r"""``chance-affine`` shield: affine disturbance-feedback plans, risk-budget tracking.

Plans are U = M W + d over the remaining horizon (causal M, (2.23)); the semantics and the
soundness argument are those of :mod:`.base`, with the plan's *input rows* p_jᵀu ≤ q_j at
future times counted in the same Boole budget as the tube rows (a saturated input can
only occur on an event already counted, so clipping never breaks the bound; this is the
saturated-closed-loop bound of :mod:`safety_filters.reach.chance_affine`'s docstring).

Reset. ``gain="fixed"`` (default): the disturbance-feedback gain M* is synthesised **once
per problem** — :func:`safety_filters.reach.chance_affine.solve` (the penalty CCP on
(5.8)/(5.11)) from a reference start (``gain_state``; the env's default starts' mean when the
shield is built from an env, else the Chebyshev centre of T_0) with ``max_input_viol_prob``
Δ_U — and kept with the problem's compiled data (one synthesis per process; :meth:`save_gain`
/ ``gain_file=`` store it with a fingerprint of the problem). At a reset only the bias is
optimised from x_0: with the gain fixed the chance constraints are linear in d, an LP
(the rows below at t = 0, ``step_pwa_accuracy``) — milliseconds instead of the CCP's seconds. ``gain="per-reset"``: the CCP from every x_0 (the tightest certificate, slow). Either
way b_0 comes from the exact Boole risk of the plan, states + inputs
(:func:`~safety_filters.reach.chance.boole_risk` ``.total``).

Per-step re-solve (the cheap variant). Re-running the CCP every step costs ~100 ms on CWH.
Instead the feedback gain of the current plan is kept — shifted, M_t = M[m t:, p t:] — and
only the bias d is re-optimised. With M fixed every standard deviation is a constant,

.. math::

    \sigma_i = \lVert S_W^\top (H_t M_t + E_t)^\top g_i \rVert,\qquad
    \sigma^u_j = \lVert S_W^\top M_t^\top p_j \rVert,

so the chance constraints (5.6f)–(5.6g) with the PWA quantile ℓ⁺ (5.2) become *linear* in
(d, δ, z) — the epigraph form of (5.15) with these σ's:

.. math::

    g_i^\top\big(\bar A_t x_t + H_t d + (H_t M_t + E_t)\mu_W\big) + \sigma_i z_i \le h_i,\quad
    p_j^\top (d + M_t\mu_W) + \sigma^u_j z^u_j \le q_j,\quad
    z \ge m_k\delta + c_k,\quad \textstyle\sum\delta \le b_t,

with u_t = d_0 ∈ 𝒰 a hard constraint (it is deterministic). These rows are
:meth:`ChanceRows.fixed_gain <safety_filters.reach.chance.ChanceRows.fixed_gain>` — the one
chance LP family, the same ℓ⁺ chords, deterministic-row margin and exact tails — in the shared
:class:`~safety_filters.shields.step_lp.StepLP`. The fallback (the previous plan's remainder)
is a point of this LP family, so re-optimising d can only keep or lower the risk of the
feedback part; the gains themselves are those of the reset CCP.

w_t is recovered from the observed state, w_t = F_t⁺ (x_{t+1} − A_t x_t − B_t u_t), exact
when F_t has full column rank (checked at construction: a clear error otherwise), and folded
into the remainder's bias (:meth:`AffinePlan.shift <safety_filters.shields.plans.AffinePlan.shift>`).

Solves: the LP of step t depends on the episode's gain M_t only, so it is built once per
(t, gain) and re-solved with new right-hand sides, in two modes like the chance-open shield
(admissibility with u_t fixed, then the projection).
"""

from __future__ import annotations

import hashlib
import os
import threading
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

from sreach_gym import __version__
from sreach_gym.models import moment_matched

from safety_filters.reach import chance_affine as _ca
from safety_filters.reach.chance import ChanceRows, affine_sigmas, pwa_quantile
from safety_filters.reach.chance_open import reference_state
from safety_filters.reach.risk_models import GAUSSIAN

from .base import Shield, default_starts
from .plans import AffinePlan
from .step_lp import StepLP
from .step_rows import StepRows

__all__ = ["ChanceAffineShield", "GainCacheWarning", "gain_cache_dir"]


class GainCacheWarning(UserWarning):
    """A cached affine gain was ignored (corrupt, foreign or stale) or could not be written."""


def gain_cache_dir() -> Path:
    """Where fixed affine gains are cached: ``$SREACH_GYM_CACHE_DIR`` when set, else
    ``$XDG_CACHE_HOME/sreach-gym/gains`` (``~/.cache/sreach-gym/gains``)."""
    env = os.environ.get("SREACH_GYM_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sreach-gym" / "gains"


def problem_fingerprint(problem) -> str:
    """A hash of what an affine gain depends on: lifted matrices, tube rows, noise law, inputs."""
    d = problem.compile()
    h = hashlib.blake2b(digest_size=16)
    for a in (d.Abar, d.H, d.E, d.G, d.h, d.S_w, d.mu_W, d.P, d.q):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()


#: Fixed affine gains by (problem fingerprint, options) — a process-wide cache: the CCP
#: synthesis takes seconds (Dubins N = 50: ~5 s) and every ``gym.make`` builds a new problem
#: object, so a cache on the problem alone would re-synthesise for every env instance.
#: Bounded (32 entries), locked.
_GAINS: dict = {}
_GAINS_LOCK = threading.Lock()


def _digest(M) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(M, dtype=float).tobytes(), digest_size=16).digest()


class ChanceAffineShield(Shield):
    """Risk-budget shield with affine disturbance-feedback plans (module docstring).

    Parameters
    ----------
    problem : ReachProblem
        F_t must have full column rank (w_t is recovered from the observed states).
    alpha : float
    max_input_viol_prob : float
        Δ_U of the gain synthesis (default 0.05).
    gain : {"fixed", "per-reset"}
        One gain per problem with the bias optimised at each reset (default, fast resets), or
        the CCP at every reset.
    gain_state : (n,) array, optional
        The start the fixed gain is synthesised from (default: the Chebyshev centre of T_0;
        :meth:`from_env` passes the mean of the env's default starts).
    gain_file : path, optional
        Load the fixed gain from a file written by :meth:`save_gain` (refused, with a clear
        error, when it was made for another problem or other options). It wins over the cache.
    gain_cache : bool or path
        Keep fixed gains on disk (default True: :func:`gain_cache_dir`; a path: that
        directory; False: never): a file per (problem fingerprint, synthesis options, start,
        package version), plain arrays read with ``allow_pickle=False`` (a planted file cannot
        run code); one that is corrupt, foreign or stale is ignored with a
        :class:`GainCacheWarning` and the gain synthesised again. The Dubins N = 50 gain takes
        ~17 s to synthesise and ~1 ms to load.
    ccp_options : dict, optional
        Extra keyword arguments of :func:`safety_filters.reach.chance_affine.solve`.
    norm, weights, pwa_accuracy, step_pwa_accuracy, match_tol, reset_budget, override
        See :class:`~safety_filters.shields.base.Shield`.
    """

    method = "chance-affine"
    #: a non-Gaussian law: the fixed gain is synthesised on the Gaussian law of the same mean and
    #: covariance (any fixed gain is a valid plan family) and every risk is the moment model's
    risk_models = ("gaussian", "moment")

    def __init__(self, problem, alpha: float = 0.8, *, max_input_viol_prob: float = 0.05, gain: str = "fixed",
                 gain_state=None, gain_file=None, ccp_options=None, gain_cache=True, **kwargs):
        super().__init__(problem, alpha, **kwargs)
        try:
            dui = float(max_input_viol_prob)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"max_input_viol_prob: expected a value in (0, 1), got {max_input_viol_prob!r}") from exc
        if not 0 < dui < 1:
            raise ValueError(f"max_input_viol_prob: expected a value in (0, 1), got {max_input_viol_prob!r}")
        self.max_input_viol_prob = dui
        if gain not in ("fixed", "per-reset"):
            raise ValueError(f"gain: expected 'fixed' or 'per-reset', got {gain!r}")
        if gain == "per-reset" and self.risk_model is not GAUSSIAN:
            raise ValueError("gain: 'per-reset' re-solves the Gaussian chance-affine program at every reset; with the "
                             f"{self.risk_model.name!r} risk model use gain='fixed'")
        self.gain = gain
        if not (isinstance(gain_cache, (bool, str, os.PathLike))):
            raise TypeError(f"gain_cache: expected True, False or a directory, got {gain_cache!r}")
        self.gain_cache = gain_cache
        self.ccp_options = dict(ccp_options or {})
        self.p = problem.disturbance_dim
        for t, F in enumerate(problem.compile().disturbance_matrices):
            rank = np.linalg.matrix_rank(F)
            if rank < F.shape[1]:
                raise ValueError(
                    f"problem: F_{t} has rank {rank} < {F.shape[1]} columns; the chance-affine shield "
                    "recovers w_t from x_(t+1) - A_t x_t - B_t u_t and needs F_t of full column rank")
        self.gain_state = self.check_state(reference_state(problem) if gain_state is None else gain_state)
        self._lps = {}
        if gain_file is not None:
            self._load_gain(gain_file)

    @classmethod
    def from_env(cls, env, **kwargs):
        cls.check_measurements(env)
        if "gain_state" not in kwargs and kwargs.get("gain", "fixed") == "fixed":
            kwargs["gain_state"] = np.mean(default_starts(env), axis=0)
        return cls(env.unwrapped.problem, **kwargs)

    # -------------------------------------------------------------- the fixed gain
    def _gain_key(self):
        opts = tuple(sorted((k, repr(v)) for k, v in self.ccp_options.items()))
        return ("affine-gain", self.max_input_viol_prob, self.pwa_accuracy, opts, self.gain_state.tobytes())

    def fixed_gain(self):
        """(M*, info): the gain of the problem — from the process-wide table (:data:`_GAINS`), else
        from the on-disk cache (:func:`gain_cache_dir`, ``gain_cache=True``), else synthesised
        (and written to the cache) — kept with the problem's data."""
        def lookup():
            key = (problem_fingerprint(self.problem),) + self._gain_key()
            with _GAINS_LOCK:
                hit = _GAINS.get(key)
            if hit is None:
                hit = self._cached_gain()
                if hit is None:
                    hit = self._synthesise_gain()
                    self._store_gain(*hit)
                with _GAINS_LOCK:
                    if len(_GAINS) >= 32:
                        _GAINS.clear()
                    _GAINS[key] = hit
            return hit

        return self.problem.compile().memo(self._gain_key(), lookup)

    # -------------------------------------------------------------- the on-disk gain cache
    def _cache_path(self) -> Optional[Path]:
        if not self.gain_cache:
            return None
        root = gain_cache_dir() if self.gain_cache is True else Path(self.gain_cache)
        name = hashlib.blake2b(repr(self._cache_identity()).encode(), digest_size=16).hexdigest()
        return root / f"{name}.npz"

    def _cache_identity(self) -> tuple:
        """What a cached gain must match: the problem, the synthesis options, the package."""
        return (problem_fingerprint(self.problem), repr(self._gain_key()[:-1]), self.gain_state.tobytes().hex(),
                __version__)

    def _cached_gain(self):
        """(M, info) from the cache file, or None; a file that is corrupt, made for another problem
        or options, or by another version is ignored with a :class:`GainCacheWarning`."""
        path = self._cache_path()
        if path is None or not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as f:  # plain arrays only: no code is run
                ident = tuple(str(v) for v in f["identity"])
                M = np.array(f["M"], dtype=float)
                info = {"bound": float(f["bound"]), "status": "cached", "seconds": float(f["seconds"]),
                        "state": np.array(f["gain_state"], dtype=float), "path": str(path)}
        except Exception as exc:  # a corrupt or foreign file: recompute, say so
            warnings.warn(f"gain cache: ignoring {path} ({exc!r}); the gain is synthesised again",
                          GainCacheWarning, stacklevel=3)
            return None
        expected = tuple(str(v) for v in self._cache_identity())
        if ident != expected or M.shape != (self.m * self.N, self.p * self.N) or not np.all(np.isfinite(M)):
            warnings.warn(f"gain cache: ignoring {path} (made for another problem, options or version); the "
                          "gain is synthesised again", GainCacheWarning, stacklevel=3)
            return None
        return M, info

    def _store_gain(self, M, info) -> None:
        """Write the gain to the cache (atomically; a read-only or missing directory only warns)."""
        path = self._cache_path()
        if path is None:
            return
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
            np.savez(tmp, M=M, identity=np.array([str(v) for v in self._cache_identity()]),
                     bound=float(info["bound"]), seconds=float(info["seconds"]), gain_state=self.gain_state)
            os.replace(tmp, path)
        except OSError as exc:
            warnings.warn(f"gain cache: could not write {path} ({exc!r})", GainCacheWarning, stacklevel=3)

    def _gain_problem(self):
        """The problem the gain is synthesised on: this one, or for a non-Gaussian law the same
        problem with the Gaussian law of its mean and covariance (chance-affine is Gaussian)."""
        dist = self.problem.system.disturbance
        if self.risk_model is GAUSSIAN or dist is None:
            return self.problem
        return self.problem.with_disturbance(moment_matched("gaussian", dist.mean, dist.cov))

    def _synthesise_gain(self):
        res = _ca.solve(self._gain_problem(), self.gain_state, max_input_viol_prob=self.max_input_viol_prob,
                        pwa_accuracy=self.pwa_accuracy, **self.ccp_options)
        info = {"bound": float(res.probability), "status": str(res.status), "seconds": float(res.solve_time),
                "state": self.gain_state.copy()}
        if not res.success:
            # no feedback found: the zero gain (open loop) is still a valid gain for the LP
            return np.zeros((self.m * self.N, self.p * self.N)), info
        return np.array(res.controller.M, dtype=float), info

    def save_gain(self, path) -> None:
        """Write the fixed gain with the problem's fingerprint and the options it depends on."""
        M, info = self.fixed_gain()
        np.savez(path, M=M, fingerprint=problem_fingerprint(self.problem),
                 max_input_viol_prob=self.max_input_viol_prob, pwa_accuracy=self.pwa_accuracy,
                 gain_state=self.gain_state, bound=info["bound"])

    def _load_gain(self, path) -> None:
        with np.load(path, allow_pickle=False) as f:
            M, fp = np.array(f["M"], dtype=float), str(f["fingerprint"])
            dui, gstate = float(f["max_input_viol_prob"]), np.array(f["gain_state"], dtype=float)
            bound = float(f["bound"])
        if fp != problem_fingerprint(self.problem):
            raise ValueError(f"gain_file: {path} was made for another problem (fingerprint mismatch)")
        if M.shape != (self.m * self.N, self.p * self.N):
            raise ValueError(f"gain_file: expected a gain of shape {(self.m * self.N, self.p * self.N)}, got {M.shape}")
        self.max_input_viol_prob, self.gain_state = dui, gstate
        self.problem.compile().memo(self._gain_key(), lambda: (M, {"bound": bound, "status": "loaded",
                                                                   "seconds": 0.0, "state": gstate}))

    # -------------------------------------------------------------- hooks
    def synthesise(self, t, x):
        if self.gain == "fixed":
            M = self.fixed_gain()[0][self.m * t:, self.p * t:]
            # the bias LP is the step LP of time t (step_pwa_accuracy): measured on Dubins N = 50,
            # 3e-2 instead of 1e-3 cut the reset from ~300 to ~80 ms and lowered the plan's exact
            # certificate by < 1e-3 (0.9169 vs 0.9176 from the tube centre)
            code, d = self.step_lp(t, M).min_risk(self._offset(t, x))
            if d is None:
                return None, f"chance-affine (fixed gain): the bias LP gave {code}"
            data = self.data(t)  # the gain's σ's at time t, kept with the tail data like its LP
            key = (self._fixed_token(), t)
            sig = data.memo(("shield-fixed-gain-sigmas",) + key, lambda: affine_sigmas(data, M))
            return AffinePlan(M, d, self.m, self.p, t, (data, sig), key), "chance-affine: fixed gain, bias LP"
        res = _ca.solve(self.problem.tail_problem(t), x, max_input_viol_prob=self.max_input_viol_prob,
                        pwa_accuracy=self.pwa_accuracy, **self.ccp_options)
        if not res.success:
            return None, f"chance-affine: {res.status}: {res.message}"
        c = res.controller
        return AffinePlan(c.M, c.d, self.m, self.p, t), f"chance-affine bound {res.probability:.6g}"

    def _fixed_token(self) -> str:
        """A name of the fixed gain (its digest, computed once per shield): with the time offset
        it keys the plans' per-step rows (``AffinePlan.gain_key``)."""
        tok = getattr(self, "_gain_token", None)
        if tok is None:
            tok = self._gain_token = "fixed:" + _digest(self.fixed_gain()[0]).hex()
        return tok

    def step_rows(self, t: int, plan=None):
        """The compiled tube and input rows of the affine plans with ``plan``'s gain from time t
        (:meth:`StepRows.fixed_gain <safety_filters.shields.step_rows.StepRows.fixed_gain>`), kept with
        the tail data under the plan's ``gain_key`` (or the gain's digest)."""
        if plan is None:
            return None
        key = plan.gain_key if plan.gain_key is not None else ("gain:" + _digest(plan.M).hex(),)
        ck = (t, key)
        rows = self._rows_cache.get(ck)
        if rows is None:
            data = self.data(t)
            M = plan.M
            rows = data.memo(("shield-step-rows-affine", key, self.window, self.risk_model.name),
                             lambda: StepRows.fixed_gain(data, M, self.window, self.risk_model))
            if len(self._rows_cache) > 8 * self.N:
                self._rows_cache.clear()
            self._rows_cache[ck] = rows
        return rows

    def trivial_plan(self, t, x):
        return AffinePlan.open_loop(np.tile(0.5 * (self.u_lo + self.u_hi), self.N - t), self.m, self.p, t)

    # -------------------------------------------------------------- the fixed-gain LP
    def step_lp(self, t: int, M, accuracy=None) -> StepLP:
        """The fixed-gain LP from time t for the gain M (module docstring), built once per
        (t, M, accuracy): with the fixed per-problem gain it is kept with the tail's data."""
        accuracy = self.step_pwa_accuracy if accuracy is None else accuracy
        key = ("shield-step-affine", t, _digest(M), accuracy, self.norm, tuple(self.weights.tolist()),
               self.risk_model.name)
        if self.gain == "fixed":
            return self.data(t).memo(key, lambda: self._build_lp(t, M, accuracy))
        lp = self._lps.get(key)
        if lp is None:
            if len(self._lps) > 4 * self.N:
                self._lps.clear()
            lp = self._lps[key] = self._build_lp(t, M, accuracy)
        return lp

    def _build_lp(self, t, M, accuracy) -> StepLP:
        data = self.data(t)
        pwa = pwa_quantile(accuracy, max(data.L, 1), 0.5, self.risk_model)
        lo, hi = np.full(self.m * data.N, -np.inf), np.full(self.m * data.N, np.inf)
        lo[: self.m], hi[: self.m] = self.u_lo, self.u_hi
        return StepLP(ChanceRows.fixed_gain(data, M), pwa, lo, hi, self.m, self.norm, self.weights,
                      reference_offset=self._offset(t, reference_state(data)))

    def _offset(self, t, x):
        data = self.data(t)
        return np.concatenate([data.GA @ x, np.zeros(int(np.sum(data.input_time >= 1)))])

    def project(self, t, x, u, budget, fallback):
        lp, offset = self.step_lp(t, fallback.M), self._offset(t, x)
        code, d = lp.project(offset, u, lp.relaxed_budget(offset, budget, fallback.d))
        return code, (None if d is None else fallback.with_bias(d))

    def __getstate__(self):
        state = super().__getstate__()
        state["_lps"] = {}  # HiGHS models: rebuilt on first use
        return state
