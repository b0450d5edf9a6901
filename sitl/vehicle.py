"""Vehicle physics of the SITL: the outer-loop model (1) behind a first-order inner-loop lag.

All vehicles of a world are integrated together (arrays of shape (n, 3), NED, SI), so that 50
vehicles at 100 Hz cost a handful of numpy operations per tick. Per axis the state is
``[p, v, a]`` with the achieved acceleration ``a`` following the commanded one through
``tau a' = u - a``; it is discretized exactly (matrix exponential, the same as
:func:`companion.model.double_integrator_with_lag`), so with a piecewise-constant command the
trajectory equals the model's rollout at the physics rate.

The command ``u`` comes from one unified per-axis law that covers every setpoint mode of an
autopilot's position controller (P on position, P on velocity, acceleration feed-forward)::

    v_target = kp_on * Kp (p_sp - p) + v_ff         (clipped to the speed limits)
    u        = a_ff + kv_on * Kv (v_target - v)       (clipped to the acceleration limits)

acceleration-only = kp_on = kv_on = 0; velocity = kv_on only; position = both. Each vehicle's
local frame is its own take-off point (z = 0 is the ground, down positive).
Pure: no sockets and no clocks; the caller passes dt. Randomness (wind, noise) is seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

__all__ = ["PhysicsParams", "Fleet", "lag_matrices", "GRAVITY_M_S2"]

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class PhysicsParams:
    """Vehicle dynamics and the emulated autopilot's position controller (SI, NED).

    Parameters
    ----------
    dt_s : physics step [s] (100 Hz default).
    tau_s : inner-loop lag of the achieved acceleration [s]; 0 = ideal double integrator.
    accel_limit_xy_m_s2 : horizontal acceleration capability (norm) [m/s^2].
    accel_limit_z_m_s2 : vertical acceleration capability [m/s^2].
    kp_pos, kp_pos_z : position-loop gains [1/s]; kv_vel, kv_vel_z : velocity-loop gains [1/s].
    speed_limit_xy_m_s, climb_rate_m_s, descent_rate_m_s : limits of the position loop's output.
    wind_gust_m_s2 : std of a random acceleration disturbance (first-order, correlation
        ``wind_tau_s``); 0 = calm.
    position_noise_m, velocity_noise_m_s : std of the noise on reported states.
    seed : seed of every random draw.
    jerk_limit_m_s3 : optional per-axis rate limit on the command before the lag [m/s^3]
        (ArduPilot limits how fast its acceleration target may change); 0 = none.
    delay_s : optional dead time of the command [s], rounded to whole steps; 0 = none.
    With both 0 (the default) the plant is exactly the lagged model (1).
    """

    dt_s: float = 0.01
    tau_s: float = 0.1
    accel_limit_xy_m_s2: float = 5.66
    accel_limit_z_m_s2: float = 4.0
    kp_pos: float = 1.0
    kp_pos_z: float = 1.0
    kv_vel: float = 3.0
    kv_vel_z: float = 4.0
    speed_limit_xy_m_s: float = 10.0
    climb_rate_m_s: float = 1.5
    descent_rate_m_s: float = 1.0
    wind_gust_m_s2: float = 0.0
    wind_tau_s: float = 2.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    seed: int = 0
    jerk_limit_m_s3: float = 0.0  # rate limit on the command (ArduPilot PSC_JERK_XY 5); 0 = none
    delay_s: float = 0.0  # dead time between the command and the lag (ArduPilot ~0.08 s)


def lag_matrices(dt_s: float, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-axis discretization of ``p' = v, v' = a, tau a' = u - a``.

    Returns
    -------
    A : ndarray, shape (3, 3) on ``[p, v, a]``; B : ndarray, shape (3,).
    With ``tau_s == 0`` the achieved acceleration equals the command (``a+ = u``).
    """
    if tau_s <= 0:
        A = np.array([[1.0, dt_s, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
        B = np.array([0.5 * dt_s**2, dt_s, 1.0])
        return A, B
    M = np.zeros((4, 4))
    M[0, 1] = 1.0
    M[1, 2] = 1.0
    M[2, 2] = -1.0 / tau_s
    M[2, 3] = 1.0 / tau_s
    E = expm(M * dt_s)
    return E[:3, :3].copy(), E[:3, 3].copy()


class Fleet:
    """n vehicles integrated together.

    Parameters
    ----------
    n : number of vehicles.
    params : PhysicsParams.
    p0, v0 : ndarray, shape (n, 3): initial local positions [m] and velocities [m/s], NED.

    Attributes (arrays, shape (n, 3) unless noted; read them, change them through the methods)
    p, v, a : true position, velocity, achieved acceleration.
    p_sp, v_ff, a_ff : setpoint: position, velocity (feed-forward or target), acceleration.
    kp_on, kv_on : 0/1 per axis, which loops are closed.
    motors_on : (n,) bool, thrust available (armed); landed : (n,) bool; frozen : (n,) bool.
    """

    def __init__(self, n: int, params: PhysicsParams, p0: np.ndarray, v0: np.ndarray):
        self.n = int(n)
        self.params = params
        self.p = np.array(p0, dtype=float).reshape(n, 3)
        self.v = np.array(v0, dtype=float).reshape(n, 3)
        self.a = np.zeros((n, 3))
        self.p_sp = self.p.copy()
        self.v_ff = self.v.copy()
        self.a_ff = np.zeros((n, 3))
        self.kp_on = np.zeros((n, 3))
        self.kv_on = np.ones((n, 3))  # velocity hold at the initial velocity
        self.motors_on = self.p[:, 2] < -0.05
        self.landed = ~self.motors_on
        self.frozen = np.zeros(n, dtype=bool)
        self.wind = np.zeros((n, 3))
        self.rng = np.random.default_rng(params.seed)
        A, B = lag_matrices(params.dt_s, params.tau_s)
        self._A, self._B = A, B
        self._kp = np.array([params.kp_pos, params.kp_pos, params.kp_pos_z])
        self._kv = np.array([params.kv_vel, params.kv_vel, params.kv_vel_z])
        self._u_prev = np.zeros((n, 3))
        n_delay = int(round(params.delay_s / params.dt_s))
        self._delay_line = [np.zeros((n, 3)) for _ in range(n_delay)]

    # ------------------------------------------------------------------ setpoints (one vehicle)
    def set_target(
        self,
        i: int,
        pos: np.ndarray | None = None,
        vel: np.ndarray | None = None,
        acc: np.ndarray | None = None,
    ) -> None:
        """Per-axis setpoint of vehicle ``i``: NaN entries (or None) mean "not given".

        An axis with a position closes both loops (velocity/acceleration as feed-forward); with a
        velocity only, the velocity loop; with an acceleration only, the command is open-loop.
        An axis with nothing given brakes (velocity zero).
        """
        nan3 = np.full(3, np.nan)
        pos = nan3 if pos is None else np.asarray(pos, dtype=float)
        vel = nan3 if vel is None else np.asarray(vel, dtype=float)
        acc = nan3 if acc is None else np.asarray(acc, dtype=float)
        has_p = np.isfinite(pos)
        has_v = np.isfinite(vel)
        has_a = np.isfinite(acc)
        nothing = ~(has_p | has_v | has_a)
        self.p_sp[i] = np.where(has_p, pos, self.p[i])
        self.v_ff[i] = np.where(has_v, vel, 0.0)
        self.a_ff[i] = np.where(has_a, acc, 0.0)
        self.kp_on[i] = has_p.astype(float)
        self.kv_on[i] = (has_p | has_v | nothing).astype(float)

    def brake(self, i: int) -> None:
        """Velocity zero on every axis (brake), no feed-forward."""
        self.set_target(i, vel=np.zeros(3))

    def hold_position(self, i: int, pos: np.ndarray | None = None) -> None:
        """Hold ``pos`` (default: the current position)."""
        self.set_target(i, pos=self.p[i].copy() if pos is None else pos)

    # ------------------------------------------------------------------ physics
    def step(self) -> None:
        """Advance every non-frozen vehicle by ``params.dt_s``."""
        P = self.params
        dt = P.dt_s
        err = self.p_sp - self.p
        v_t = self.kp_on * self._kp * err + self.v_ff
        # speed limits of the position loop (only where the position loop is closed)
        sp_xy = np.hypot(v_t[:, 0], v_t[:, 1])
        scale = np.where(
            sp_xy > P.speed_limit_xy_m_s, P.speed_limit_xy_m_s / np.maximum(sp_xy, 1e-9), 1.0
        )
        pos_loop = self.kp_on[:, 0] > 0
        v_t[:, 0] = np.where(pos_loop, v_t[:, 0] * scale, v_t[:, 0])
        v_t[:, 1] = np.where(pos_loop, v_t[:, 1] * scale, v_t[:, 1])
        v_t[:, 2] = np.where(
            self.kp_on[:, 2] > 0,
            np.clip(v_t[:, 2], -P.climb_rate_m_s, P.descent_rate_m_s),
            v_t[:, 2],
        )
        u = self.a_ff + self.kv_on * self._kv * (v_t - self.v)
        # acceleration capability: horizontal norm (lean angle), vertical box
        u_xy = np.hypot(u[:, 0], u[:, 1])
        s = np.where(
            u_xy > P.accel_limit_xy_m_s2, P.accel_limit_xy_m_s2 / np.maximum(u_xy, 1e-9), 1.0
        )
        u[:, 0] *= s
        u[:, 1] *= s
        np.clip(u[:, 2], -P.accel_limit_z_m_s2, P.accel_limit_z_m_s2, out=u[:, 2])
        # no thrust: free fall in the air, nothing on the ground
        off = ~self.motors_on
        if off.any():
            u[off] = 0.0
            u[off, 2] = np.where(self.landed[off], 0.0, GRAVITY_M_S2)
        if P.jerk_limit_m_s3 > 0:
            du = P.jerk_limit_m_s3 * dt
            u = self._u_prev + np.clip(u - self._u_prev, -du, du)
            self._u_prev = u.copy()
        if self._delay_line:
            self._delay_line.append(u)
            u = self._delay_line.pop(0)
        A, B = self._A, self._B
        p, v, a = self.p, self.v, self.a
        p_new = A[0, 0] * p + A[0, 1] * v + A[0, 2] * a + B[0] * u
        v_new = A[1, 1] * v + A[1, 2] * a + B[1] * u
        a_new = A[2, 2] * a + B[2] * u
        if P.wind_gust_m_s2 > 0:
            k = math.exp(-dt / P.wind_tau_s)
            self.wind = k * self.wind + math.sqrt(
                1 - k * k
            ) * P.wind_gust_m_s2 * self.rng.standard_normal((self.n, 3))
            p_new += 0.5 * dt * dt * self.wind
            v_new += dt * self.wind
        # ground contact: z = 0 is the take-off point's ground
        ground = (p_new[:, 2] >= 0.0) & (v_new[:, 2] >= 0.0)
        ground |= self.landed & (u[:, 2] >= -1e-9)
        if ground.any():
            p_new[ground, 2] = 0.0
            v_new[ground] = 0.0
            a_new[ground] = 0.0
            p_new[ground, 0:2] = np.where(
                self.landed[ground, None], p[ground, 0:2], p_new[ground, 0:2]
            )
        landed = ground | (self.landed & (p_new[:, 2] > -0.05))
        fr = self.frozen
        if fr.any():
            p_new[fr], v_new[fr], a_new[fr] = p[fr], v[fr], a[fr]
            landed[fr] = self.landed[fr]
        self.p, self.v, self.a = p_new, v_new, a_new
        self.landed = landed

    # ------------------------------------------------------------------ reported state
    def measured(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Reported (p, v) of vehicle ``i``, shapes (3,), with the configured sensor noise."""
        P = self.params
        p, v = self.p[i].copy(), self.v[i].copy()
        if P.position_noise_m > 0:
            p += P.position_noise_m * self.rng.standard_normal(3)
        if P.velocity_noise_m_s > 0:
            v += P.velocity_noise_m_s * self.rng.standard_normal(3)
        return p, v
