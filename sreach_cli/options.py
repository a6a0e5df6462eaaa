"""Shared defaults and argument checks of the commands (light: imports nothing heavy).

One set of defaults for every command: env :data:`DEFAULT_ENV`, shield :data:`DEFAULT_SHIELD`
(training and evaluation both run behind the chance-open shield unless told ``--shield
none``), seed :data:`DEFAULT_SEED`. A bad value is an argparse error (usage + message, exit
status 2), never a traceback.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
from typing import Any, Dict, Optional

__all__ = [
    "DEFAULT_ENV",
    "DEFAULT_SHIELD",
    "DEFAULT_SEED",
    "SHIELD_CHOICES",
    "positive_int",
    "nonnegative_int",
    "probability",
    "nonnegative_float",
    "unit_interval",
    "json_object",
    "add_shield_arguments",
    "add_action_mode",
    "add_device_argument",
    "check_env_id",
    "check_env_kwargs",
    "env_error_message",
    "check_shield_arguments",
    "shield_from_args",
]

DEFAULT_ENV = "sreach_gym/CwhRendezvous-v0"
DEFAULT_SHIELD = "chance-open"
DEFAULT_SEED = 0
SHIELD_CHOICES = ("none", "auto", "chance-open", "chance-affine")


def _int_at_least(low: int, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return parse


#: argparse type: an integer ≥ 1.
positive_int = _int_at_least(1, "a positive integer")
#: argparse type: an integer ≥ 0.
nonnegative_int = _int_at_least(0, "a non-negative integer")


def _float_where(ok, what: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return parse


#: argparse type: a probability strictly between 0 and 1.
probability = _float_where(lambda v: 0.0 < v < 1.0, "a number in (0, 1)")
#: argparse type: a finite number ≥ 0.
nonnegative_float = _float_where(lambda v: math.isfinite(v) and v >= 0.0, "a finite number >= 0")
#: argparse type: a number in [0, 1].
unit_interval = _float_where(lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


class _StoreShield(argparse.Action):
    """Store ``--shield`` and note that it was given (``args.shield_given``)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.shield_given = True


def json_object(text: str) -> Dict[str, Any]:
    """argparse type: a JSON object, e.g. ``'{"variant": "P2"}'``."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r} ({exc.msg})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object like '{{\"variant\": \"P2\"}}', got {text!r}")
    return value


def add_shield_arguments(ap: argparse.ArgumentParser, default: Optional[str] = DEFAULT_SHIELD, note: str = "") -> None:
    """``--shield``, ``--alpha`` and ``--reset-budget``."""
    shown = "the run's shield, else " + DEFAULT_SHIELD if default is None else default
    ap.add_argument("--shield", default=default, choices=SHIELD_CHOICES, action=_StoreShield,
                    help=f"shield method, or none (default: {shown}; the same default for every command){note}")
    ap.set_defaults(shield_given=False)
    ap.add_argument("--alpha", type=probability, default=None,
                    help="shield safety threshold in (0, 1) (default: ShieldWrapper's)")
    ap.add_argument("--reset-budget", default=None, choices=["plan", "alpha"],
                    help="shield risk budget at reset: the reset plan's risk, or 1 - alpha (default: ShieldWrapper's)")


def add_action_mode(ap: argparse.ArgumentParser, deterministic: bool) -> None:
    """Mutually exclusive ``--deterministic`` / ``--stochastic`` (dest ``deterministic``)."""
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--deterministic", dest="deterministic", action="store_true",
                       help="SB3 policies act with their deterministic (mean) action" + (" (default)" if deterministic else ""))
    group.add_argument("--stochastic", dest="deterministic", action="store_false",
                       help="SB3 policies sample their actions, as in training" + ("" if deterministic else " (default)"))
    ap.set_defaults(deterministic=deterministic)


def add_device_argument(ap: argparse.ArgumentParser) -> None:
    """``--device`` (auto: the GPU when torch sees one)."""
    ap.add_argument("--device", default="auto",
                    help="torch device of the SB3 networks: auto (GPU when present, else CPU), cpu, cuda, cuda:N")


def check_env_id(ap: argparse.ArgumentParser, env_id: str) -> None:
    """``ap.error`` unless ``env_id`` is registered with Gymnasium (after ``import sreach_gym``)."""
    import gymnasium as gym

    import sreach_gym  # noqa: F401  (registers the sreach_gym/... ids)

    if env_id in gym.registry:
        return
    ours = sorted(k for k in gym.registry if k.startswith("sreach_gym/"))
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    ap.error(f"--env: unknown env id {env_id!r}{hint} (this package registers {', '.join(ours)})")


#: What Gymnasium appends to an env constructor's TypeError (dropped from one-line messages).
_GYM_SUFFIX = " was raised from the environment creator"


def env_error_message(env_id: str, exc: BaseException) -> str:
    """One line naming the env: the env's own message (without Gymnasium's suffix), prefixed with
    ``env_id`` unless it already names it."""
    message = str(exc).split(_GYM_SUFFIX)[0]
    return message if message.startswith(env_id) else f"{env_id}: {message}"


def check_env_kwargs(ap: argparse.ArgumentParser, env_id: str, env_kwargs: Dict[str, Any],
                     flag: str = "--env-kwargs") -> None:
    """``ap.error`` (exit 2) unless ``gym.make(env_id, **env_kwargs)`` builds: an unknown keyword
    (the env names the valid ones) or a bad value is a usage error naming the env."""
    import gymnasium as gym

    import sreach_gym  # noqa: F401  (registers the sreach_gym/... ids)

    try:
        gym.make(env_id, **env_kwargs).close()
    except (TypeError, ValueError) as exc:
        ap.error(f"{flag}: {env_error_message(env_id, exc)}")


def check_shield_arguments(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``ap.error`` when shield settings are given together with ``--shield none``."""
    if args.shield == "none":
        given = [flag for flag, v in (("--alpha", args.alpha), ("--reset-budget", args.reset_budget)) if v is not None]
        if given:
            ap.error(f"{' and '.join(given)}: shield settings given with --shield none")


def shield_from_args(method: Optional[str], alpha: Optional[float], reset_budget: Optional[str]) -> Optional[Dict[str, Any]]:
    """ShieldWrapper kwargs from the shield arguments (``None`` for ``none``)."""
    if method in (None, "none"):
        return None
    kw: Dict[str, Any] = {"method": method}
    if alpha is not None:
        kw["alpha"] = alpha
    if reset_budget is not None:
        kw["reset_budget"] = reset_budget
    return kw
