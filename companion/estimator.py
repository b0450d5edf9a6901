"""State estimation: a steady-state Kalman filter per axis on the belief model (issue 10).

Each companion estimates its own belief state ``xi = [p, v, (a), b_1 .. b_L]`` (see
:func:`companion.robust.axis_model`) from the autopilot's noisy position and velocity and the
commands it sent itself. The command buffer ``b`` is known exactly (it is what we sent), the
achieved acceleration ``a`` of a lag is only seen through the velocity. The same class runs in
``formation sim`` and in the companion runtime; peers broadcast their estimates (or nominal
states), never raw measurements.

Model per axis::

    xi+ = A xi + B u + G w,     w ~ N(0, s_w^2)      (gust, an acceleration over the period)
    y   = C xi + n,             n ~ N(0, diag(s_p^2, s_v^2)),  C = [[1, 0, ...], [0, 1, ...]]

The gain is the steady-state one (``scipy.linalg.solve_discrete_are`` on the dual), computed
once. With no measurement noise the filter passes the measured position and velocity through
and predicts the other states from the commands (the Riccati equation is singular there).

``error_sigma`` is the steady-state standard deviation of the a-posteriori error of every
state: the robust design bounds the estimation error by ``kappa`` of them.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from companion.robust import AxisModel

__all__ = ["FilterDesign", "design_filter", "Estimator"]

_MIN_PROCESS_STD = 1e-4  # m/s^2: keeps the Riccati equation well posed without a gust


@dataclass(frozen=True)
class FilterDesign:
    """Gain ``L`` (D, 2) of the steady-state update, the axis model, and ``error_sigma`` (D,)
    the steady-state a-posteriori error standard deviations. ``passthrough`` when the
    measurement is exact (no noise): p and v are taken as measured. ``Q`` (D, D), ``R`` (2, 2)
    the noise covariances the filter was designed for (the time-varying filter uses them)."""

    axis: AxisModel
    L: np.ndarray
    error_sigma: np.ndarray
    passthrough: bool
    Q: np.ndarray | None = None
    R: np.ndarray | None = None


def design_filter(
    axis: AxisModel,
    position_std_m: float,
    velocity_std_m_s: float,
    gust_std_m_s2: float,
    model_error_std_m_s2: float = 0.0,
) -> FilterDesign:
    """Steady-state Kalman gain of one axis (all axes alike). ``model_error_std_m_s2`` adds
    process noise for what the belief model gets wrong (an acceleration, like the gust)."""
    D = axis.dim
    C = np.zeros((2, D))
    C[0, axis.P] = 1.0
    C[1, axis.V] = 1.0
    if position_std_m <= 0.0 and velocity_std_m_s <= 0.0:
        return FilterDesign(axis, C.T.copy(), np.zeros(D), True)
    # a sensor without noise is given a tiny one: the filter then all but passes it through
    r = np.array([max(position_std_m, 1e-6), max(velocity_std_m_s, 1e-6)]) ** 2
    R = np.diag(r)
    q = max(gust_std_m_s2, _MIN_PROCESS_STD) ** 2 + model_error_std_m_s2**2
    Q = q * np.outer(axis.G, axis.G) + 1e-12 * np.eye(D)
    # the command buffer is known exactly: no process noise on it (tiny regularisation only)
    P = solve_discrete_are(axis.A.T, C.T, Q, R)  # a-priori covariance
    S = C @ P @ C.T + R
    L = P @ C.T @ np.linalg.inv(S)
    P_post = (np.eye(D) - L @ C) @ P
    sigma = np.sqrt(np.clip(np.diag(P_post), 0.0, None))
    return FilterDesign(axis, L, sigma, False, Q, R)


class Estimator:
    """Filter of one vehicle, ``n_axes`` axes with the same design.

    ``update(y)`` with the measured ``[p (n); v (n)]`` returns the estimate (D * n,) in the
    LinearModel layout (all positions, all velocities, then each extra state for every axis);
    ``predict(u)`` with the command (n,) sent for the next period. ``reset(x)`` starts from a
    state (extras from the commands in force are kept).

    The filter is the time-varying Kalman filter of the design's noise: it starts from the
    first measurement with the sensor's own covariance (the further states unknown within
    ``extra_std``) and its gain converges to the steady-state one. ``sigma`` is the current
    a-posteriori standard deviation of each state's error (D,): larger than the steady-state
    one just after the start, which is when the scheme must allow for it."""

    def __init__(self, design: FilterDesign, n_axes: int, extra_std: float = 1.0) -> None:
        self.d = design
        self.n = int(n_axes)
        D = design.axis.dim
        self._x = np.zeros((D, self.n))  # per-axis column layout: state index, axis
        self._started = False
        self._extra_std = float(extra_std)
        self._P = np.zeros((D, D))
        ax = design.axis
        self._C = np.zeros((2, D))
        self._C[0, ax.P] = 1.0
        self._C[1, ax.V] = 1.0

    @property
    def state(self) -> np.ndarray:
        """(D * n,) in LinearModel layout: row-major over (state, axis)."""
        return self._x.reshape(-1).copy()

    @property
    def sigma(self) -> np.ndarray:
        """Current a-posteriori error standard deviation of every belief state (D,)."""
        if self.d.passthrough:
            return np.zeros(self.d.axis.dim)
        return np.sqrt(np.clip(np.diag(self._P), 0.0, None))

    def update(self, y: np.ndarray) -> np.ndarray:
        """Measurement update with ``y`` (2 n,) = [p; v]; returns the estimate (D n,)."""
        n = self.n
        y = np.asarray(y, dtype=float).reshape(2, n)
        ax = self.d.axis
        if not self._started or self.d.passthrough:
            self._x[ax.P] = y[0]
            self._x[ax.V] = y[1]
            if not self._started and not self.d.passthrough:
                D = ax.dim
                self._P = np.eye(D) * self._extra_std**2
                self._P[ax.P, :] = self._P[:, ax.P] = 0.0
                self._P[ax.V, :] = self._P[:, ax.V] = 0.0
                self._P[ax.P, ax.P] = self.d.R[0, 0]
                self._P[ax.V, ax.V] = self.d.R[1, 1]
            self._started = True
            return self.state
        C = self._C
        S = C @ self._P @ C.T + self.d.R
        L = self._P @ C.T @ np.linalg.inv(S)
        self._P = (np.eye(ax.dim) - L @ C) @ self._P
        innov = y - self._x[[ax.P, ax.V]]
        self._x = self._x + L @ innov
        return self.state

    def predict(self, u: np.ndarray) -> None:
        """Time update with the command ``u`` (n,) held over the next period."""
        u = np.asarray(u, dtype=float).reshape(self.n)
        ax = self.d.axis
        self._x = ax.A @ self._x + np.outer(ax.B, u)
        if not self.d.passthrough:
            self._P = ax.A @ self._P @ ax.A.T + self.d.Q

    def reset(self, x_pv: np.ndarray) -> None:
        """Start again from ``x_pv`` (2 n,) (positions and velocities); extras are kept."""
        ax = self.d.axis
        y = np.asarray(x_pv, dtype=float).reshape(2, self.n)
        self._x[ax.P] = y[0]
        self._x[ax.V] = y[1]
        self._started = True
