"""Plant truth: what a vehicle and its autopilot really do with a setpoint (sim and SITL).

One pure, vectorized model flown by both the in-process sim (:mod:`companion.team`) and the SITL
emulator (:mod:`sitl.vehicle`), so the two fly the same physics. The controller's belief lives
elsewhere (``[model]``); this module is the truth it does not see exactly.

Per vehicle and axis (arrays of shape (nv, n_axes), SI, NED; axes 0 and 1 are horizontal)::

    command --> [structure] --> u --> lean cap --> dead time d --> lag tau --> a
    p' = v,   v' = a - drag v - c |v_h| v_h + w      (w: wind gust, bypasses the lag)

``structure`` is where the stacks differ:

``"direct"`` (PX4 offboard, the ideal plant)
    acceleration-only setpoints are open-loop feed-forward ``u = a_sp`` (optionally rate-limited
    by ``jerk_limit_m_s3``); a velocity setpoint closes a PI velocity loop with the acceleration
    as feed-forward: ``u = a_ff + kv (v_sp - v) + ki int(v_sp - v)``.
``"reference"`` (ArduCopter GUIDED, AC_PosControl)
    the setpoint drives a kinematic reference ``(p_r, v_r, a_r)``: an acceleration setpoint is
    reached by ``a_r`` at the jerk limit (horizontal norm), a velocity setpoint through a
    square-root shaper bounded by ``brake_accel_m_s2`` and the jerk limit; ``p_r, v_r`` integrate
    ``a_r``. The vehicle tracks the reference with the stack's own PID,
    ``u = a_r + kv (v_r + kp (p_r - p) - v) + ki int(...)``. That is why ``afx = 0`` holds the
    speed, and why a team flight's commanded-to-measured acceleration looks like a 0.2 s lag
    although a step shows 0.08 s dead time and 0.03 s lag. Changing between acceleration and
    velocity setpoints re-initialises the reference at the measured state with ``a_r = 0`` and
    the integrator at the last output (as ``init_xy_controller`` does).

The linear part is discretized exactly (zero-order hold, matrix exponential); a dead time that is
not a whole number of steps is split into two sub-intervals, so it is exact for a command held
over each step. With the ``"ideal"`` preset the update is literally ``x A' + u B'`` with
:func:`companion.model.double_integrator`'s matrices, and with only ``tau_s`` set it is
:func:`companion.model.double_integrator_with_lag`'s: old sim results stay bit-identical.

Random terms and their BOUND convention (the robust constraints are derived from these bounds):
every random number is a standard normal draw clipped to ``[-bound_sigma, bound_sigma]``
(default 3, i.e. 99.73 % of draws unchanged; the stream of the generator is the same as an
unclipped draw). So per axis

* measurement noise: ``|p_meas - p| <= bound_sigma * position_noise_m``,
  ``|v_meas - v| <= bound_sigma * velocity_noise_m_s``;
* wind gust: a first-order (Ornstein-Uhlenbeck) acceleration with std ``wind_gust_m_s2`` and
  correlation time ``wind_tau_s`` (0 = white, a new draw at every :meth:`Plant.update_wind`),
  whose *state* is clipped, so ``|w| <= bound_sigma * wind_gust_m_s2`` at all times;
* navigation error: the stack flies and reports its own state *estimate* (PX4's EKF2 on SIH's
  noisy IMU and GNSS), whose horizontal velocity is off the truth by ``e``: a smooth, critically
  damped second-order Gauss-Markov process (autocorrelation ``(1 + t / tau) exp(-t / tau)``) of
  std ``nav_velocity_error_m_s`` north and ``nav_velocity_error_east_m_s`` east and time
  constant ``nav_velocity_error_tau_s`` (:meth:`Plant.nav_error`, its state clipped). The
  plant's state *is* the estimate (what LOCAL_POSITION_NED says and the stack's loops
  regulate), so each change of ``e`` moves the state's velocity: a velocity loop pulls the
  estimate back (and the truth away), an open-loop acceleration leaves the offset. The state's
  position moves with the *true* velocity ``v - e``: a GNSS-aided estimate's position stays
  near the truth instead of integrating its own velocity error, so the reported position drifts
  away from the integral of the reported velocity (by 0.5-0.6 m north and 0.8-1 m east over 5 s
  on real PX4 SIH, docs/plants.md). The estimate's position is also off by a second smooth
  error (``nav_position_error_m``, the same kind of process with time constant
  ``nav_position_error_tau_s``), whose changes move the state's position. A fraction
  ``nav_error_shared`` of each error's variance is common to every vehicle: SIH seeds its sensor
  noise with a fixed ``srand(1234)``, so instances booted together fly near-identical noise.
  On top of that zero-mean error the estimate under-reads each change of velocity for a while:
  per horizontal axis it is off by ``-K (g * a)(t)``, ``a`` the true acceleration and ``g`` the
  unit-area Erlang kernel of order 3 and scale ``nav_accel_underread_tau_s`` (three cascaded
  first-order lags), ``K = nav_accel_underread_s`` north and ``nav_accel_underread_east_s``
  east. A velocity step dv leaves an error of ``-K g(t) dv`` that peaks ``2 tau`` later at
  ``-0.27 K dv / tau`` and is gone after about ``8 tau``; it moves the state like the random
  error (the velocity by its change, the position with the truth). On PX4 SIH it is EKF2's
  (docs/plants.md, "PX4's state estimate"): after the staging turn north its north velocity
  reads 0.1 m/s below the truth for 8 s, its pitch estimate being nose-up and its
  accelerometer-bias estimate not cancelling it;
* altitude hold error: a constant per-vehicle offset of the stack's own altitude hold, magnitude
  uniform in ``alt_hold_error_m = (lo, hi)``, random sign: ``|bias| <= hi``.

:meth:`PlantParams.bounds` returns these per-axis worst cases. Pure: no clocks, no sockets; every
draw comes from a generator the caller passes (or the ``seed`` given to :class:`Plant`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import expm

from companion.model import double_integrator, double_integrator_with_lag

__all__ = ["PlantParams", "Plant", "PRESETS", "preset", "core_matrices"]

STRUCTURES = ("direct", "reference")
UNDERREAD_ORDER = 3  # cascaded lags of the estimate's acceleration under-read
SETPOINT_MODES = ("accel", "velocity_ff")


@dataclass(frozen=True)
class PlantParams:
    """What the plant is (truth). SI units; see the module docstring for the structure.

    Parameters
    ----------
    preset : name of the preset these values came from (informational).
    structure : "direct" (PX4, ideal) or "reference" (ArduCopter GUIDED reference tracking).
    delay_s : dead time between the stack's command and the airframe [s].
    tau_s : first-order lag of the achieved acceleration [s]; 0 = none.
    jerk_limit_m_s3 : rate limit of the acceleration target (horizontal norm, z separately)
        [m/s^3]; 0 = none. In "reference" it shapes ``a_r``; in "direct" the command.
    accel_limit_m_s2 : lean cap, horizontal norm of the command [m/s^2]; inf = none.
    drag_per_s : linear drag ``v' = a - drag v`` [1/s]; 0 = none.
    drag_quad_per_m : quadratic drag ``v' = a - c |v_h| v_h`` on the horizontal velocity [1/m]
        (applied like the gust, explicitly over each step); 0 = none.
    kp_pos_per_s : position gain of the "reference" tracking loop [1/s].
    kv_vel_per_s : velocity-loop P gain [1/s] (velocity setpoints; "reference" tracking).
    ki_vel_per_s2 : velocity-loop I gain [1/s^2].
    brake_accel_m_s2 : acceleration bound of the "reference" velocity shaper (WPNAV_ACCEL) [m/s^2].
    alt_hold_error_m : (lo, hi) magnitude range of the per-vehicle altitude hold offset [m].
    climb_bias_m_s2 : vertical acceleration the stack adds with acceleration-only setpoints
        (thrust model error; NED, negative = climbs) [m/s^2].
    position_noise_m, velocity_noise_m_s : std of the measurement noise, per axis.
    wind_gust_m_s2 : std of the gust acceleration, per axis; wind_tau_s its correlation time [s].
    nav_velocity_error_m_s, nav_velocity_error_east_m_s : std [m/s] of the north and east
        velocity error of the stack's state estimate, which its loops regulate and its
        LOCAL_POSITION_NED reports (module docstring); 0 = none.
    nav_velocity_error_tau_s : its time constant [s] (critically damped second order).
    nav_position_error_m, nav_position_error_tau_s : std [m] and time constant [s] of the
        estimate's horizontal position error, a critically damped second-order Gauss-Markov
        process (smooth: it moves the reported position a little per step, not in white jumps).
    nav_error_shared : fraction in [0, 1] of both errors' variance common to every vehicle.
    nav_accel_underread_s, nav_accel_underread_east_s : gain K [s] of the estimate's transient
        under-read of the true acceleration, north and east (module docstring); 0 = none.
    nav_accel_underread_tau_s : scale [s] of its order-3 Erlang kernel.
    bound_sigma : every random draw is clipped at this many standard deviations.
    setpoint_mode : how the companion commands this stack: "accel" (acceleration-only
        setpoints) or "velocity_ff" (the plan's velocity with its acceleration as feed-forward).
        The physics is the same; the sim (:func:`companion.team.run_team`) flies this mode.
    """

    preset: str = "ideal"
    structure: str = "direct"
    delay_s: float = 0.0
    tau_s: float = 0.0
    jerk_limit_m_s3: float = 0.0
    accel_limit_m_s2: float = math.inf
    drag_per_s: float = 0.0
    drag_quad_per_m: float = 0.0
    kp_pos_per_s: float = 1.0
    kv_vel_per_s: float = 2.0
    ki_vel_per_s2: float = 0.0
    brake_accel_m_s2: float = 2.5
    alt_hold_error_m: tuple[float, float] = (0.0, 0.0)
    climb_bias_m_s2: float = 0.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    wind_gust_m_s2: float = 0.0
    wind_tau_s: float = 0.0
    nav_velocity_error_m_s: float = 0.0
    nav_velocity_error_east_m_s: float = 0.0
    nav_velocity_error_tau_s: float = 0.0
    nav_position_error_m: float = 0.0
    nav_position_error_tau_s: float = 0.0
    nav_error_shared: float = 0.0
    nav_accel_underread_s: float = 0.0
    nav_accel_underread_east_s: float = 0.0
    nav_accel_underread_tau_s: float = 3.0
    bound_sigma: float = 3.0
    setpoint_mode: str = "accel"

    def __post_init__(self) -> None:
        if self.structure not in STRUCTURES:
            raise ValueError(f"PlantParams.structure: expected one of {STRUCTURES}")
        if self.setpoint_mode not in SETPOINT_MODES:
            raise ValueError(f"PlantParams.setpoint_mode: expected one of {SETPOINT_MODES}")
        for name in (
            "delay_s",
            "tau_s",
            "jerk_limit_m_s3",
            "drag_per_s",
            "drag_quad_per_m",
            "kp_pos_per_s",
            "kv_vel_per_s",
            "ki_vel_per_s2",
            "position_noise_m",
            "velocity_noise_m_s",
            "wind_gust_m_s2",
            "wind_tau_s",
            "nav_velocity_error_m_s",
            "nav_velocity_error_east_m_s",
            "nav_velocity_error_tau_s",
            "nav_position_error_m",
            "nav_position_error_tau_s",
            "nav_error_shared",
            "nav_accel_underread_s",
            "nav_accel_underread_east_s",
            "nav_accel_underread_tau_s",
        ):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
                raise ValueError(f"PlantParams.{name}: expected a finite number >= 0, got {val!r}")
        for name in ("accel_limit_m_s2", "brake_accel_m_s2", "bound_sigma"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and val > 0 and not math.isnan(val)):
                raise ValueError(f"PlantParams.{name}: expected a number > 0, got {val!r}")
        if self.nav_error_shared > 1.0:
            raise ValueError(
                f"PlantParams.nav_error_shared: expected a fraction in [0, 1], got "
                f"{self.nav_error_shared!r}"
            )
        if (
            max(self.nav_accel_underread_s, self.nav_accel_underread_east_s) > 0
            and not self.nav_accel_underread_tau_s > 0
        ):
            raise ValueError(
                "PlantParams.nav_accel_underread_tau_s: expected a number > 0 with an "
                "acceleration under-read"
            )
        if not math.isfinite(self.climb_bias_m_s2):
            raise ValueError("PlantParams.climb_bias_m_s2: expected a finite number")
        lo, hi = self.alt_hold_error_m
        if not (0.0 <= lo <= hi < math.inf):
            raise ValueError(
                f"PlantParams.alt_hold_error_m: expected (lo, hi) with 0 <= lo <= hi, got "
                f"{self.alt_hold_error_m!r}"
            )

    @property
    def is_ideal(self) -> bool:
        """True when the plant is exactly the double integrator (noise and wind aside)."""
        return (
            self.structure == "direct"
            and self.delay_s == 0
            and self.tau_s == 0
            and self.jerk_limit_m_s3 == 0
            and self.drag_per_s == 0
            and self.drag_quad_per_m == 0
            and math.isinf(self.accel_limit_m_s2)
            and self.climb_bias_m_s2 == 0
        )

    def bounds(self) -> dict[str, float]:
        """Per-axis worst-case magnitudes of every random term (see the module docstring)."""
        c = self.bound_sigma
        return {
            "position_noise_m": c * self.position_noise_m,
            "velocity_noise_m_s": c * self.velocity_noise_m_s,
            "wind_gust_m_s2": c * self.wind_gust_m_s2,
            "alt_hold_error_m": float(self.alt_hold_error_m[1]),
        }

    def with_(self, **changes) -> PlantParams:
        """A copy with ``changes`` (``dataclasses.replace``)."""
        return replace(self, **changes)


# Identified by tools/fit_stacks.py from ../shared/stack_responses (docs/plants.md).
PRESETS: dict[str, PlantParams] = {
    "ideal": PlantParams(preset="ideal"),
    "arducopter-4.5": PlantParams(
        preset="arducopter-4.5",
        structure="reference",
        delay_s=0.0,
        tau_s=0.102,
        jerk_limit_m_s3=5.29,
        accel_limit_m_s2=9.80665 * math.tan(math.radians(30.0)),  # ANGLE_MAX 30 deg
        drag_per_s=0.224,
        drag_quad_per_m=0.0337,
        kp_pos_per_s=0.656,
        kv_vel_per_s=2.25,
        ki_vel_per_s2=1.61,
        brake_accel_m_s2=2.47,
    ),
    "px4-sih-accel": PlantParams(
        preset="px4-sih-accel",
        delay_s=0.120,
        tau_s=0.0336,
        drag_per_s=0.118,
        drag_quad_per_m=0.572,
        kv_vel_per_s=1.84,
        ki_vel_per_s2=0.040,
        accel_limit_m_s2=9.80665 * math.tan(math.radians(45.0)),
        alt_hold_error_m=(0.2, 0.9),
        climb_bias_m_s2=-0.05,
        # EKF2 on SIH's noisy IMU and GNSS, against SIH's ground truth (HIL_STATE_QUATERNION)
        # in team flights (docs/plants.md, "PX4's state estimate"): the reported velocity is
        # off by 0.10-0.17 m/s RMS north and 0.27-0.37 east (SIH's accelerometer noise is 0.5
        # m/s^2 on the body x axis, 1.7 on y; the vehicles hold yaw 0), correlated 0.8-0.9 /
        # 0.5-0.75 / 0.2-0.55 after 1 / 2 / 3 s, smooth; the reported position drifts from the
        # integral of the reported velocity by 0.11-0.14 / 0.20-0.23 m in 1 s and 0.42-0.61 /
        # 0.82-0.95 m in 5 s (north / east). A critically damped process of 0.13 / 0.22 m/s and
        # 1.5 s, 60 % shared between vehicles (SIH's fixed noise seed), gives 0.12-0.15 /
        # 0.18-0.27 m and 0.44-0.63 / 0.65-1.16 m with the position error below
        nav_velocity_error_m_s=0.13,
        nav_velocity_error_east_m_s=0.22,
        nav_velocity_error_tau_s=1.5,
        nav_error_shared=0.6,
        # and its position is off by 0.09-0.24 m RMS, correlated 0.87-0.93 / 0.62-0.8 /
        # -0.1-0.3 after 1 / 2 / 5 s, moving 0.015-0.02 m per 0.2 s: a critically damped
        # second-order process of 0.17 m and 2 s has 0.91 / 0.74 / 0.29 and 0.017 m
        nav_position_error_m=0.17,
        nav_position_error_tau_s=2.0,
        # and on top of that zero-mean error EKF2 under-reads each change of north velocity for
        # a while: over 33 vehicle-flights of real SIH (ulogs, vehicle_local_position against
        # vehicle_local_position_groundtruth, t0 - 30 .. t0 + 55 s) the mean north error is
        # -K (Erlang(3, tau) * mean true acceleration) with K = 1.28 s, tau = 3.14 s (RMS of the
        # mean 0.065 -> 0.050 m/s; fitted per flight instead: 1.29 s, 3.15 s, 13 % of each
        # flight's error variance): after the staging turn north (+1.1 m/s) the estimate reads
        # 0.12 / 0.10 m/s low over t0 .. t0 + 4 / + 8 s, measured -0.125 / -0.100. East shows
        # no such law in the mean (docs/notes/px4_ekf_drift.md, docs/plants.md)
        nav_accel_underread_s=1.29,
        nav_accel_underread_tau_s=3.15,
    ),
}
# the same airframe and stack, flown with velocity + acceleration feed-forward setpoints
PRESETS["px4-sih-velff"] = PRESETS["px4-sih-accel"].with_(
    preset="px4-sih-velff", setpoint_mode="velocity_ff"
)


def preset(name: str, **changes) -> PlantParams:
    """The preset ``name`` with optional field ``changes``; ValueError names the known ones."""
    if name not in PRESETS:
        raise ValueError(f"unknown plant preset {name!r}: expected one of {sorted(PRESETS)}")
    p = PRESETS[name]
    return replace(p, **changes) if changes else p


def core_matrices(dt_s: float, tau_s: float, drag_per_s: float, n_axes: int):
    """Exact ZOH matrices of ``p' = v, v' = a - drag v, tau a' = u - a`` for ``n_axes`` axes.

    Returns (A, B): A (ns, ns), B (ns, n_axes) on the state ``[p; v]`` (``tau_s == 0``, then
    ``a = u``) or ``[p; v; a]``. Without drag these are exactly
    :func:`companion.model.double_integrator` / :func:`double_integrator_with_lag`.
    """
    n = int(n_axes)
    if drag_per_s == 0:
        m = double_integrator_with_lag(dt_s, tau_s, n) if tau_s > 0 else double_integrator(dt_s, n)
        return m.A, m.B
    k = 3 if tau_s > 0 else 2
    M = np.zeros((k + 1, k + 1))  # one axis, input appended
    M[0, 1] = 1.0
    M[1, 1] = -drag_per_s
    if tau_s > 0:
        M[1, 2] = 1.0
        M[2, 2] = -1.0 / tau_s
        M[2, 3] = 1.0 / tau_s
    else:
        M[1, 2] = 1.0
    E = expm(M * dt_s)
    eye = np.eye(n)
    return np.kron(E[:k, :k], eye), np.kron(E[:k, k : k + 1], eye)


def _limit_norm(x: np.ndarray, lim: float | np.ndarray, horiz: int) -> np.ndarray:
    """Rows of ``x`` (nv, n) with the horizontal part (first ``horiz`` axes) scaled to norm <= lim
    and the other axes clipped to |.| <= lim."""
    out = x.copy()
    h = np.linalg.norm(x[:, :horiz], axis=1)
    s = np.where(h > lim, lim / np.maximum(h, 1e-12), 1.0)
    out[:, :horiz] *= s[:, None]
    if x.shape[1] > horiz:
        np.clip(out[:, horiz:], -lim, lim, out=out[:, horiz:])
    return out


def _sqrt_shaper(err: np.ndarray, accel_max: float, jerk_max: float, dt: float, horiz: int):
    """Acceleration that closes a velocity error ``err`` (nv, n) along the jerk- and
    acceleration-limited square-root curve (ArduPilot ``sqrt_controller`` with
    ``p = jerk/accel``), horizontal part by its norm, bounded by ``accel_max``."""
    out = np.zeros_like(err)

    def shape(e: np.ndarray) -> np.ndarray:  # e >= 0
        if jerk_max <= 0:
            return np.minimum(e / max(dt, 1e-9), accel_max)
        p = jerk_max / accel_max
        lin = jerk_max / p**2
        c = np.where(e > lin, np.sqrt(np.maximum(2 * jerk_max * (e - 0.5 * lin), 0.0)), e * p)
        c = np.minimum(c, e / dt)  # no overshoot within one step
        return np.minimum(c, accel_max)

    h = np.linalg.norm(err[:, :horiz], axis=1)
    c = shape(h)
    out[:, :horiz] = err[:, :horiz] * (c / np.maximum(h, 1e-12))[:, None]
    if err.shape[1] > horiz:
        e = err[:, horiz:]
        out[:, horiz:] = np.sign(e) * shape(np.abs(e))
    return out


class Plant:
    """``nv`` vehicles x ``n_axes`` axes of plant truth, stepped at a fixed ``dt_s``.

    Parameters
    ----------
    params : PlantParams
    p0, v0 : ndarray, shape (nv, n_axes): initial true position [m] and velocity [m/s].
    dt_s : integration step [s] (the command is held over each step).
    seed : seeds the per-vehicle altitude hold offsets (the only draw made here).

    Attributes
    ----------
    p, v, a : ndarray (nv, n_axes): true position, velocity, achieved acceleration.
    wind : ndarray (nv, n_axes): current gust acceleration.
    alt_bias_m : ndarray (nv,): altitude hold offset of each vehicle's stack (NED, applied by the
        autopilot's own altitude hold; the caller adds it to its z target).
    u : ndarray (nv, n_axes): the stack's command after the structure and lean cap (before the
        dead time) of the last step.
    """

    def __init__(
        self,
        params: PlantParams,
        p0: np.ndarray,
        v0: np.ndarray,
        dt_s: float,
        seed: int = 0,
    ):
        if not dt_s > 0:
            raise ValueError(f"Plant: dt_s must be > 0, got {dt_s!r}")
        self.params = params
        self.p = np.array(p0, dtype=float)
        if self.p.ndim != 2:
            raise ValueError("Plant: p0 must have shape (nv, n_axes)")
        self.nv, self.n_axes = self.p.shape
        self.v = np.array(v0, dtype=float).reshape(self.nv, self.n_axes)
        self.a = np.zeros_like(self.p)
        self.wind = np.zeros_like(self.p)
        h = min(2, self.p.shape[1])
        self.nav_v_err = np.zeros((self.p.shape[0], h))  # [m/s], north / east
        self.nav_v_state = np.zeros((self.p.shape[0], h, 2))  # (e, e') in units of std
        self.nav_p_err = np.zeros((self.p.shape[0], h, 2))  # (e, e') in units of std
        self.nav_v_offset = np.zeros((self.p.shape[0], h))  # [m/s] the under-read's error
        self.nav_a_chain = np.zeros((self.p.shape[0], h, UNDERREAD_ORDER))  # its lag states
        self._v_true_prev = self.v[:, :h].copy()  # true velocity at the last nav_error
        self._nav_cache: dict = {}
        self.u = np.zeros_like(self.p)
        self.dt_s = float(dt_s)
        self._horiz = min(2, self.n_axes)
        P = params
        self._lagged = P.tau_s > 0
        steps = P.delay_s / self.dt_s
        self._m = int(math.floor(steps + 1e-9))
        self._f = steps - self._m if steps - self._m > 1e-9 else 0.0
        if self._f == 0.0:
            self._A, self._B = core_matrices(self.dt_s, P.tau_s, P.drag_per_s, self.n_axes)
        else:  # first f dt with the older command, then (1 - f) dt with the newer
            self._A1, self._B1 = core_matrices(
                self._f * self.dt_s, P.tau_s, P.drag_per_s, self.n_axes
            )
            self._A2, self._B2 = core_matrices(
                (1 - self._f) * self.dt_s, P.tau_s, P.drag_per_s, self.n_axes
            )
        self._hist: deque[np.ndarray] = deque(
            [np.zeros_like(self.p) for _ in range(self._m + 2)], maxlen=self._m + 2
        )
        # reference (ArduCopter) and velocity-loop states
        self.p_r = self.p.copy()
        self.v_r = self.v.copy()
        self.a_r = np.zeros_like(self.p)
        self.integ = np.zeros_like(self.p)
        self._vel_mode = np.zeros_like(self.p, dtype=bool)
        lo, hi = P.alt_hold_error_m
        rng = np.random.default_rng(seed)
        mag = rng.uniform(lo, hi, self.nv) if hi > 0 else np.zeros(self.nv)
        sign = np.where(rng.random(self.nv) < 0.5, -1.0, 1.0) if hi > 0 else np.ones(self.nv)
        self.alt_bias_m = mag * sign

    # ------------------------------------------------------------------ disturbances
    def _clipped_normal(self, rng: np.random.Generator, std: float, shape) -> np.ndarray:
        c = self.params.bound_sigma * std
        return np.clip(rng.normal(0, std, shape), -c, c)

    def update_wind(self, rng: np.random.Generator, dt_s: float) -> None:
        """Advance the gust over ``dt_s`` (exact first-order; white when ``wind_tau_s == 0``),
        its state clipped at ``bound_sigma`` std per axis."""
        P = self.params
        if P.wind_gust_m_s2 <= 0:
            return
        if P.wind_tau_s <= 0:
            self.wind = self._clipped_normal(rng, P.wind_gust_m_s2, self.p.shape)
            return
        self.wind = self._ou_step(rng, self.wind, P.wind_gust_m_s2, P.wind_tau_s, dt_s)

    def _ou_step(
        self, rng: np.random.Generator, x: np.ndarray, std: float, tau: float, dt_s: float
    ) -> np.ndarray:
        """Exact ``dt_s`` step of an Ornstein-Uhlenbeck state ``x`` of stationary ``std`` and
        correlation time ``tau``, clipped at ``bound_sigma`` std."""
        k = math.exp(-dt_s / tau)
        new = k * x + math.sqrt(1 - k * k) * std * rng.standard_normal(x.shape)
        c = self.params.bound_sigma * std
        return np.clip(new, -c, c)

    def _gm2_step(self, dt_s: float, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact one-step transition and noise Cholesky factor of a unit-variance critically
        damped second-order Gauss-Markov state ``(e, e')`` of time constant ``tau_s`` (cached)."""
        key = (round(dt_s, 9), tau_s)
        hit = self._nav_cache.get(key)
        if hit is None:
            w = 1.0 / tau_s
            F = np.array([[0.0, 1.0], [-w * w, -2.0 * w]])
            q2 = 4.0 * w**3  # e stationary with unit variance
            # Van Loan: the discrete noise covariance of dx = F x dt + sqrt(q2) dW on e'
            M = np.zeros((4, 4))
            M[:2, :2] = -F
            M[:2, 2:] = np.array([[0.0, 0.0], [0.0, q2]])
            M[2:, 2:] = F.T
            E = expm(M * dt_s)
            Phi = E[2:, 2:].T
            Q = Phi @ E[:2, 2:]
            hit = (Phi, np.linalg.cholesky(0.5 * (Q + Q.T) + 1e-15 * np.eye(2)))
            self._nav_cache[key] = hit
        return hit

    def _gm2_advance(self, rng, x: np.ndarray, tau_s: float, dt_s: float, rows) -> np.ndarray:
        """The unit-variance states ``x`` (nv, h, 2) one step on, the value clipped at
        ``bound_sigma``; a fraction ``nav_error_shared`` of the driving noise's variance is one
        draw for every vehicle. Rows not given keep their state."""
        Phi, C = self._gm2_step(dt_s, tau_s)
        z = rng.standard_normal(x.shape)
        rho = self.params.nav_error_shared
        if rho > 0:
            z = math.sqrt(1.0 - rho) * z + math.sqrt(rho) * rng.standard_normal(x.shape[1:])
        new = x @ Phi.T + z @ C.T
        c = self.params.bound_sigma
        new[..., 0] = np.clip(new[..., 0], -c, c)
        if rows is not None:
            new = np.where(np.asarray(rows, dtype=bool)[:, None, None], new, x)
        return new

    def nav_error(self, rng: np.random.Generator, dt_s: float, rows=None) -> None:
        """Advance the estimate's velocity and position errors over ``dt_s`` and move the
        horizontal state of ``rows`` (bool (nv,), default all) as the module docstring says:
        the velocity by the velocity error's change, the position by minus the velocity error
        (trapezoidal over the step) and by the position error's change. Rows not given keep
        their errors and their state; no error, no draw."""
        P = self.params
        h = self.nav_v_state.shape[1]
        on = np.ones(self.nv, dtype=bool) if rows is None else np.asarray(rows, dtype=bool)
        std_v = np.array([P.nav_velocity_error_m_s, P.nav_velocity_error_east_m_s])[:h]
        if np.any(std_v > 0) and P.nav_velocity_error_tau_s > 0 and dt_s > 0:
            x = self.nav_v_state
            new = self._gm2_advance(rng, x, P.nav_velocity_error_tau_s, dt_s, rows)
            e_old, e_new = std_v * x[..., 0], std_v * new[..., 0]
            self.v[:, :h] += e_new - e_old
            self.p[on, :h] -= 0.5 * (e_old[on] + e_new[on]) * dt_s
            self.nav_v_state = new
            self.nav_v_err = e_new
        gain = np.array([P.nav_accel_underread_s, P.nav_accel_underread_east_s])[:h]
        if np.any(gain > 0) and dt_s > 0:
            v_true = self.v[:, :h] - self.nav_v_err - self.nav_v_offset
            u = (v_true - self._v_true_prev) / dt_s  # the true acceleration over the last step
            f = math.exp(-dt_s / P.nav_accel_underread_tau_s)
            chain = self.nav_a_chain.copy()
            for q in range(UNDERREAD_ORDER):
                chain[..., q] = f * chain[..., q] + (1.0 - f) * u
                u = chain[..., q]
            old, new = self.nav_v_offset, -gain * chain[..., -1]
            self.v[on, :h] += new[on] - old[on]
            self.p[on, :h] -= 0.5 * (old[on] + new[on]) * dt_s
            self.nav_v_offset = np.where(on[:, None], new, old)
            self.nav_a_chain = np.where(on[:, None, None], chain, self.nav_a_chain)
            self._v_true_prev = v_true
        std_p, tau_p = P.nav_position_error_m, P.nav_position_error_tau_s
        if std_p > 0 and tau_p > 0 and dt_s > 0:
            x = self.nav_p_err  # (nv, h, 2): (e, e') per axis, in units of std
            new = self._gm2_advance(rng, x, tau_p, dt_s, rows)
            self.p[:, :h] += std_p * (new[..., 0] - x[..., 0])
            self.nav_p_err = new

    def measure(
        self, rng: np.random.Generator, rows: np.ndarray | list[int] | int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noisy (p, v) of ``rows`` (default all): shapes (len(rows), n_axes), or (n_axes,) for
        an int row. Position noise is drawn before velocity noise."""
        P = self.params
        idx = slice(None) if rows is None else rows
        p = np.array(self.p[idx], dtype=float)
        v = np.array(self.v[idx], dtype=float)
        if P.position_noise_m > 0:
            p = p + self._clipped_normal(rng, P.position_noise_m, p.shape)
        if P.velocity_noise_m_s > 0:
            v = v + self._clipped_normal(rng, P.velocity_noise_m_s, v.shape)
        return p, v

    # ------------------------------------------------------------------ state surgery
    def reset_rows(self, rows: np.ndarray) -> None:
        """Forget the stack's internal state of ``rows`` (bool (nv,) or indices): reference at
        the true state, no integrator, no command in flight (a vehicle on the ground, a re-arm)."""
        self.a[rows] = 0.0
        self.u[rows] = 0.0
        self.p_r[rows] = self.p[rows]
        self.v_r[rows] = self.v[rows]
        self.a_r[rows] = 0.0
        self.integ[rows] = 0.0
        for h in self._hist:
            h[rows] = 0.0

    # ------------------------------------------------------------------ dynamics
    def _structure(
        self,
        accel: np.ndarray,
        velocity: np.ndarray | None,
        reinit: bool | np.ndarray,
        powered: np.ndarray | None = None,
    ) -> np.ndarray:
        P, dt, hz = self.params, self.dt_s, self._horiz
        vel_mode = np.zeros_like(self.p, dtype=bool) if velocity is None else np.isfinite(velocity)
        v_sp = np.zeros_like(self.p) if velocity is None else np.where(vel_mode, velocity, 0.0)
        if P.structure == "reference":
            re = np.broadcast_to(np.asarray(reinit, dtype=bool).reshape(-1, 1), self.p.shape)
            switched = (vel_mode != self._vel_mode) & re
            if switched.any():
                # a new guided sub-mode: reference at the measured state, integrator keeps the
                # output so the airframe's acceleration does not jump
                self.integ[switched] = self.u[switched]
                self.p_r[switched] = self.p[switched]
                self.v_r[switched] = self.v[switched]
                self.a_r[switched] = 0.0
            self._vel_mode = np.where(re, vel_mode, self._vel_mode)
            self.p_r += self.v_r * dt + 0.5 * self.a_r * dt * dt
            self.v_r += self.a_r * dt
            if vel_mode.any():
                shaped = _sqrt_shaper(
                    v_sp - self.v_r, P.brake_accel_m_s2, P.jerk_limit_m_s3, dt, hz
                )
                target = np.where(vel_mode, shaped + accel, accel)
            else:  # acceleration setpoints only (the common offboard case)
                target = accel
            if P.jerk_limit_m_s3 > 0:
                self.a_r = self.a_r + _limit_norm(target - self.a_r, P.jerk_limit_m_s3 * dt, hz)
            else:
                self.a_r = target
            err = self.v_r + P.kp_pos_per_s * (self.p_r - self.p) - self.v
            self.integ += P.ki_vel_per_s2 * err * dt
            u = self.a_r + P.kv_vel_per_s * err + self.integ
        else:
            err = v_sp - self.v
            self.integ = np.where(vel_mode, self.integ + P.ki_vel_per_s2 * err * dt, 0.0)
            u = np.where(vel_mode, accel + P.kv_vel_per_s * err + self.integ, accel)
            if P.jerk_limit_m_s3 > 0:
                u = self.u + _limit_norm(u - self.u, P.jerk_limit_m_s3 * dt, hz)
            self._vel_mode = vel_mode
        if P.climb_bias_m_s2 != 0 and self.n_axes == 3:
            # the stack's thrust model error: only where there is thrust (a disarmed vehicle on
            # the ground used to creep up at it, hop, flicker "in air", and PX4's take-off then
            # answered "already flying" and did nothing)
            bias = np.where(vel_mode[:, 2], 0.0, P.climb_bias_m_s2)
            u[:, 2] += bias if powered is None else np.where(powered, bias, 0.0)
        if not math.isinf(P.accel_limit_m_s2):  # lean cap: horizontal norm only
            h = np.linalg.norm(u[:, :hz], axis=1)
            s = np.where(h > P.accel_limit_m_s2, P.accel_limit_m_s2 / np.maximum(h, 1e-12), 1.0)
            u[:, :hz] *= s[:, None]
        return u

    def step(
        self,
        accel: np.ndarray,
        velocity: np.ndarray | None = None,
        reinit: bool | np.ndarray = True,
        powered: np.ndarray | None = None,
    ) -> None:
        """Advance every vehicle by ``dt_s`` with the setpoint held over the step.

        Parameters
        ----------
        accel : ndarray (nv, n_axes): acceleration setpoint (the feed-forward when a velocity is
            given) [m/s^2].
        velocity : ndarray (nv, n_axes), optional: velocity setpoint [m/s]; NaN entries (or
            None) = acceleration-only on that vehicle/axis.
        reinit : with "reference", a change between acceleration and velocity setpoints starts a
            new guided sub-mode (reference re-initialised). False = the stack's own fallback
            within the same sub-mode (ArduCopter's GUID_TIMEOUT brake: velocity zero, no reinit).
            A bool or one bool per vehicle, shape (nv,).
        powered : bool (nv,), optional: vehicles with thrust (default all); the stack's own
            terms (``climb_bias_m_s2``) act on these only.
        """
        accel = np.asarray(accel, dtype=float).reshape(self.nv, self.n_axes)
        if self.params.is_ideal and velocity is None:
            u = accel  # the ideal plant: no structure at all (bit-identical to the old sim)
        else:
            u = self._structure(accel, velocity, reinit, powered)
        self.u = u
        n = self.n_axes
        # gust first, as the previous sim did (it bypasses the lag); quadratic drag likewise
        if self.params.wind_gust_m_s2 > 0 or self.params.drag_quad_per_m > 0:
            dt = self.dt_s
            w = self.wind
            if self.params.drag_quad_per_m > 0:
                hz = self._horiz
                w = w.copy()
                speed = np.linalg.norm(self.v[:, :hz], axis=1, keepdims=True)
                w[:, :hz] -= self.params.drag_quad_per_m * speed * self.v[:, :hz]
            self.v = self.v + w * dt
            self.p = self.p + 0.5 * w * dt**2
        x = np.hstack([self.p, self.v, self.a]) if self._lagged else np.hstack([self.p, self.v])
        if self._m == 0 and self._f == 0.0:
            x = x @ self._A.T + u @ self._B.T
        else:
            self._hist.append(u)
            if self._f == 0.0:
                x = x @ self._A.T + self._hist[-1 - self._m] @ self._B.T
            else:
                x = x @ self._A1.T + self._hist[-2 - self._m] @ self._B1.T
                x = x @ self._A2.T + self._hist[-1 - self._m] @ self._B2.T
        self.p = x[:, :n]
        self.v = x[:, n : 2 * n]
        if self._lagged:
            self.a = x[:, 2 * n :]
        else:
            self.a = self._hist[-1 - self._m].copy() if (self._m or self._f) else u.copy()

    def state(self) -> np.ndarray:
        """``[p, v]`` of every vehicle, shape (nv, 2 n_axes) (what the old sim called x)."""
        return np.hstack([self.p, self.v])
