r"""Noisy measurements: the measurement model y = C x + v and its Kalman belief.

A :class:`MeasurementModel` says how a state is seen: y_t = C x_t + v_t with v_t ~ N(0, R)
i.i.d., independent of the disturbances and of the start, and a Gaussian start
x_0 ~ N(x̄_0, P_0) (x̄_0 drawn by the env as before, P_0 the *prior covariance*).

A :class:`KalmanBelief` is that model on a :class:`~sreach_gym.models.ReachProblem`'s system:
with Gaussian disturbances, the law of x_t given the measurements y_0..y_t and the applied
inputs is exactly N(x̂_t, P_t) (the Kalman filter), and P_t does not depend on the data — it is
computed once per horizon (:attr:`KalmanBelief.covariances`). Per step the belief costs two small
matrix–vector products:

.. math::

    \hat x^-_{t+1} = A_t \hat x_t + B_t u_t + F_t \mu_w, \qquad
    \hat x_{t+1} = \hat x^-_{t+1} + K_{t+1}(y_{t+1} - C \hat x^-_{t+1}),

    P^-_{t+1} = A_t P_t A_t^\top + F_t \Sigma_w F_t^\top, \quad
    K = P^- C^\top (C P^- C^\top + R)^{-1}, \quad P_{t+1} = (I - K C) P^- (I - K C)^\top + K R K^\top

(Joseph's form: symmetric and PSD in floating point), with x̂_0 = x̄_0 + K_0(y_0 − C x̄_0) from the
prior N(x̄_0, P_0).
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np

from .validation import as_matrix, as_vector, check_finite, psd_factor

__all__ = ["MeasurementModel", "KalmanBelief"]


def _noise_covariance(noise, q: Optional[int], name: str) -> np.ndarray:
    """A covariance from per-coordinate standard deviations (scalar or 1-D) or a matrix."""
    arr = np.asarray(noise, dtype=float) if not np.iscomplexobj(np.asarray(noise)) else None
    if arr is None:
        raise TypeError(f"{name}: expected real numbers, got a complex array")
    if arr.ndim <= 1:
        sd = np.broadcast_to(arr, (q,)) if (arr.ndim == 0 and q is not None) else arr.reshape(-1)
        if q is not None and sd.size != q:
            raise ValueError(f"{name}: expected {q} standard deviations (one per measured coordinate), got {sd.size}")
        if not (np.all(np.isfinite(sd)) and np.all(sd > 0)):
            raise ValueError(f"{name}: expected positive finite standard deviations, got {sd.tolist()!r}")
        return np.diag(np.asarray(sd, dtype=float) ** 2)
    R = as_matrix(arr, name)
    if R.shape[0] != R.shape[1] or (q is not None and R.shape[0] != q):
        raise ValueError(f"{name}: expected a ({q}, {q}) covariance matrix, got shape {R.shape}")
    R, S, _ = psd_factor(R, name)
    if S.shape[1] < R.shape[0]:
        raise ValueError(f"{name}: expected a positive definite covariance (every measured coordinate noisy; "
                         "a noise-free measurement of a coordinate makes it part of an exactly observed state)")
    return R


class MeasurementModel:
    """y = C x + v, v ~ N(0, R), and the prior covariance P_0 of a Gaussian start.

    Parameters
    ----------
    noise : float, (q,) array or (q, q) array
        The measurement noise: standard deviations per measured coordinate (a scalar: the same
        for every coordinate) or the covariance matrix R (positive definite).
    state_dim : int
        n.
    matrix : (q, n) array, optional
        C (default the identity: every state coordinate measured).
    initial_cov : float, (n,) array or (n, n) array, optional
        P_0: a covariance matrix, per-coordinate standard deviations, or 0 (the start known
        exactly). Default ``C⁺ R C⁺ᵀ`` (R itself when C = I): the start is known about as well as
        one measurement tells it.
    """

    def __init__(self, noise, state_dim: int, matrix=None, initial_cov=None):
        n = int(state_dim)
        if matrix is None:
            C = np.eye(n)
        else:
            C = as_matrix(matrix, "observation_matrix")
            if C.ndim != 2 or C.shape[1] != n or C.shape[0] < 1:
                raise ValueError(f"observation_matrix: expected a (q, {n}) matrix (q >= 1 measured "
                                 f"combinations of the {n} state coordinates), got shape {C.shape}")
            check_finite(C, "observation_matrix", "the matrix")
        q = C.shape[0]
        self.n, self.q = n, q
        self.C = C
        self.R = _noise_covariance(noise, q, "observation_noise")
        self.R_factor = np.linalg.cholesky(self.R)
        if initial_cov is None:
            Cp = np.linalg.pinv(C)
            P0 = Cp @ self.R @ Cp.T
            P0 = 0.5 * (P0 + P0.T)
        elif np.ndim(initial_cov) == 0 and float(initial_cov) == 0.0:
            P0 = np.zeros((n, n))
        elif np.ndim(initial_cov) <= 1:
            sd = np.broadcast_to(np.asarray(initial_cov, dtype=float), (n,)) if np.ndim(initial_cov) == 0 \
                else as_vector(initial_cov, "initial_cov", dim=n)
            if not (np.all(np.isfinite(sd)) and np.all(sd >= 0)):
                raise ValueError(f"initial_cov: expected non-negative standard deviations, got {np.asarray(sd).tolist()}")
            P0 = np.diag(np.asarray(sd, dtype=float) ** 2)
        else:
            P0 = as_matrix(initial_cov, "initial_cov")
            if P0.shape != (n, n):
                raise ValueError(f"initial_cov: expected an ({n}, {n}) covariance matrix, got shape {P0.shape}")
            P0 = psd_factor(P0, "initial_cov")[0]
        self.P0 = P0
        self.P0_factor = psd_factor(P0, "initial_cov", strict=False)[1]
        for a in (self.C, self.R, self.R_factor, self.P0, self.P0_factor):
            a.setflags(write=False)

    def sample_noise(self, k: int, rng) -> np.ndarray:
        """(k, q) draws of v (one block of standard normals from ``rng``)."""
        return rng.standard_normal((k, self.q)) @ self.R_factor.T

    def sample_start(self, mean, rng) -> np.ndarray:
        """x_0 = x̄_0 + e, e ~ N(0, P_0) (no draw when P_0 = 0)."""
        r = self.P0_factor.shape[1]
        if r == 0:
            return np.array(mean, dtype=float)
        return np.asarray(mean, dtype=float) + self.P0_factor @ rng.standard_normal(r)

    def describe(self) -> dict:
        """Plain numbers for reports (run.json): C, the noise's standard deviations, P_0's."""
        return {"observation_matrix": self.C.tolist(), "observation_std": np.sqrt(np.diag(self.R)).tolist(),
                "initial_std": np.sqrt(np.diag(self.P0)).tolist()}

    def __repr__(self) -> str:
        sd = np.sqrt(np.diag(self.R))
        return f"MeasurementModel(q={self.q}, n={self.n}, noise std={np.array2string(sd, precision=3)})"


class KalmanBelief:
    """The Kalman filter of a :class:`MeasurementModel` on a linear system (module docstring).

    Parameters
    ----------
    system : LinearSystem
        Its disturbance must be Gaussian (or absent): only then is N(x̂_t, P_t) the law of x_t
        given the measurements (for another law the filter is the best *linear* estimate, and its
        error is not Gaussian given the data — no certificate could rest on it).
    measurement : MeasurementModel
    horizon : int

    Attributes
    ----------
    covariances : list of (n, n) arrays
        P_0..P_N, the belief covariances after each measurement (data-independent).
    gains : list of (n, q) arrays
        K_0..K_N.
    """

    def __init__(self, system, measurement: MeasurementModel, horizon: int):
        dist = system.disturbance
        if dist is not None and not bool(getattr(dist, "is_gaussian", False)):
            raise ValueError(
                f"observation_noise: the belief needs a Gaussian disturbance (got {type(dist).__name__}): with "
                "another law the Kalman estimate is only the best linear one and its error is not Gaussian given "
                "the measurements, so no certificate rests on it")
        if measurement.n != system.state_dim:
            raise ValueError(f"measurement: expected a model of {system.state_dim} state coordinates, "
                             f"got {measurement.n}")
        self.system, self.measurement, self.N = system, measurement, int(horizon)
        n, C, R = system.state_dim, measurement.C, measurement.R
        self._A = [np.asarray(system.state_matrix(k), float) for k in range(self.N)]
        self._B = [np.asarray(system.input_matrix(k), float) for k in range(self.N)]
        F = [np.asarray(system.disturbance_matrix(k), float) for k in range(self.N)]
        if dist is None:
            self._Fmu = [np.zeros(n) for _ in range(self.N)]
            Q = [np.zeros((n, n)) for _ in range(self.N)]
        else:
            mu, cov = np.asarray(dist.mean, float), np.asarray(dist.cov, float)
            self._Fmu = [Fk @ mu for Fk in F]
            Q = [Fk @ cov @ Fk.T for Fk in F]
        I = np.eye(n)
        covs: List[np.ndarray] = []
        gains: List[np.ndarray] = []
        P_prior = measurement.P0
        for k in range(self.N + 1):
            if k:
                A = self._A[k - 1]
                P_prior = A @ covs[-1] @ A.T + Q[k - 1]
                P_prior = 0.5 * (P_prior + P_prior.T)
            S = C @ P_prior @ C.T + R
            K = np.linalg.solve(S, C @ P_prior).T  # P⁻Cᵀ S⁻¹ (S symmetric)
            IKC = I - K @ C
            P = IKC @ P_prior @ IKC.T + K @ R @ K.T  # Joseph's form
            P = 0.5 * (P + P.T)
            check_finite(P, "observation_noise", "the belief covariance")
            gains.append(K)
            covs.append(P)
        for a in covs + gains:
            a.setflags(write=False)
        self.covariances, self.gains = covs, gains
        self._C = C

    def start(self, prior_mean, y0) -> np.ndarray:
        """x̂_0 = x̄_0 + K_0 (y_0 − C x̄_0)."""
        xbar = np.asarray(prior_mean, dtype=float)
        return xbar + self.gains[0] @ (y0 - self._C @ xbar)

    def step(self, t: int, xhat, u, y_next) -> np.ndarray:
        """x̂_{t+1} from x̂_t, the applied u_t and y_{t+1}."""
        pred = self._A[t] @ xhat
        pred += self._B[t] @ u
        pred += self._Fmu[t]
        innov = y_next - self._C @ pred
        pred += self.gains[t + 1] @ innov
        return pred

    def row_sigmas(self, t: int, G) -> np.ndarray:
        """σ_i = √(g_iᵀ P_t g_i) of the rows G x at time t under the belief (their margins are
        h − G x̂_t)."""
        return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", G, self.covariances[t], G), 0.0))
