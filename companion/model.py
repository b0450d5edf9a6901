"""Vehicle outer-loop model (1) of Borrelli, Keviczky and Balas.

At the outer level the inner-loop-stabilized vehicle behaves as a linear system whose inputs are
accelerations and whose states are positions and velocities. The default is the per-axis double
integrator, discretized exactly with zero-order hold for period ``Ts``::

    [p; v]+ = [[I, Ts I], [0, I]] [p; v] + [[Ts^2/2 I], [Ts I]] a          (1)

State order is always ``[positions (n_axes); velocities (n_axes)]`` as in the paper, so the named
slices :attr:`LinearModel.pos` and :attr:`LinearModel.vel` are the only place where indices live.
Any other linear (A, B) pair is accepted as the paper says; an optional first-order inner-loop lag
(time constant ``tau``) appends the achieved acceleration to the state for fidelity studies.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

__all__ = ["LinearModel", "double_integrator", "double_integrator_with_lag", "ModelError"]


class ModelError(ValueError):
    """A model that cannot be used: wrong shapes, non-finite entries."""


@dataclass(frozen=True)
class LinearModel:
    """Discrete linear model ``x+ = A x + B u``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    period_s : float
        Sampling period Ts [s].
    n_axes : int
        Number of spatial axes (2 planar north/east, 3 north/east/down).
    name : str
        Human-readable label.

    The first ``n_axes`` states are positions [m, NED], the next ``n_axes`` are velocities
    [m/s, NED]; further states (e.g. the achieved acceleration of a lag model) follow.
    """

    A: np.ndarray
    B: np.ndarray
    period_s: float
    n_axes: int
    name: str = "linear"
    pos: slice = field(init=False)
    vel: slice = field(init=False)

    def __post_init__(self) -> None:
        A = np.array(self.A, dtype=float)
        B = np.array(self.B, dtype=float)
        if B.ndim == 1:
            B = B.reshape(-1, 1)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ModelError(f"A must be square, got shape {A.shape}")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ModelError(f"B must have {A.shape[0]} rows, got shape {B.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            raise ModelError("A and B must be finite")
        if self.n_axes < 1 or 2 * self.n_axes > A.shape[0]:
            raise ModelError(f"n_axes={self.n_axes} does not fit a state of size {A.shape[0]}")
        if not (self.period_s > 0 and np.isfinite(self.period_s)):
            raise ModelError(f"period_s must be positive, got {self.period_s}")
        A.setflags(write=False)
        B.setflags(write=False)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "pos", slice(0, self.n_axes))
        object.__setattr__(self, "vel", slice(self.n_axes, 2 * self.n_axes))

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step of (1). ``x`` shape (n,) or (k, n); ``u`` shape (m,) or (k, m)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        return x @ self.A.T + u @ self.B.T

    def rollout(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """States over a horizon.

        Parameters
        ----------
        x0 : ndarray, shape (n,)
        inputs : ndarray, shape (N, m)

        Returns
        -------
        ndarray, shape (N + 1, n)
            ``x_0 = x0`` and ``x_{k+1} = A x_k + B u_k``.
        """
        inputs = np.atleast_2d(np.asarray(inputs, dtype=float))
        out = np.empty((inputs.shape[0] + 1, self.n_states))
        out[0] = x0
        for k, u in enumerate(inputs):
            out[k + 1] = self.A @ out[k] + self.B @ u
        return out

    def state(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Assemble a state vector (n,) from position and velocity (n_axes,), extra states 0."""
        x = np.zeros(self.n_states)
        x[self.pos] = pos
        x[self.vel] = vel
        return x


def double_integrator(period_s: float, n_axes: int = 3) -> LinearModel:
    """Per-axis double integrator (1), exact zero-order-hold discretization.

    Parameters
    ----------
    period_s : float
        Ts [s].
    n_axes : int
        2 (planar) or 3.

    Returns
    -------
    LinearModel
        A shape (2 n_axes, 2 n_axes), B shape (2 n_axes, n_axes).
    """
    Ts = float(period_s)
    eye = np.eye(n_axes)
    A = np.block([[eye, Ts * eye], [np.zeros((n_axes, n_axes)), eye]])
    B = np.vstack([0.5 * Ts**2 * eye, Ts * eye])
    return LinearModel(A, B, Ts, n_axes, name="double_integrator")


def double_integrator_with_lag(period_s: float, tau_s: float, n_axes: int = 3) -> LinearModel:
    """Double integrator driven through a first-order inner-loop lag ``tau a' = u - a``.

    State ``[p; v; a]`` (3 n_axes,), input the commanded acceleration (n_axes,), discretized
    exactly by the matrix exponential of the continuous-time system.
    """
    if tau_s <= 0:
        return double_integrator(period_s, n_axes)
    n = n_axes
    Z = np.zeros((n, n))
    eye = np.eye(n)
    Ac = np.block([[Z, eye, Z], [Z, Z, eye], [Z, Z, -eye / tau_s]])
    Bc = np.vstack([Z, Z, eye / tau_s])
    M = np.zeros((4 * n, 4 * n))
    M[: 3 * n, : 3 * n] = Ac
    M[: 3 * n, 3 * n :] = Bc
    E = expm(M * period_s)
    return LinearModel(E[: 3 * n, : 3 * n], E[: 3 * n, 3 * n :], period_s, n, name="lagged_di")
