r"""``ShieldWrapper``: a Gymnasium wrapper that puts a risk-budget shield in front of an env.

>>> import gymnasium as gym, sreach_gym
>>> from safety_filters import ShieldWrapper
>>> env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), method="chance-open", alpha=0.8)
>>> obs, info = env.reset(seed=0)
>>> info["shield/reset_certificate"]      # P{episode stays in the tube} >= this, any agent

The shield is built from ``env.unwrapped`` alone (the class comes from
:mod:`safety_filters.shields.registry`) and steps with the env's exact state
``env.unwrapped.state``; the guarantee and its assumptions are in
:mod:`safety_filters.shields.base`: **P{the episode leaves the tube} ≤ 1 −
info["shield/reset_certificate"] whatever actions the agent proposes**, under the env's model.
On an env that observes through noise (``observation_noise=``) the shield is the *belief
shield* (:class:`~safety_filters.shields.ChanceOpenShield` with the env's measurement model): it
is fed the measurements ``env.unwrapped.measurement`` and the prior mean, never the state, and the
same bound holds for proposals that depend on the observations only (the argument is in that
class's docstring); the affine-feedback and obstacle shields refuse such an env.

The wrapper checks the assumptions it can see, instead of documenting them:

- no action-changing wrapper between it and the base env (a ``gymnasium.ActionWrapper``
  below the shield — e.g. ``RescaleAction`` — raises ``ValueError`` at construction: put it
  above the ``ShieldWrapper``);
- after every step the base env applied exactly the input the shield chose
  (``env.unwrapped.applied_inputs``), else ``RuntimeError``;
- before every step the env is at the time and the state the shield certified (a reset or a
  step behind the wrapper's back raises ``RuntimeError``).

``info`` keys
-------------
reset: ``shield/reset_certificate`` (1 − b_0), ``shield/certificate``, ``shield/budget`` (b_0),
``shield/certified`` (1 − b_0 ≥ alpha and the synthesis succeeded), ``shield/status``,
``shield/solve_ms``, ``shield/method``.
step: ``shield/certificate`` (1 − b_{t+1}: a lower bound, given everything seen so far, of
the probability that the rest of the episode stays in the tube), ``shield/budget``
(b_{t+1}), ``shield/step_budget`` (b_t, the budget this step's choice had to respect),
``shield/plan_risk`` (exact risk of the chosen plan, ≤ b_t), ``shield/intervened``,
``shield/proposed_action``, ``shield/executed_action`` (when ``executed_action_in_info``),
``shield/solve_ms`` (the whole shield step: solves, exact checks, bookkeeping),
``shield/status``, ``shield/solver``, ``shield/certified``, ``shield/reset_certificate``.

Off-policy learning from the executed action
--------------------------------------------
The env executes ``info["shield/executed_action"]``, not the agent's proposal. SB3 glue lives
in :mod:`agents` (``agents.training.ExecutedActionReplayBuffer`` stores the executed action
for SAC; ``agents.ExecutedActionCallback`` installs it into an existing model).

Vectorised envs: the wrapper is picklable (the shield state is plain arrays and the
problem; solver models live in per-process caches and are rebuilt on first use), so
``DummyVecEnv`` and ``SubprocVecEnv`` both work. SB3's ``DummyVecEnv`` deep-copies every
step's ``infos`` (~30 entries behind a shield, arrays among them): measured, that alone costs
shielded PPO on CWH ~7 points of its throughput ratio; :func:`agents.make_env` steps the envs
without that copy (``agents.envs.fresh_info_dummy_vec_env``).
"""

from __future__ import annotations

import warnings
from typing import Any, Optional

import gymnasium as gym
import numpy as np

from .shields import SHIELD_METHODS, shield_for_env
from .shields.base import Shield
from .shields.registry import choose_method

__all__ = ["ShieldWrapper", "UncertifiedStartWarning", "ModelMismatchWarning", "executed_actions"]


class UncertifiedStartWarning(UserWarning):
    """A reset whose certificate is below alpha (its guarantee is that smaller certificate)."""


class ModelMismatchWarning(UserWarning):
    """The env says it does not move as the shield's model (``env.unwrapped.model_exact`` is
    False, e.g. the obstacle env's ``contacts=True`` scene): the certificate is about the
    model, not about that env."""


def _action_wrappers_below(env: gym.Env):
    """Names of the action-changing wrappers between ``env`` and its base env."""
    out = []
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.ActionWrapper):
            out.append(type(e).__name__)
        e = e.env
    return out


class ShieldWrapper(gym.Wrapper):
    """Shield an :class:`~sreach_gym.envs.base.ReachEnv` (or a wrapper of one).

    Parameters
    ----------
    env : gymnasium.Env
        ``env.unwrapped`` must expose ``problem`` (a :class:`ReachProblem` with a Gaussian
        disturbance and a box input set), ``state``, ``t`` and ``applied_inputs``. Wrappers
        between this one and the base env must not change the action (``ValueError``
        otherwise; put ``RescaleAction`` & co. above the shield).
    method : {None, "chance-open", "chance-affine"}
        The shield family; the class is looked up in
        :data:`~safety_filters.shields.registry.SHIELDS` by (method, kind of env), e.g. on
        ``StochasticObstacles-v0`` "chance-open" is the
        :class:`~safety_filters.shields.ObstacleShield`. ``None`` (default) picks the method
        that certifies ``alpha`` from the env's default starts
        (:func:`~safety_filters.shields.registry.choose_method`: chance-open where it does,
        the affine-feedback shield otherwise); ``info["shield/method"]`` says which.
    alpha : float
        Required reset certificate (``info["shield/certified"]``).
    norm : {"l2", "l1", "linf"}
    weights : (m,) array, optional
        Per-input weights of the norm.
    reset_budget : {"alpha", "plan"}
        b_0 at a certified reset: ``"alpha"`` (default) gives the agent all the slack the
        certificate alpha allows (certificate exactly alpha); ``"plan"`` keeps the reset plan's
        own risk (the tightest certificate, little freedom). See
        :class:`~safety_filters.shields.base.Shield`.
    executed_action_in_info : bool
        Put ``shield/executed_action`` in ``info`` (default True).
    keep_out_alpha, keep_out_steps : float, int
        Rendering of shields that draw overlays (the obstacle shield: the keep-out polytopes of
        Alg. 4 at occupancy level ``keep_out_alpha`` for the next ``keep_out_steps`` steps,
        default 1e-3 and 13 as in §3.7.3). Rendering only: never on the step path.
    override : {"keep-slack", "closest"}
        What an override spends (:class:`~safety_filters.shields.base.Shield`): ``"keep-slack"``
        (default) replaces a proposal no plan within b_t starts with by the closest input among
        plans no riskier than the fallback, keeping the carried slack for later proposals;
        ``"closest"`` by the closest admissible input.
    **shield_kwargs
        Passed to the shield class (``pwa_accuracy``, ``step_pwa_accuracy``, ``match_tol``;
        chance-affine: ``max_input_viol_prob``, ...).
    """

    #: the base env, kept at construction (class defaults: a wrapper unpickled from before they
    #: existed looks the base up and syncs at every step)
    _base = None
    _syncs = True

    def __init__(self, env: gym.Env, method: Optional[str] = None, alpha: float = 0.8, norm: str = "l2",
                 weights=None, reset_budget: str = "alpha", executed_action_in_info: bool = True,
                 keep_out_alpha: float = 1e-3, keep_out_steps: int = 13, override: str = "keep-slack",
                 **shield_kwargs):
        super().__init__(env)
        below = _action_wrappers_below(env)
        if below:
            raise ValueError(
                f"env: {', '.join(below)} changes the action below the ShieldWrapper, so the base env "
                "would not apply the input the shield certified; put it above the ShieldWrapper "
                "(e.g. RescaleAction(ShieldWrapper(env), -1, 1))")
        if method is not None and method not in SHIELD_METHODS:
            raise ValueError(f"method: expected None or one of {SHIELD_METHODS}, got {method!r}")
        if getattr(env.unwrapped, "problem", None) is None:
            raise TypeError("env: the unwrapped env must expose `problem` (a sreach_gym ReachEnv)")
        self.method_choice = None
        if method is None:
            method, self.method_choice = choose_method(env, alpha, risk_model=shield_kwargs.get("risk_model"))
        self.method = method
        self.shield = shield_for_env(env, method, alpha=alpha, norm=norm, weights=weights, reset_budget=reset_budget,
                                     override=override, **shield_kwargs)
        self._warned_uncertified = False
        self._base = env.unwrapped  # the base env (the chain below never changes)
        self._syncs = type(self.shield).sync is not Shield.sync  # the shield reads the env besides its state
        #: the shield is fed measurements (the belief shield), not states
        self._feeds_measurements = self.shield.belief is not None
        #: whether the env moves exactly as the shield's model (envs that know they do not say
        #: so through ``model_exact``); reported at every reset as ``shield/model_exact``
        self.model_exact = bool(getattr(env.unwrapped, "model_exact", True))
        if not self.model_exact:
            warnings.warn(f"ShieldWrapper({self.shield.method}): {type(env.unwrapped).__name__} does not move as "
                          "the shield's model (model_exact is False, e.g. obstacle contacts): its certificates are "
                          "about the model, not about this env", ModelMismatchWarning, stacklevel=2)
        self.executed_action_in_info = bool(executed_action_in_info)
        self.keep_out_alpha = float(keep_out_alpha)
        self.keep_out_steps = int(keep_out_steps)
        if not (0.0 < self.keep_out_alpha <= 1.0):
            raise ValueError(f"keep_out_alpha: expected a probability in (0, 1], got {keep_out_alpha!r}")
        if self.keep_out_steps < 1:
            raise ValueError(f"keep_out_steps: expected a positive integer, got {keep_out_steps!r}")

    @property
    def problem(self):
        return self.env.unwrapped.problem

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        obs, info = self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        info = dict(info)
        self.shield.sync(self.env)
        if self.shield.belief is not None:  # noisy measurements: the belief shield gets y_0, never x_0
            info.update(self.shield.reset(base.measurement, prior_mean=base.prior_mean))
        else:
            info.update(self.shield.reset(base.state))
        info["shield/model_exact"] = self.model_exact
        if not info["shield/certified"]:
            info["shield/uncertified"] = (f"the start is not certified at alpha = {self.shield.alpha}: the "
                                          f"certificate is {info['shield/reset_certificate']:.4g}")
            if not self._warned_uncertified:
                self._warned_uncertified = True
                warnings.warn(f"ShieldWrapper({self.shield.method}): {info['shield/uncertified']} "
                              f"({info['shield/status']}); the guarantee is only that certificate "
                              "(warned once per wrapper)", UncertifiedStartWarning, stacklevel=2)
        return obs, info

    def _state_of(self, base):
        """What the shield is fed: the base env's state without a copy where it offers one
        (``state_view``), or its measurement y_t for a belief shield (``measurement_view``)."""
        if self._feeds_measurements:
            return base.measurement_view
        view = getattr(base, "state_view", None)
        return base.state if view is None else view

    def _check_in_step(self, base) -> None:
        sh = self.shield
        if sh.t is None:
            raise RuntimeError("step: call reset() before step()")
        fed = sh.x if sh.belief is None else sh.y
        if base.t != sh.t or self._state_of(base).tolist() != fed.tolist():
            raise RuntimeError(
                f"ShieldWrapper: the env is at t={base.t} with a state other than the one the shield "
                f"certified at t={sh.t} (was the env reset or stepped behind the wrapper's back?); "
                "call reset() on the ShieldWrapper")

    def _applied(self, base):
        """(number of inputs applied this episode, the last one) of the base env."""
        last = getattr(base, "last_input", False)
        if last is not False:
            return base.t, last
        applied = np.asarray(base.applied_inputs)
        return applied.shape[0], (applied[-1] if applied.size else None)

    def step(self, action: Any):
        base = self._base if self._base is not None else self.env.unwrapped
        self._check_in_step(base)
        sh = self.shield
        u, sinfo = sh.filter(action)
        obs, reward, terminated, truncated, info = self.env.step(u)
        n_applied, last = self._applied(base)
        if n_applied != sh.t + 1 or last is None or last.tolist() != u.tolist():
            raise RuntimeError(
                f"ShieldWrapper: the env applied {last} instead of the shield's input {u}: something "
                "below the shield changed the action")
        if type(info) is not dict:
            info = dict(info)
        info.update(sinfo)  # the env made this dict for this step: it is ours to extend
        if self._syncs:
            sh.sync(self.env)
        info.update(sh.observe(self._state_of(base)))
        if not self.executed_action_in_info:
            info.pop("shield/executed_action", None)
        return obs, reward, terminated, truncated, info

    def render(self):
        """Render the env, with the shield's overlays (e.g. keep-out polytopes) drawn on top of
        the frame when the shield has any — computed only here, never on the step path, and
        never written into the env."""
        base = self.env.unwrapped
        if getattr(base, "render_mode", None) is not None and base.t is not None:
            polys = self.shield.overlays(self.env, alpha=self.keep_out_alpha, steps=self.keep_out_steps)
            if polys and hasattr(base, "render_overlay"):
                return base.render_overlay(polys)
        return self.env.render()


def executed_actions(infos, proposed) -> np.ndarray:
    """Executed actions of a VecEnv step: ``infos[i]["shield/executed_action"]`` or the proposal."""
    out = np.array(proposed, dtype=float, copy=True)
    for i, inf in enumerate(infos):
        if "shield/executed_action" in inf:
            out[i] = inf["shield/executed_action"]
    return out

