"""The one vectorised Monte Carlo simulator (open loop and affine disturbance feedback).

For n sampled disturbance sequences W (n × pN), a controller U = M W + d gives

    X = x0 Āᵀ + U Hᵀ + W Eᵀ          (2.26, one matrix product per term)

so 10^5 trajectories cost three GEMMs, not a Python loop over time. With ``saturate=True``
each u_t is clipped to the input box *before* it enters X; since u_t is a function of W only
(disturbance feedback), the lifted formula stays exact for the saturated closed loop.
Tests, certificate validation and the environments all use this simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import stats

from .validation import as_generator, as_points, as_real_array, as_vector, check_positive_int
from .controller import AffineController

__all__ = ["SimulationResult", "simulate", "binomial_interval"]


def binomial_interval(successes: int, trials: int, confidence: float = 0.95, method: str = "clopper-pearson"):
    """Two-sided confidence interval for a binomial proportion.

    ``method``: ``"clopper-pearson"`` (exact, conservative) or ``"wilson"``.
    """
    if trials <= 0:
        raise ValueError(f"trials: expected a positive count, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes: expected 0 <= successes <= trials, got {successes}")
    a = 1.0 - confidence
    if method == "clopper-pearson":
        lo = 0.0 if successes == 0 else stats.beta.ppf(a / 2, successes, trials - successes + 1)
        hi = 1.0 if successes == trials else stats.beta.ppf(1 - a / 2, successes + 1, trials - successes)
        return float(lo), float(hi)
    if method == "wilson":
        z = stats.norm.ppf(1 - a / 2)
        p = successes / trials
        den = 1 + z * z / trials
        centre = (p + z * z / (2 * trials)) / den
        half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / den
        return float(max(0.0, centre - half)), float(min(1.0, centre + half))
    raise ValueError(f"method: expected 'clopper-pearson' or 'wilson', got {method!r}")


@dataclass
class SimulationResult:
    """Monte Carlo trajectories.

    Attributes
    ----------
    states : (k, N+1, n) array or None
        x_0..x_N per trajectory (``None`` when ``keep_states=False``).
    inputs : (k, N, m) array or None
        Applied inputs (after saturation when requested).
    disturbances : (k, N, p) array or None
    in_tube : (k,) bool array or None
        Whether x_k ∈ T_k for all k (``None`` without a tube).
    input_violation : (k,) bool array
        Whether the controller's unsaturated inputs left 𝒰 at some step.
    """

    states: Optional[np.ndarray]
    inputs: Optional[np.ndarray]
    disturbances: Optional[np.ndarray]
    in_tube: Optional[np.ndarray]
    input_violation: np.ndarray
    n_samples: int

    @property
    def probability(self) -> float:
        """Empirical P{trajectory stays in the tube}."""
        if self.in_tube is None:
            raise ValueError("in_tube: simulate was called without a tube")
        return float(np.mean(self.in_tube))

    @property
    def standard_error(self) -> float:
        p = self.probability
        return float(np.sqrt(max(p * (1 - p), 0.25 / self.n_samples) / self.n_samples))

    def confidence_interval(self, confidence: float = 0.95, method: str = "clopper-pearson"):
        return binomial_interval(int(np.sum(self.in_tube)), self.n_samples, confidence, method)



def simulate(
    system,
    x0,
    horizon: int,
    controller=None,
    *,
    n_samples: int = 1,
    rng=None,
    tube=None,
    saturate: bool = False,
    keep_states: bool = True,
    chunk_size: int = 50_000,
) -> SimulationResult:
    """Simulate ``n_samples`` trajectories of ``system`` over ``horizon`` steps.

    Parameters
    ----------
    system : LinearSystem
    x0 : (n,) array, (n_samples, n) array, or RandomVector
        Initial state(s); a random vector is sampled.
    horizon : int
    controller : AffineController, (mN,) array (open-loop U), or None (zero input)
    n_samples : int
    rng : numpy.random.Generator, int or None
    tube : TargetTube, optional
        When given, ``in_tube`` reports x_k ∈ T_k for k = 0..N.
    saturate : bool
        Clip inputs to the input box (only box input sets are supported).
    keep_states : bool
        ``False`` keeps only the indicators (memory-light; processed in chunks).
    """
    N = system.check_horizon(horizon)
    n_samples = check_positive_int(n_samples, "n_samples")
    rng = as_generator(rng)
    n, m, p = system.state_dim, system.input_dim, system.disturbance_dim
    if tube is not None:
        if tube.dim != n or tube.horizon != N:
            raise ValueError(
                f"tube: expected a tube in R^{n} with horizon {N}, got dim {tube.dim}, horizon {tube.horizon}"
            )

    if controller is None:
        controller = AffineController(None, np.zeros(m * N), m, p)
    elif not isinstance(controller, AffineController):
        controller = AffineController.open_loop(controller, m, p) if m else AffineController(None, np.zeros(0), 0, p)
    if controller.horizon != N and m:
        raise ValueError(f"controller: expected horizon {N}, got {controller.horizon}")

    Abar, H, E = system.lifted(N)
    box = None
    if m and system.input_set is not None:
        box = system.input_set.box_bounds()
        if saturate and box is None:
            raise ValueError("saturate: only box input sets can be saturated by clipping")
        P_in, q_in = system.input_set.A, system.input_set.b
    random_x0 = hasattr(x0, "sample") and hasattr(x0, "mean")
    if not random_x0:
        x0_arr = as_real_array(x0, "x0")
        if x0_arr.ndim == 2:
            if x0_arr.shape[0] != n_samples:
                raise ValueError(f"x0: expected {n_samples} rows (n_samples), got {x0_arr.shape[0]}")
            as_points(x0_arr, "x0", n)
        else:
            x0_arr = as_vector(x0_arr, "x0", dim=n)
    elif x0.dim != n:
        raise ValueError(f"x0: expected a random vector of dimension {n}, got {x0.dim}")

    states_l, inputs_l, dist_l, tube_l, viol_l = [], [], [], [], []
    step = n_samples if keep_states else min(chunk_size, n_samples)
    for start in range(0, n_samples, step):
        k = min(step, n_samples - start)
        if random_x0:
            X0 = x0.sample(k, rng)
        elif x0_arr.ndim == 2:
            X0 = x0_arr[start : start + k]
        else:
            X0 = np.broadcast_to(x0_arr, (k, n))
        if p and system.disturbance is not None:
            W = system.disturbance.sample(k * N, rng).reshape(k, N * p)
        else:
            W = np.zeros((k, N * p))
        U = controller.inputs(W).reshape(k, N * m) if m else np.zeros((k, 0))
        viol = np.zeros(k, dtype=bool)
        if m and system.input_set is not None:
            Ut = U.reshape(k, N, m)
            viol = np.any(Ut @ P_in.T > q_in + 1e-9, axis=(1, 2))
            if saturate:
                U = np.clip(Ut, box[0], box[1]).reshape(k, N * m)
        X = X0 @ Abar.T + W @ E.T
        if m:
            X = X + U @ H.T
        traj = np.concatenate([X0[:, None, :], X.reshape(k, N, n)], axis=1)
        if tube is not None:
            tube_l.append(tube.contains(traj))
        viol_l.append(viol)
        if keep_states:
            states_l.append(traj)
            inputs_l.append(U.reshape(k, N, m))
            dist_l.append(W.reshape(k, N, p))
    cat = lambda lst: np.concatenate(lst, axis=0) if lst else None  # noqa: E731
    return SimulationResult(
        states=cat(states_l),
        inputs=cat(inputs_l),
        disturbances=cat(dist_l),
        in_tube=cat(tube_l),
        input_violation=cat(viol_l),
        n_samples=n_samples,
    )
