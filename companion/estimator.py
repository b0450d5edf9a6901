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
    """Gain ``L`` (D, 2) of the update, the axis model, and ``error_sigma`` (D,) the
    steady-state a-posteriori error standard deviations. ``passthrough`` when the measurement
    is exact (no noise): p and v are taken as measured."""

    axis: AxisModel
    L: np.ndarray
    error_sigma: np.ndarray
    passthrough: bool


def design_filter(
    axis: AxisModel, position_std_m: float, velocity_std_m_s: float, gust_std_m_s2: float
) -> FilterDesign:
    """Steady-state Kalman gain of one axis (all axes alike)."""
    D = axis.dim
    C = np.zeros((2, D))
    C[0, axis.P] = 1.0
    C[1, axis.V] = 1.0
    if position_std_m <= 0.0 and velocity_std_m_s <= 0.0:
        return FilterDesign(axis, C.T.copy(), np.zeros(D), True)
    # a sensor without noise is given a tiny one: the filter then all but passes it through
    r = np.array([max(position_std_m, 1e-6), max(velocity_std_m_s, 1e-6)]) ** 2
    R = np.diag(r)
    q = max(gust_std_m_s2, _MIN_PROCESS_STD) ** 2
    Q = q * np.outer(axis.G, axis.G) + 1e-12 * np.eye(D)
    # the command buffer is known exactly: no process noise on it (tiny regularisation only)
    P = solve_discrete_are(axis.A.T, C.T, Q, R)  # a-priori covariance
    S = C @ P @ C.T + R
    L = P @ C.T @ np.linalg.inv(S)
    P_post = (np.eye(D) - L @ C) @ P
    sigma = np.sqrt(np.clip(np.diag(P_post), 0.0, None))
    return FilterDesign(axis, L, sigma, False)


class Estimator:
    """Filter of one vehicle, ``n_axes`` axes with the same design.

    ``update(y)`` with the measured ``[p (n); v (n)]`` returns the estimate (D * n,) in the
    LinearModel layout (all positions, all velocities, then each extra state for every axis);
    ``predict(u)`` with the command (n,) sent for the next period. ``reset(x)`` starts from a
    state (extras from the commands in force are kept)."""

    def __init__(self, design: FilterDesign, n_axes: int) -> None:
        self.d = design
        self.n = int(n_axes)
        D = design.axis.dim
        self._x = np.zeros((D, self.n))  # per-axis column layout: state index, axis
        self._started = False

    @property
    def state(self) -> np.ndarray:
        """(D * n,) in LinearModel layout: row-major over (state, axis)."""
        return self._x.reshape(-1).copy()

    def update(self, y: np.ndarray) -> np.ndarray:
        """Measurement update with ``y`` (2 n,) = [p; v]; returns the estimate (D n,)."""
        n = self.n
        y = np.asarray(y, dtype=float).reshape(2, n)
        ax = self.d.axis
        if not self._started or self.d.passthrough:
            self._x[ax.P] = y[0]
            self._x[ax.V] = y[1]
            self._started = True
            return self.state
        innov = y - self._x[[ax.P, ax.V]]
        self._x = self._x + self.d.L @ innov
        return self.state

    def predict(self, u: np.ndarray) -> None:
        """Time update with the command ``u`` (n,) held over the next period."""
        u = np.asarray(u, dtype=float).reshape(self.n)
        ax = self.d.axis
        self._x = ax.A @ self._x + np.outer(ax.B, u)

    def reset(self, x_pv: np.ndarray) -> None:
        """Start again from ``x_pv`` (2 n,) (positions and velocities); extras are kept."""
        ax = self.d.axis
        y = np.asarray(x_pv, dtype=float).reshape(2, self.n)
        self._x[ax.P] = y[0]
        self._x[ax.V] = y[1]
        self._started = True
