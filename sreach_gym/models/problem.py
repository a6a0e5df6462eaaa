"""``ReachProblem``: a stochastic system plus a target tube — the object every method takes.

It owns the one data path of DESIGN.md: lifted matrices X = Ā x0 + H U + E W (2.26), the
stacked tube constraints G X ≤ h (times 1..N), and the lifted input constraints P U ≤ q.
All are computed once and cached, so certifiers and shields only ever change x0.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from .validation import as_vector
from .system import LinearSystem
from .tube import TargetTube

__all__ = ["ReachProblem"]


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

    def __repr__(self) -> str:
        return (
            f"ReachProblem({self.name!r}, n={self.state_dim}, m={self.input_dim}, "
            f"horizon={self.horizon})"
        )
