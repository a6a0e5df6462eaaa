"""SB3 callbacks: shield and safety metrics during training, and learning from executed actions.

:class:`ShieldMetricsCallback` reads the per-step shield keys (``shield/certificate``: the
running certificate 1 − b_t; ``shield/budget``, ``shield/intervened``, ``shield/solve_ms``)
and the per-episode summary written by
:class:`agents.envs.EpisodeStats` (episode cost, reset certificate, interventions) from the
``infos`` of the ``VecEnv`` and

- records rolling means with ``self.logger.record`` under ``shield/...`` and ``safety/...``
  (they reach every output format of the model's SB3 logger; with a ``log_dir`` the callback
  makes sure that logger writes CSV to ``log_dir/progress.csv`` and TensorBoard events to
  ``log_dir``), and
- appends one row per finished episode to its own CSV file (``log_dir/episodes.csv``), the
  data behind learning curves.

It works with and without a shield (the shield columns are then empty). It pickles without
the model, its env or the rollout locals (only its episode rows and rolling windows), so it
never inflates a saved model.

:class:`ExecutedActionCallback` makes an off-policy model learn from the shield's executed
action by converting its replay buffer into an
:class:`~agents.buffers.ExecutedActionReplayBuffer` (one mechanism, SB3's supported buffer
interface; :func:`agents.train` passes ``replay_buffer_class`` directly instead).
"""

from __future__ import annotations

import csv
import math
import os
from collections import deque
from typing import Any, Deque, Dict, List, Optional

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from .buffers import ExecutedActionReplayBuffer
from .envs import EPISODE_INFO_KEYS
from .penalties import EPISODE_PENALTY_KEY, PENALTY_KEY
from .training import episode_violated

#: The per-episode CSV :class:`ShieldMetricsCallback` writes into its ``log_dir``.
EPISODES_FILE = "episodes.csv"

__all__ = [
    "rolling",
    "read_episodes",
    "ShieldMetricsCallback",
    "ExecutedActionCallback",
    "TqdmProgressCallback",
    "EPISODE_CSV_FIELDS",
    "tensorboard_available",
]

#: Columns of the per-episode CSV written by :class:`ShieldMetricsCallback`.
EPISODE_CSV_FIELDS = ("timesteps", "env", "return", "length") + EPISODE_INFO_KEYS + (EPISODE_PENALTY_KEY,)


def tensorboard_available() -> bool:
    """Whether SB3's TensorBoard output format can be used (``tensorboard`` importable)."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        return False
    return True


def _finite_mean(values) -> float:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(vals)) if vals else float("nan")


class ShieldMetricsCallback(BaseCallback):
    """Log shield and safety metrics (rolling windows) and a per-episode CSV.

    Parameters
    ----------
    log_dir : str, optional
        Folder for ``episodes.csv`` (and ``progress.csv`` / TensorBoard events when the
        model's logger does not write them yet); ``None``: no files (logger records only).
    window : int
        Number of recent episodes in the rolling means (SB3's ``stats_window_size``
        default is 100).
    step_window : int
        Number of recent steps in the per-step means (certificate, intervention rate,
        solve time).
    verbose : int

    Notes
    -----
    Two certificates are logged, with different meanings:

    - ``safety/reset_certificate`` — **the episode's guarantee**: the mean over recent
      episodes of 1 − b_0, the reset budget (with ``reset_budget="alpha"`` exactly α for a
      certified start). P{an episode leaves the tube} ≤ b_0; compare it with
      ``safety/safety_rate``.
    - ``shield/certificate`` — **the running certificate**: the mean over recent *steps* of
      1 − b_t, the lower bound, given everything seen up to step t, that the *rest* of the
      episode stays in the tube (1 at t = N). It rises above the reset certificate as an
      episode survives (risk already passed is no longer counted) and falls as the agent
      spends budget, so it is not the episode's guarantee.

    Logged keys: ``shield/certificate`` (above), ``shield/budget`` (mean risk budget b_t
    left), ``shield/intervention_rate``, ``shield/solve_ms``, ``safety/episode_return``,
    ``safety/episode_cost``, ``safety/safety_rate`` (fraction of recent episodes that stayed
    in the tube; training actions are sampled, so this is the safety of the *stochastic*
    policy), ``safety/reset_certificate`` (above), ``safety/success_rate``, and the
    training-time safety of *all* episodes so far, ``safety/training_violations`` (episodes
    that left the tube, or had a cost in cost mode: :func:`agents.training.episode_violated`)
    and ``safety/training_violation_rate`` (that count over the finished episodes; behind a
    certified shield it stays within the mean reset budget, 1 − α, up to sampling error:
    :func:`agents.training.training_safety`); with an
    intervention penalty
    (:class:`agents.penalties.InterventionPenalty`) also the penalty paid,
    ``shield/penalty_per_step`` (mean over recent steps) and ``safety/episode_penalty`` (mean
    over recent episodes; the ``episode_penalty`` CSV column). The values are dumped once more at the end of training, so the
    last rollout reaches CSV and TensorBoard too.

    Attributes
    ----------
    episodes : list of dict
        Every finished episode's row (the CSV rows), also kept in memory.
    violations : int
        How many of ``episodes`` left the tube (counted from those rows).
    """

    def __init__(self, log_dir: Optional[str] = None, window: int = 100, step_window: int = 1000, verbose: int = 0):
        super().__init__(verbose)
        self.log_dir = log_dir
        self.window = int(window)
        self.episodes: List[Dict[str, Any]] = []
        self.violations = 0
        self._ep: Deque[Dict[str, Any]] = deque(maxlen=self.window)
        self._cert: Deque[float] = deque(maxlen=int(step_window))
        self._budget: Deque[float] = deque(maxlen=int(step_window))
        self._interv: Deque[float] = deque(maxlen=int(step_window))
        self._ms: Deque[float] = deque(maxlen=int(step_window))
        self._penalty: Deque[float] = deque(maxlen=int(step_window))
        self._file = None
        self._writer = None

    #: Attributes never pickled: the model, its env and logger, the rollout locals, open files.
    _TRANSIENT = ("model", "locals", "globals", "parent", "_file", "_writer")

    def __getstate__(self) -> Dict[str, Any]:
        state = self.__dict__.copy()
        for key in self._TRANSIENT:
            state.pop(key, None)
        return state

    def __setstate__(self, state: Dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._file = None
        self._writer = None

    # -------------------------------------------------------------- lifecycle
    def _ensure_formats(self) -> None:
        """CSV always, TensorBoard when installed: add the missing output formats to the
        model's logger (an SB3 ``Logger`` keeps a plain list of writers)."""
        from stable_baselines3.common.logger import CSVOutputFormat, TensorBoardOutputFormat

        formats = getattr(self.logger, "output_formats", None)
        if formats is None:
            return
        if not any(isinstance(f, CSVOutputFormat) for f in formats):
            formats.append(CSVOutputFormat(os.path.join(self.log_dir, "progress.csv")))
        if not any(isinstance(f, TensorBoardOutputFormat) for f in formats):
            formats.append(TensorBoardOutputFormat(self.log_dir))

    def _on_training_start(self) -> None:
        if self.log_dir is not None and self._writer is None:
            os.makedirs(self.log_dir, exist_ok=True)
            self._ensure_formats()
            self._file = open(os.path.join(self.log_dir, EPISODES_FILE), "w", newline="")
            self._writer = csv.DictWriter(self._file, fieldnames=EPISODE_CSV_FIELDS)
            self._writer.writeheader()

    def _on_training_end(self) -> None:
        self._record()
        self.logger.dump(self.num_timesteps)
        if self._file is not None:
            self._file.close()
            self._file = None
            self._writer = None

    # -------------------------------------------------------------- per step
    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        dones = self.locals.get("dones", np.zeros(len(infos), dtype=bool))
        for i, info in enumerate(infos):
            if "shield/certificate" in info:
                self._cert.append(float(info["shield/certificate"]))
                if info.get("shield/budget") is not None:
                    self._budget.append(float(info["shield/budget"]))
                self._interv.append(float(bool(info.get("shield/intervened", False))))
                ms = info.get("shield/solve_ms")
                if ms is not None:
                    self._ms.append(float(ms))
            if PENALTY_KEY in info:
                self._penalty.append(float(info[PENALTY_KEY]))
            if dones[i] and "episode_cost" in info:
                ep = info.get("episode", {})
                row = {"timesteps": self.num_timesteps, "env": i, "return": ep.get("r"), "length": ep.get("l")}
                row.update({k: info.get(k) for k in EPISODE_INFO_KEYS + (EPISODE_PENALTY_KEY,)})
                self.episodes.append(row)
                self.violations += episode_violated(row)
                self._ep.append(row)
                if self._writer is not None:
                    self._writer.writerow({k: ("" if v is None or (isinstance(v, float) and math.isnan(v)) else v)
                                           for k, v in row.items()})
        return True

    def _on_rollout_end(self) -> None:
        self._record()
        if self._file is not None:
            self._file.flush()

    def _record(self) -> None:
        if self._cert:
            self.logger.record("shield/certificate", float(np.mean(self._cert)))  # running: 1 - b_t
            self.logger.record("shield/intervention_rate", float(np.mean(self._interv)))
        if self._budget:
            self.logger.record("shield/budget", float(np.mean(self._budget)))
        if self._ms:
            self.logger.record("shield/solve_ms", float(np.mean(self._ms)))
        if self._penalty:
            self.logger.record("shield/penalty_per_step", float(np.mean(self._penalty)))
        if self._ep:
            self.logger.record("safety/episode_return", _finite_mean(r["return"] for r in self._ep))
            self.logger.record("safety/episode_cost", _finite_mean(r["episode_cost"] for r in self._ep))
            self.logger.record("safety/safety_rate", _finite_mean(r["episode_safe"] for r in self._ep))
            self.logger.record("safety/success_rate", _finite_mean(r["is_success"] for r in self._ep))
            paid = _finite_mean(r[EPISODE_PENALTY_KEY] for r in self._ep)
            if math.isfinite(paid):
                self.logger.record("safety/episode_penalty", paid)
            cert = _finite_mean(r["reset_certificate"] for r in self._ep)
            if math.isfinite(cert):
                self.logger.record("safety/reset_certificate", cert)  # the guarantee: 1 - b_0
        if self.episodes:  # all episodes so far, not the window
            self.logger.record("safety/training_violations", self.violations)
            self.logger.record("safety/training_violation_rate", self.violations / len(self.episodes))


class ExecutedActionCallback(BaseCallback):
    """Make an off-policy SB3 model store the shield's executed action in its replay buffer.

    At the start of training the model's ``ReplayBuffer`` is converted in place (contents
    kept) into an :class:`~agents.buffers.ExecutedActionReplayBuffer`, which replaces each
    stored proposal with the executed action (``info["agent/executed_action"]``, else the
    shield's ``info["shield/executed_action"]``), scaled as SB3 scales stored actions; the
    model's ``replay_buffer_class`` is updated too. Equivalent to constructing the model with
    ``replay_buffer_class=ExecutedActionReplayBuffer``, for a model built elsewhere:

    >>> model = SAC("MlpPolicy", ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0")))
    >>> model.learn(1000, callback=ExecutedActionCallback())

    On-policy algorithms (PPO, A2C) must learn from their proposals (their policy gradient
    uses log π(proposal | x)); they have no replay buffer and are refused.

    Raises
    ------
    TypeError
        At the start of training, when the model has no replay buffer or its buffer is not a
        plain ``ReplayBuffer``.
    """

    def _on_training_start(self) -> None:
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is None:
            raise TypeError(
                f"ExecutedActionCallback: expected an off-policy model with a replay buffer (SAC, TD3, DDPG), "
                f"got {type(self.model).__name__}; on-policy algorithms learn from their proposals"
            )
        self.model.replay_buffer = ExecutedActionReplayBuffer.from_buffer(buffer)
        self.model.replay_buffer_class = ExecutedActionReplayBuffer

    def _on_step(self) -> bool:
        return True


class TqdmProgressCallback(BaseCallback):
    """A plain tqdm progress bar over timesteps.

    SB3's own ``progress_bar=True`` needs ``rich`` as well as tqdm; this one needs tqdm only.

    Parameters
    ----------
    total_timesteps : int
    desc : str
    """

    def __init__(self, total_timesteps: int, desc: str = "training", verbose: int = 0):
        super().__init__(verbose)
        self.total = int(total_timesteps)
        self.desc = desc
        self._bar = None
        self._last = 0

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=self.total, desc=self.desc, unit="step", leave=False)
        self._last = self.num_timesteps

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.update(self.num_timesteps - self._last)
            self._last = self.num_timesteps
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def rolling(x, w: int) -> np.ndarray:
    """Trailing mean over the last ``w`` values (fewer at the start), NaNs skipped."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    c = np.cumsum(np.insert(np.where(ok, x, 0.0), 0, 0.0))
    n = np.cumsum(np.insert(ok.astype(float), 0, 0.0))
    hi = np.arange(1, x.size + 1)
    lo = np.maximum(0, hi - int(w))
    count = n[hi] - n[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (c[hi] - c[lo]) / count, np.nan)



def read_episodes(run_dir: str) -> List[Dict[str, float]]:
    """The rows of ``run_dir/episodes.csv`` (:class:`ShieldMetricsCallback`'s) as floats (empty
    cells → NaN); ``[]`` if missing."""
    import csv

    def number(v) -> float:
        try:
            return float(v)
        except (TypeError, ValueError):
            return float("nan")

    path = os.path.join(run_dir, EPISODES_FILE)
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return [{k: number(v) for k, v in row.items()} for row in csv.DictReader(f)]
