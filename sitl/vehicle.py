"""Vehicle physics of the SITL: the emulated autopilot's position loop on top of the plant truth.

The airframe and the stack's inner loops are :class:`companion.plant.Plant` (the same physics the
in-process sim flies): dead time, lag, jerk limit, lean cap, drag, ArduCopter's reference
tracking, the stack's velocity loop, bounded noise and gusts (``PhysicsParams.plant``; without
it the legacy knobs below build a "direct" plant, the emulator as it was). All vehicles of a
world are integrated together (arrays of shape (n, 3), NED, SI).

The Fleet adds what an autopilot does around the plant: the position loop and its limits::

    v_target = kp_on * Kp (p_sp + alt_bias - p) + v_ff     (clipped to the speed limits)

acceleration-only axes (kp_on = kv_on = 0) give the plant ``a_ff`` alone; velocity and position
axes give it ``v_target`` with ``a_ff`` as feed-forward (the stack's own velocity loop closes
it). Ground contact, motors off and frozen vehicles are handled here. Each vehicle's local frame
is its own take-off point (z = 0 is the ground, down positive).
Pure: no sockets and no clocks; the caller passes dt. Randomness (wind, noise) is seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from companion.plant import Plant, PlantParams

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
    plant : the plant truth (:mod:`companion.plant`); when given it replaces ``tau_s``,
        ``jerk_limit_m_s3``, ``delay_s``, ``accel_limit_xy_m_s2``, ``kv_vel*``, the noise and the
        wind fields above (the legacy knobs), see :meth:`plant_params`.
    gust_hold_s : with a white gust (``wind_tau_s == 0``) a new gust is drawn this often (the
        in-process sim draws one per control period).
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
    plant: PlantParams | None = None
    gust_hold_s: float = 0.2

    def plant_params(self) -> PlantParams:
        """The plant truth: ``plant``, else one built from the legacy knobs (a "direct" plant
        with lag, jerk limit, dead time, lean cap, the velocity gain and a gust correlated over
        ``wind_tau_s``)."""
        if self.plant is not None:
            return self.plant
        return PlantParams(
            preset="legacy",
            tau_s=self.tau_s,
            jerk_limit_m_s3=self.jerk_limit_m_s3,
            delay_s=self.delay_s,
            accel_limit_m_s2=self.accel_limit_xy_m_s2,
            kv_vel_per_s=self.kv_vel,
            position_noise_m=self.position_noise_m,
            velocity_noise_m_s=self.velocity_noise_m_s,
            wind_gust_m_s2=self.wind_gust_m_s2,
            wind_tau_s=self.wind_tau_s,
        )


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
    p, v, a : true position, velocity, achieved acceleration (those of ``plant``).
    p_sp, v_ff, a_ff : setpoint: position, velocity (feed-forward or target), acceleration.
    kp_on, kv_on : 0/1 per axis, which loops are closed.
    motors_on : (n,) bool, thrust available (armed); landed : (n,) bool; frozen : (n,) bool.
    plant : the :class:`companion.plant.Plant` (alt_bias_m: each stack's altitude hold offset).
    """

    def __init__(self, n: int, params: PhysicsParams, p0: np.ndarray, v0: np.ndarray):
        self.n = int(n)
        self.params = params
        self.plant_params = params.plant_params()
        self.plant = Plant(
            self.plant_params,
            np.array(p0, dtype=float).reshape(n, 3),
            np.array(v0, dtype=float).reshape(n, 3),
            params.dt_s,
            seed=params.seed,
        )
        self.p_sp = self.p.copy()
        self.v_ff = self.v.copy()
        self.a_ff = np.zeros((n, 3))
        self.kp_on = np.zeros((n, 3))
        self.kv_on = np.ones((n, 3))  # velocity hold at the initial velocity
        self.motors_on = self.p[:, 2] < -0.05
        self.landed = ~self.motors_on
        self.frozen = np.zeros(n, dtype=bool)
        self.same_submode = np.zeros(n, dtype=bool)  # a stack fallback, not a new setpoint type
        self.rng = np.random.default_rng(params.seed)
        self._kp = np.array([params.kp_pos, params.kp_pos, params.kp_pos_z])
        self._gust_age = math.inf

    # the plant owns the true state
    @property
    def p(self) -> np.ndarray:
        return self.plant.p

    @p.setter
    def p(self, value: np.ndarray) -> None:
        self.plant.p = np.asarray(value, dtype=float)

    @property
    def v(self) -> np.ndarray:
        return self.plant.v

    @v.setter
    def v(self, value: np.ndarray) -> None:
        self.plant.v = np.asarray(value, dtype=float)

    @property
    def a(self) -> np.ndarray:
        return self.plant.a

    @property
    def wind(self) -> np.ndarray:
        return self.plant.wind

    # ------------------------------------------------------------------ setpoints (one vehicle)
    def set_target(
        self,
        i: int,
        pos: np.ndarray | None = None,
        vel: np.ndarray | None = None,
        acc: np.ndarray | None = None,
        same_submode: bool = False,
    ) -> None:
        """Per-axis setpoint of vehicle ``i``: NaN entries (or None) mean "not given".

        An axis with a position closes both loops (velocity/acceleration as feed-forward); with a
        velocity only, the velocity loop; with an acceleration only, the command is open-loop.
        An axis with nothing given brakes (velocity zero). ``same_submode``: the stack's own
        fallback within the current guided sub-mode (no re-initialisation of its reference).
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
        self.same_submode[i] = bool(same_submode)

    def brake(self, i: int, same_submode: bool = False) -> None:
        """Velocity zero on every axis (brake), no feed-forward."""
        self.set_target(i, vel=np.zeros(3), same_submode=same_submode)

    def hold_position(self, i: int, pos: np.ndarray | None = None) -> None:
        """Hold ``pos`` (default: the current position)."""
        self.set_target(i, pos=self.p[i].copy() if pos is None else pos)

    # ------------------------------------------------------------------ physics
    def step(self) -> None:
        """Advance every non-frozen vehicle by ``params.dt_s``."""
        P = self.params
        dt = P.dt_s
        plant = self.plant
        p_old, v_old, a_old = plant.p.copy(), plant.v.copy(), plant.a.copy()
        err = self.p_sp - self.p
        # the stack's altitude hold settles off its target, in the air only: armed on the ground
        # a stack idles (PX4's land detector), it does not hop up to its hold error (with a
        # bias upwards the vehicle bounced on the ground, flickered "in air", and PX4's
        # take-off then answered "already flying" and the vehicle auto-disarmed)
        err[:, 2] += np.where(self.landed, 0.0, plant.alt_bias_m)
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
        vel = np.where(self.kv_on > 0, v_t, np.nan)
        acc = self.a_ff.copy()
        # no thrust: free fall in the air, nothing on the ground
        off = ~self.motors_on
        if off.any():
            vel[off] = np.nan
            acc[off] = 0.0
            acc[off, 2] = np.where(self.landed[off], 0.0, GRAVITY_M_S2)
        pp = self.plant_params
        if pp.wind_gust_m_s2 > 0:
            self._gust_age += dt
            if pp.wind_tau_s > 0:
                plant.update_wind(self.rng, dt)
            elif self._gust_age >= P.gust_hold_s - 1e-9:
                plant.update_wind(self.rng, P.gust_hold_s)
                self._gust_age = 0.0
        if (
            max(
                pp.nav_velocity_error_m_s,
                pp.nav_velocity_error_east_m_s,
                pp.nav_position_error_m,
                pp.nav_accel_underread_s,
                pp.nav_accel_underread_east_s,
            )
            > 0
        ):  # in the air only
            plant.nav_error(self.rng, dt, rows=self.motors_on & ~self.landed)
        plant.step(
            acc,
            None if np.isnan(vel).all() else vel,
            reinit=~self.same_submode,
            powered=self.motors_on,
        )
        p_new, v_new, a_new = plant.p, plant.v, plant.a
        # ground contact: z = 0 is the take-off point's ground
        ground = (p_new[:, 2] >= 0.0) & (v_new[:, 2] >= 0.0)
        ground |= self.landed & (plant.u[:, 2] >= -1e-9)
        if ground.any():
            p_new[ground, 2] = 0.0
            v_new[ground] = 0.0
            a_new[ground] = 0.0
            p_new[ground, 0:2] = np.where(
                self.landed[ground, None], p_old[ground, 0:2], p_new[ground, 0:2]
            )
            # forget the stack's inner state on the ground, except while it commands a climb
            # (its command must get through the dead time to lift off)
            plant.reset_rows(ground & (plant.u[:, 2] >= -1e-9))
        landed = ground | (self.landed & (p_new[:, 2] > -0.05))
        fr = self.frozen
        if fr.any():
            p_new[fr], v_new[fr], a_new[fr] = p_old[fr], v_old[fr], a_old[fr]
            landed[fr] = self.landed[fr]
        self.landed = landed

    # ------------------------------------------------------------------ reported state
    def measured(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Reported (p, v) of vehicle ``i``, shapes (3,), with the configured sensor noise
        (normal, clipped at the plant's ``bound_sigma``)."""
        return self.plant.measure(self.rng, i)
