"""The dissertation's reference problems as ``ReachProblem`` factories.

Every constant is the one printed in the seed (§5.8) or, where the seed follows SReachTools,
SReachTools' convention (so published numbers can be compared). Each factory takes keyword
arguments for the variants used in the literature.

- :func:`cwh` — spacecraft rendezvous (§5.8.2), 4-D or 6-D Clohessy–Wiltshire–Hill.
- :func:`anesthesia` — three-compartment Propofol model (§5.8.4, (5.26)).
- :func:`dubins` — Dubins vehicle with a known turn-rate sequence, LTV (5.24).
- :func:`chain_of_integrators` — n-dimensional integrator chain (5.21).
- :func:`double_integrator` — the 2-D chain of §5.8.1 (Fig. 5.4–5.5) with SReachTools variants.

Every factory checks its keywords: an unknown one raises ``TypeError`` naming it, the close
matches and the valid keywords (:func:`check_keywords`, the rule ``sreach_point`` applies to
method options), never a silent default.
"""

from __future__ import annotations

import difflib
import functools
import inspect
import math
from typing import Callable, Iterable, Optional, Sequence, TypeVar

import numpy as np

from .polytope import Polytope
from .problem import ReachProblem
from .random_vectors import Gaussian
from .system import LinearSystem, c2d
from .tube import TargetTube

__all__ = [
    "check_keywords",
    "strict_keywords",
    "keyword_names",
    "CWH_CONSTANTS",
    "cwh_continuous",
    "cwh",
    "anesthesia",
    "dubins",
    "dubins_nominal_trajectory",
    "chain_of_integrators",
    "chain_of_integrators_matrices",
    "double_integrator",
]

_F = TypeVar("_F", bound=Callable)


def check_keywords(where: str, given: Iterable[str], valid: Iterable[str]) -> None:
    """Refuse keywords that ``where`` does not take.

    Parameters
    ----------
    where : str
        What takes the keywords (a function, an env id), the start of the message.
    given : iterable of str
        The keywords passed.
    valid : iterable of str
        The keywords accepted.

    Raises
    ------
    TypeError
        When a given keyword is not valid: the message names the unknown keywords, the
        closest valid ones and every valid keyword, e.g. ``"cwh: unknown keyword(s)
        ['horizn'] (did you mean 'horizon'?); valid keywords: ['dim', 'horizon', ...]"``.
    """
    valid = sorted(set(valid))
    unknown = sorted(set(given) - set(valid))
    if not unknown:
        return
    close = [m for name in unknown for m in difflib.get_close_matches(name, valid, n=1)]
    hint = f" (did you mean {', '.join(repr(m) for m in close)}?)" if close else ""
    raise TypeError(f"{where}: unknown keyword(s) {unknown}{hint}; valid keywords: {valid}")


def keyword_names(fn: Callable) -> tuple:
    """The names ``fn`` accepts as keywords (positional-or-keyword and keyword-only)."""
    params = inspect.signature(fn).parameters.values()
    return tuple(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def strict_keywords(fn: _F) -> _F:
    """``fn`` that refuses unknown keywords with :func:`check_keywords`' ``TypeError`` (Python's
    own error names the keyword but not the valid ones)."""
    names = keyword_names(fn)

    @functools.wraps(fn)
    def checked(*args, **kwargs):
        check_keywords(fn.__name__, kwargs, names)
        return fn(*args, **kwargs)

    return checked  # type: ignore[return-value]


#: SReachTools' ``CwhSystemParameters`` defaults (§5.8.2).
CWH_CONSTANTS = dict(
    sampling_time=20.0,  # s
    orbital_radius=850.0 + 6378.1,  # km
    grav_constant=6.673e-11,
    celestial_mass=5.9472e24,  # kg
    chief_mass=300.0,  # kg (the deputy's mass in the force-to-acceleration map)
)


@strict_keywords
def cwh_continuous(
    *,
    sampling_time: float = CWH_CONSTANTS["sampling_time"],
    orbital_radius: float = CWH_CONSTANTS["orbital_radius"],
    grav_constant: float = CWH_CONSTANTS["grav_constant"],
    celestial_mass: float = CWH_CONSTANTS["celestial_mass"],
    chief_mass: float = CWH_CONSTANTS["chief_mass"],
):
    """Continuous-time 6-D CWH model (5.22) with z = [x, y, z, ẋ, ẏ, ż], u = [F_x, F_y, F_z].

    The keywords are :data:`CWH_CONSTANTS` (``sampling_time`` is accepted for symmetry with
    :func:`cwh` and unused here). Returns ``(Ac, Bc, omega)``; μ = G·M/1000³ km³/s²,
    ω = sqrt(μ / R³).
    """
    mu = grav_constant * celestial_mass / 1000.0**3
    omega = math.sqrt(mu / orbital_radius**3)
    Ac = np.zeros((6, 6))
    Ac[0:3, 3:6] = np.eye(3)
    Ac[3, 0] = 3 * omega**2
    Ac[3, 4] = 2 * omega
    Ac[4, 3] = -2 * omega
    Ac[5, 2] = -(omega**2)
    Bc = np.vstack([np.zeros((3, 3)), np.eye(3) / chief_mass])
    return Ac, Bc, omega


@strict_keywords
def cwh(
    dim: int = 4,
    variant: str = "P1",
    u_max: Optional[float] = None,
    horizon: int = 5,
    noise_cov=None,
    y_max: float = 2.0,
    *,
    sampling_time: float = CWH_CONSTANTS["sampling_time"],
    orbital_radius: float = CWH_CONSTANTS["orbital_radius"],
    grav_constant: float = CWH_CONSTANTS["grav_constant"],
    celestial_mass: float = CWH_CONSTANTS["celestial_mass"],
    chief_mass: float = CWH_CONSTANTS["chief_mass"],
) -> ReachProblem:
    """Spacecraft rendezvous (§5.8.2) with SReachTools' conventions.

    State z = [x, y, ẋ, ẏ] (``dim=4``) or [x, y, z, ẋ, ẏ, ż] (``dim=6``); input the thrust
    (N). Exact zero-order-hold discretisation of (5.22) with T_s = 20 s. Disturbance
    w ~ N(0, diag(1e-4, 1e-4, 5e-8, 5e-8)) (6-D: 1e-4 on positions, 5e-8 on velocities).
    Input set 𝒰 = [−u_M, u_M]^{m}.

    Safe set (line-of-sight cone opening toward negative y): x + y ≤ 0, −x + y ≤ 0,
    y ≥ −y_max, ``|ẋ|, |ẏ| ≤ 5 u_M``; in 6-D also ``|z| ≤ −y`` and ``|ż| ≤ 5 u_M``.
    Target (docking) box ``|x| ≤ 0.1``, −0.1 ≤ y ≤ 0, ``|ẋ|, |ẏ| ≤ 0.01`` (6-D:
    ``|z| ≤ 0.1, |ż| ≤ 0.01``).
    Tube = reach-avoid(safe, target, N).

    ``variant``: ``"P1"`` (u_M = 0.1, verified with zero initial velocity) or ``"P2"``
    (u_M = 0.01, initial velocity 0.01); ``u_max`` overrides u_M. ``sampling_time``,
    ``orbital_radius``, ``grav_constant``, ``celestial_mass`` and ``chief_mass`` override
    :data:`CWH_CONSTANTS`.
    """
    if dim not in (4, 6):
        raise ValueError(f"dim: expected 4 or 6, got {dim!r}")
    if variant not in ("P1", "P2"):
        raise ValueError(f"variant: expected 'P1' or 'P2', got {variant!r}")
    uM = float(u_max if u_max is not None else (0.1 if variant == "P1" else 0.01))
    if not uM > 0:
        raise ValueError(f"u_max: expected a positive number, got {u_max!r}")
    Ac, Bc, _ = cwh_continuous(orbital_radius=orbital_radius, grav_constant=grav_constant,
                               celestial_mass=celestial_mass, chief_mass=chief_mass)
    A6, B6, _ = c2d(Ac, Bc, sampling_time)
    if dim == 4:
        idx = [0, 1, 3, 4]
        A = A6[np.ix_(idx, idx)]
        B = B6[np.ix_(idx, [0, 1])]
        default_cov = np.diag([1e-4, 1e-4, 5e-8, 5e-8])
        vmax = 5 * uM
        safe = Polytope(
            np.array(
                [
                    [1, 1, 0, 0],
                    [-1, 1, 0, 0],
                    [0, -1, 0, 0],
                    [0, 0, 1, 0],
                    [0, 0, -1, 0],
                    [0, 0, 0, 1],
                    [0, 0, 0, -1],
                ],
                dtype=float,
            ),
            np.array([0, 0, y_max, vmax, vmax, vmax, vmax], dtype=float),
        )
        target = Polytope.box([-0.1, -0.1, -0.01, -0.01], [0.1, 0.0, 0.01, 0.01])
    else:
        A, B = A6, B6
        default_cov = np.diag([1e-4, 1e-4, 1e-4, 5e-8, 5e-8, 5e-8])
        vmax = 5 * uM
        rows = [
            [1, 1, 0, 0, 0, 0],
            [-1, 1, 0, 0, 0, 0],
            [0, 1, 1, 0, 0, 0],
            [0, 1, -1, 0, 0, 0],
            [0, -1, 0, 0, 0, 0],
        ]
        rhs = [0, 0, 0, 0, y_max]
        for j in (3, 4, 5):
            e = np.zeros(6)
            e[j] = 1
            rows += [e, -e]
            rhs += [vmax, vmax]
        safe = Polytope(np.array(rows, dtype=float), np.array(rhs, dtype=float))
        target = Polytope.box(
            [-0.1, -0.1, -0.1, -0.01, -0.01, -0.01], [0.1, 0.0, 0.1, 0.01, 0.01, 0.01]
        )
    m = B.shape[1]
    U = Polytope.box(-uM * np.ones(m), uM * np.ones(m))
    cov = default_cov if noise_cov is None else np.asarray(noise_cov, dtype=float)
    system = LinearSystem(A, B, input_set=U, disturbance=Gaussian(np.zeros(dim), cov))
    tube = TargetTube.reach_avoid(safe, target, horizon)
    return ReachProblem(system, tube, name=f"cwh-{dim}d-{variant}")


#: (5.26): A, B of the discretised Paedfusor three-compartment model (T_s = 20 s).
ANESTHESIA_A = np.array(
    [[0.8192, 0.03412, 0.01265], [0.01646, 0.9822, 0.0001], [0.0009, 0.00002, 0.9989]]
)
ANESTHESIA_B = np.array([[0.01883], [0.0002], [0.00001]])


@strict_keywords
def anesthesia(
    horizon: int = 5,
    tube: str = "viability",
    noise: str = "seed",
    noise_cov=None,
    u_max: float = 7.0,
) -> ReachProblem:
    """Automated anesthesia delivery (§5.8.4).

    x_{k+1} = A x_k + B u_k + ω_k with A, B of (5.26), u ∈ [0, 7] mg/min.

    ``noise="seed"``: ω_k ~ N(0, C), C = 1e-3 I_3 (``noise_cov`` overrides C).
    ``noise="arch"``: the ARCH-COMP variant, a scalar N(0, 5) disturbance entering through B.

    Safe set 1 ≤ z1 ≤ 6, 0 ≤ z2 ≤ 10, 0 ≤ z3 ≤ 10; target 4 ≤ z1 ≤ 6, 8 ≤ z2, z3 ≤ 10.
    ``tube="viability"`` (the seed's verification over N = 5) or ``"reach-avoid"``.
    """
    safe = Polytope.box([1.0, 0.0, 0.0], [6.0, 10.0, 10.0])
    target = Polytope.box([4.0, 8.0, 8.0], [6.0, 10.0, 10.0])
    U = Polytope.box([0.0], [float(u_max)])
    if noise == "seed":
        cov = 1e-3 * np.eye(3) if noise_cov is None else noise_cov
        system = LinearSystem(ANESTHESIA_A, ANESTHESIA_B, input_set=U, disturbance=Gaussian(np.zeros(3), cov))
    elif noise == "arch":
        cov = np.array([[5.0]]) if noise_cov is None else noise_cov
        system = LinearSystem(
            ANESTHESIA_A, ANESTHESIA_B, input_set=U, disturbance=Gaussian(np.zeros(1), cov), F=ANESTHESIA_B
        )
    else:
        raise ValueError(f"noise: expected 'seed' or 'arch', got {noise!r}")
    if tube == "viability":
        tt = TargetTube.viability(safe, horizon)
    elif tube == "reach-avoid":
        tt = TargetTube.reach_avoid(safe, target, horizon)
    else:
        raise ValueError(f"tube: expected 'viability' or 'reach-avoid', got {tube!r}")
    return ReachProblem(system, tt, name=f"anesthesia-{tube}-{noise}")


def _dubins_headings(horizon, sampling_time, turn_rate, theta0):
    omegas = np.broadcast_to(np.asarray(turn_rate, dtype=float), (horizon,))
    if not np.all(np.isfinite(omegas)):
        raise ValueError("turn_rate: expected finite numbers")
    # θ_k = θ_0 + T_s Σ_{i<k} ω_i                                            (5.24)
    return theta0 + sampling_time * np.concatenate([[0.0], np.cumsum(omegas)])[:horizon]


@strict_keywords
def dubins_nominal_trajectory(
    horizon: int = 50,
    sampling_time: float = 0.1,
    turn_rate=0.5,
    theta0: float = math.pi / 4,
    speed: float = 20.0 / 3.0,
    start=(0.0, 0.0),
) -> np.ndarray:
    """Centres c_0..c_N of the tube: (5.24) without noise at constant speed ``speed``."""
    theta = _dubins_headings(horizon, sampling_time, turn_rate, theta0)
    steps = sampling_time * speed * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    return np.vstack([np.asarray(start, dtype=float), np.asarray(start, dtype=float) + np.cumsum(steps, axis=0)])


@strict_keywords
def dubins(
    horizon: int = 50,
    sampling_time: float = 0.1,
    turn_rate=0.5,
    theta0: float = math.pi / 4,
    u_max: float = 10.0,
    nominal_speed: Optional[float] = None,
    half_width=None,
    decay: float = 100.0,
    width: float = 0.5,
    noise_cov=None,
) -> ReachProblem:
    """Dubins vehicle with a known turn-rate sequence (§5.8.3, (5.24)), an LTV system.

    x_{k+1} = x_k + T_s [cos θ_k; sin θ_k] u_k + η_k, u_k ∈ [0, u_max], η_k ~ N(0, 1e-3 I_2),
    θ_k = θ_0 + T_s Σ_{i<k} ω_i with ω_k = 0.5, θ_0 = π/4, T_s = 0.1, N = 50.
    Tube T_k = Box(c_k, 0.5 exp(−k/100)) around the nominal trajectory c_k (constant speed
    ``nominal_speed``, from c_0 = 0).

    The seed prints "v = 10, u_max = 2v/3", under which the nominal trajectory outruns every
    admissible input (the tube becomes infeasible after three steps); SReachTools' example
    (``dubinsSReachPointGauss.m``) uses u_max = 10 and a nominal speed of (2/3)·u_max. We
    follow the feasible reading: ``u_max = 10``, ``nominal_speed = 2 u_max / 3`` by default.
    ``half_width`` may be a callable k ↦ half-width (overrides ``width``/``decay``).
    """
    N = int(horizon)
    if N < 1:
        raise ValueError(f"horizon: expected a positive integer, got {horizon!r}")
    v = 2.0 * u_max / 3.0 if nominal_speed is None else float(nominal_speed)
    theta = _dubins_headings(N, sampling_time, turn_rate, theta0)
    Bs = [sampling_time * np.array([[math.cos(t)], [math.sin(t)]]) for t in theta]
    As = [np.eye(2)] * N
    cov = 1e-3 * np.eye(2) if noise_cov is None else noise_cov
    system = LinearSystem(As, Bs, input_set=Polytope.box([0.0], [float(u_max)]), disturbance=Gaussian(np.zeros(2), cov))
    centres = dubins_nominal_trajectory(N, sampling_time, turn_rate, theta0, v)
    hw = half_width if callable(half_width) else (lambda k: width * math.exp(-k / decay))
    sets = [Polytope.box(c - hw(k), c + hw(k)) for k, c in enumerate(centres)]
    return ReachProblem(system, TargetTube(sets), name="dubins")


@strict_keywords
def chain_of_integrators_matrices(n: int, sampling_time: float = 0.1):
    """A, B of (5.21): A_ij = T^{j-i}/(j-i)! (j ≥ i), B_i = T^{n-i}/(n-i)! (0-based i)."""
    if int(n) != n or n < 1:
        raise ValueError(f"n: expected a positive integer, got {n!r}")
    n = int(n)
    T = float(sampling_time)
    A = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            A[i, j] = T ** (j - i) / math.factorial(j - i)
    B = np.array([[T ** (n - i) / math.factorial(n - i)] for i in range(n)])
    return A, B


@strict_keywords
def chain_of_integrators(
    n: int = 2,
    horizon: int = 5,
    sampling_time: float = 0.1,
    u_max: float = 1.0,
    noise_var: float = 0.01,
    safe_bound: Optional[float] = None,
    target_bound: Optional[float] = None,
    tube: str = "reach-avoid",
) -> ReachProblem:
    """Chain of integrators (5.21), u ∈ [−u_max, u_max], w ~ N(0, noise_var · I_n).

    Defaults follow §5.8.1: for n = 2, T_i = [−1, 1]², T_N = [−0.5, 0.5]²; for n ≥ 3 (the
    40-D study and ARCH-COMP), T_i = [−10, 10]^n, T_N = [−8, 8]^n. ``tube="viability"``
    uses the safe box for every step.
    """
    A, B = chain_of_integrators_matrices(n, sampling_time)
    n = A.shape[0]
    sb = (1.0 if n == 2 else 10.0) if safe_bound is None else float(safe_bound)
    tb = (0.5 if n == 2 else 8.0) if target_bound is None else float(target_bound)
    system = LinearSystem(
        A,
        B,
        input_set=Polytope.box([-float(u_max)], [float(u_max)]),
        disturbance=Gaussian(np.zeros(n), noise_var * np.eye(n)),
    )
    safe = Polytope.box(-sb * np.ones(n), sb * np.ones(n))
    if tube == "reach-avoid":
        tt = TargetTube.reach_avoid(safe, Polytope.box(-tb * np.ones(n), tb * np.ones(n)), horizon)
    elif tube == "viability":
        tt = TargetTube.viability(safe, horizon)
    else:
        raise ValueError(f"tube: expected 'reach-avoid' or 'viability', got {tube!r}")
    return ReachProblem(system, tt, name=f"chain-of-integrators-{n}d")


@strict_keywords
def double_integrator(
    horizon: int = 5,
    sampling_time: float = 0.1,
    u_max: float = 1.0,
    noise_var: float = 0.01,
    safe_bound: float = 1.0,
    target_bound: Optional[float] = 0.5,
    tube: str = "reach-avoid",
) -> ReachProblem:
    """2-D double integrator of §5.8.1 (Fig. 5.4–5.5, Table 5.2): x_{k+1} = [[1, T], [0, 1]] x_k
    + [T²/2; T] u_k + w_k, u ∈ [−1, 1], w ~ N(0, 0.01 I), N = 5, T_i = [−1, 1]²,
    T_N = [−0.5, 0.5]².

    SReachTools' unit-test variant: ``double_integrator(horizon=6, sampling_time=0.25,
    u_max=0.1, noise_var=5e-3, tube="viability")``.
    """
    p = chain_of_integrators(
        2,
        horizon=horizon,
        sampling_time=sampling_time,
        u_max=u_max,
        noise_var=noise_var,
        safe_bound=safe_bound,
        target_bound=target_bound if target_bound is not None else safe_bound,
        tube=tube,
    )
    p.name = "double-integrator"
    return p
