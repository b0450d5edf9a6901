"""Identify the plant presets of :mod:`companion.plant` from measured real-stack responses.

``python -m tools.fit_stacks [--data DIR] [--no-fit]``

Replays the setpoints each real stack logged (timed as logged) into :class:`companion.plant.Plant`
and fits the preset's parameters by least squares over *all* the response files of a stack
(every file weighs the same), then prints the fitted parameters and the residual RMS per file.
``--no-fit`` only evaluates the presets as they are in companion/plant.py.

Data (default tests/data/stack_responses, a copy of ../shared/stack_responses):

* ``arducopter/sp_*.csv`` + ``test_*.csv``: ArduCopter 4.5.6 GUIDED, acceleration-only and
  velocity-zero setpoints at 20 Hz, LOCAL_POSITION_NED at 50 Hz (see its README).
* ``px4/flight_log_kdv1.json``: PX4 1.15.4 SIH, velocity zero, 1 m/s^2 north for 4 s, velocity
  zero, with the POSITION_TARGET_LOCAL_NED echo as the setpoint timeline (autopilot clock).

RMS convention: ``sqrt(mean |v_h,model - v_h,measured|^2)`` over the 50 Hz samples of the
comparison window, ``v_h`` the horizontal (north, east) velocity, i.e. the RMS of the error
vector's length (stricter than a per-axis RMS).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.plant import PRESETS, Plant, PlantParams

__all__ = [
    "Case",
    "arducopter_cases",
    "px4_case",
    "replay",
    "replay_many",
    "rms_h",
    "main",
    "GUID_TIMEOUT_S",
    "DEFAULT_DATA",
]

DEFAULT_DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "stack_responses"
GUID_TIMEOUT_S = 3.0  # ArduCopter default: last target held this long without setpoints
DT_S = 0.01  # the emulator's physics step

# End of each ArduCopter comparison window [s from the first setpoint]. After its last logged
# setpoint the flight script flew the vehicle back to the start with commands the GUIDED
# setpoint log does not contain: N1.0/E1.0 decelerate from 12.1 s although STOP_afx0 shows that
# afx = 0 then silence keeps the speed for GUID_TIMEOUT; STOP_vel0 starts moving at 18.2 s while
# zero velocity is held. The comparison stops just before those manoeuvres.
ARDU_WINDOW_END_S = {"N1.0": 12.05, "E1.0": 12.05, "STOP_vel0": 18.15}


@dataclass
class Case:
    """One measured response: setpoints and what the stack did.

    sp_t : (K,) reception time of each setpoint [s]; sp_vel : (K, 3) velocity setpoint (NaN =
    acceleration-only); sp_acc : (K, 3) acceleration setpoint [m/s^2] (NED).
    t : (M,) sample times [s]; v : (M, 3) measured NED velocity [m/s]; v0 : (3,) velocity at t0.
    t0 : start of the replay [s]; guid_timeout_s : ArduPilot GUIDED timeout (None = PX4).
    """

    name: str
    stack: str
    sp_t: np.ndarray
    sp_vel: np.ndarray
    sp_acc: np.ndarray
    t: np.ndarray
    v: np.ndarray
    v0: np.ndarray
    t0: float
    guid_timeout_s: float | None


def arducopter_cases(data: Path = DEFAULT_DATA) -> list[Case]:
    """The five ArduCopter responses, each cut to its comparison window."""
    out = []
    d = Path(data) / "arducopter"
    for name in ("N1.0", "E1.0", "STOP_timeout", "STOP_afx0", "STOP_vel0"):
        sp = np.loadtxt(d / f"sp_{name}.csv", delimiter=",", comments="#", ndmin=2)
        meas = np.loadtxt(d / f"test_{name}.csv", delimiter=",", comments="#", ndmin=2)
        up_to_ned = np.array([1.0, 1.0, -1.0])  # the autopilot logs z up
        vel = sp[:, 2:5] * up_to_ned
        acc = sp[:, 5:8] * up_to_ned
        is_vel = sp[:, 1] == 4  # guided sub-mode 4 = velocity(+accel), 5 = acceleration
        vel[~is_vel] = np.nan
        end = ARDU_WINDOW_END_S.get(name, math.inf)
        keep = (meas[:, 0] >= 0.0) & (meas[:, 0] <= end)
        v0 = np.array([np.interp(0.0, meas[:, 0], meas[:, k]) for k in (1, 2, 3)])
        out.append(
            Case(
                name,
                "arducopter",
                sp[:, 0],
                vel,
                acc,
                meas[keep, 0],
                meas[keep, 1:4],
                v0,
                0.0,
                GUID_TIMEOUT_S,
            )
        )
    return out


def px4_case(data: Path = DEFAULT_DATA) -> Case:
    """The PX4 SIH step: from 1 s before the acceleration step to the end of OFFBOARD."""
    log = json.loads((Path(data) / "px4" / "flight_log_kdv1.json").read_text())
    rows = log["log"]
    lp = np.array([r[2:] for r in rows if r[0] == "lp"], dtype=float)  # t_boot_ms, x..vz
    pt = [r for r in rows if r[0] == "pt"]
    t_lp = lp[:, 0] / 1000.0
    sp_t, sp_vel, sp_acc = [], [], []
    for r in pt:
        mask, vals = int(r[3]), np.array(r[4:10], dtype=float)
        if mask == 63:  # position and velocity ignored: acceleration setpoint (afx, afy, afz)
            sp_vel.append([np.nan] * 3)
            sp_acc.append(vals[:3])
        elif mask == 7:  # position ignored: velocity setpoint (the echo's accel is the output)
            sp_vel.append(vals[3:6])
            sp_acc.append([0.0, 0.0, 0.0])
        else:
            continue
        sp_t.append(r[2] / 1000.0)
    sp_t = np.array(sp_t)
    acc = np.array(sp_acc)
    step_t = sp_t[np.flatnonzero((acc[:, 0] > 0.5) & (sp_t > 0))[0]]
    end_t = sp_t[np.flatnonzero(np.isfinite(np.array(sp_vel)[:, 0]))[-1]]
    t0 = step_t - 1.0
    keep = (t_lp >= t0) & (t_lp <= end_t)
    sel = (sp_t >= t0 - 1.0) & (sp_t <= end_t)
    v0 = np.array([np.interp(t0, t_lp, lp[:, k]) for k in (4, 5, 6)])
    return Case(
        "sih_kdv1",
        "px4",
        sp_t[sel],
        np.array(sp_vel)[sel],
        acc[sel],
        t_lp[keep],
        lp[keep, 4:7],
        v0,
        float(t0),
        None,
    )


def replay_many(
    params: PlantParams, cases: list[Case], n_axes: int = 2, dt_s: float = DT_S
) -> list[np.ndarray]:
    """Model velocity at each case's sample times, shapes (M_i, n_axes), all cases flown at once
    as the rows of one :class:`Plant`: the logged setpoints (sample-and-hold, applied from the
    first physics step at or after their time), with ArduPilot's GUID_TIMEOUT (velocity zero in
    the same sub-mode) when the stream stops. Before the first setpoint the stack holds still."""
    nv = len(cases)
    v0 = np.array([c.v0[:n_axes] for c in cases])
    plant = Plant(params, np.zeros((nv, n_axes)), v0, dt_s)
    t0 = np.array([c.t0 for c in cases])
    n_steps = int(math.ceil(max(c.t[-1] - c.t0 for c in cases) / dt_s)) + 2
    acc = np.zeros((n_steps, nv, n_axes))
    vel = np.zeros((n_steps, nv, n_axes))
    same_mode = np.zeros((n_steps, nv), dtype=bool)
    for j, c in enumerate(cases):
        t = c.t0 + dt_s * np.arange(n_steps)
        k = np.searchsorted(c.sp_t, t + 1e-9, side="right") - 1
        ok = k >= 0
        kk = np.maximum(k, 0)
        acc[:, j] = np.where(ok[:, None], c.sp_acc[kk, :n_axes], 0.0)
        vel[:, j] = np.where(ok[:, None], c.sp_vel[kk, :n_axes], 0.0)
        if c.guid_timeout_s is not None:
            late = ok & (t - c.sp_t[kk] > c.guid_timeout_s)
            acc[late, j] = 0.0
            vel[late, j] = 0.0
            same_mode[:, j] = late
    v_model = np.zeros((n_steps + 1, nv, n_axes))
    v_model[0] = plant.v
    for s in range(n_steps):
        plant.step(acc[s], vel[s], reinit=~same_mode[s])
        v_model[s + 1] = plant.v
    out = []
    for j, c in enumerate(cases):
        tm = t0[j] + dt_s * np.arange(n_steps + 1)
        out.append(np.stack([np.interp(c.t, tm, v_model[:, j, a]) for a in range(n_axes)], 1))
    return out


def replay(params: PlantParams, case: Case, n_axes: int = 2, dt_s: float = DT_S) -> np.ndarray:
    """:func:`replay_many` of one case, shape (M, n_axes)."""
    return replay_many(params, [case], n_axes, dt_s)[0]


def rms_h(model_v: np.ndarray, case: Case) -> float:
    """RMS of the horizontal velocity error vector [m/s] (module docstring)."""
    e = model_v[:, :2] - case.v[:, :2]
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


# parameters fitted per stack, with bounds
ARDU_FREE = {
    "delay_s": (0.0, 0.3),
    "tau_s": (0.005, 0.5),
    "jerk_limit_m_s3": (1.0, 20.0),
    "kp_pos_per_s": (0.05, 5.0),
    "kv_vel_per_s": (0.1, 10.0),
    "ki_vel_per_s2": (0.0, 5.0),
    "brake_accel_m_s2": (0.5, 6.0),
    "drag_per_s": (0.0, 1.0),
    "drag_quad_per_m": (0.0, 1.0),
}
PX4_FREE = {
    "delay_s": (0.0, 0.4),
    "tau_s": (0.005, 1.0),
    "drag_per_s": (0.0, 3.0),
    "drag_quad_per_m": (0.0, 3.0),
    "kv_vel_per_s": (0.1, 10.0),
    "ki_vel_per_s2": (0.0, 5.0),
}
# initial guesses: the figures of ../shared/MAVLINK_NOTES.md and the stacks' default gains
ARDU_START = PlantParams(
    preset="arducopter-4.5",
    structure="reference",
    delay_s=0.08,
    tau_s=0.15,
    jerk_limit_m_s3=5.0,
    accel_limit_m_s2=9.80665 * math.tan(math.radians(30.0)),
    kp_pos_per_s=1.0,  # PSC_POSXY_P
    kv_vel_per_s=2.0,  # PSC_VELXY_P
    ki_vel_per_s2=1.0,  # PSC_VELXY_I
    brake_accel_m_s2=2.5,  # WPNAV_ACCEL
    drag_per_s=0.1,
    drag_quad_per_m=0.05,
)
PX4_START = PlantParams(
    preset="px4-sih-accel",
    delay_s=0.1,
    tau_s=0.1,
    drag_per_s=1.0,  # the notes' first-order fit: 0.9 s lag
    drag_quad_per_m=0.0,
    kv_vel_per_s=1.8,  # MPC_XY_VEL_P_ACC
    ki_vel_per_s2=0.4,  # MPC_XY_VEL_I_ACC
    accel_limit_m_s2=9.80665,
)
# PX4 is fitted on north, the commanded axis: during the north step the SIH quad also drifted
# east by up to 0.48 m/s with a zero east setpoint, which no setpoint-driven model explains
PX4_FIT_AXES = (0,)


def fit(
    base: PlantParams,
    cases: list[Case],
    free: dict[str, tuple[float, float]],
    axes: tuple[int, ...] = (0, 1),
):
    """Least-squares fit of ``free`` over every case (each file weighs the same), on ``axes``.

    Returns (fitted PlantParams, scipy result)."""
    from scipy.optimize import least_squares

    names = list(free)
    lo = np.array([free[k][0] for k in names])
    hi = np.array([free[k][1] for k in names])
    x0 = np.clip(np.array([getattr(base, k) for k in names], dtype=float), lo, hi)

    def params_of(x):
        return dataclasses.replace(base, **{k: float(v) for k, v in zip(names, x, strict=True)})

    def residuals(x):
        models = replay_many(params_of(x), cases)
        res = [
            (m[:, axes] - c.v[:, axes]).ravel() / math.sqrt(len(c.t))
            for m, c in zip(models, cases, strict=True)
        ]
        return np.concatenate(res)

    # the replay is piecewise smooth (jerk limit, sqrt shaper): coarse difference steps
    sol = least_squares(residuals, x0, bounds=(lo, hi), x_scale=(hi - lo) / 10, diff_step=0.02)
    return params_of(sol.x), sol


def report(name: str, params: PlantParams, cases: list[Case], out=sys.stdout) -> dict:
    """Print the preset's parameters and the RMS per file; returns {file: (rms, rms_n, rms_e)}."""
    fields = [
        f"{f.name}={getattr(params, f.name):.4g}"
        for f in dataclasses.fields(params)
        if isinstance(getattr(params, f.name), float)
        and getattr(params, f.name) != getattr(PlantParams(), f.name)
    ]
    print(f"{name}: structure={params.structure} " + " ".join(fields), file=out)
    rms = {}
    for c, m in zip(cases, replay_many(params, cases), strict=True):
        e = m[:, :2] - c.v[:, :2]
        rn, re_ = np.sqrt(np.mean(e * e, axis=0))
        rms[c.name] = (rms_h(m, c), float(rn), float(re_))
        print(
            f"  {c.stack:10s} {c.name:13s} RMS {rms[c.name][0]:.4f} m/s "
            f"(north {rn:.4f}, east {re_:.4f}; {len(c.t)} samples)",
            file=out,
        )
    return rms


def team_lag(params: PlantParams, seconds: float = 120.0, seed: int = 0) -> tuple[float, float]:
    """The first-order lag that best maps commanded to measured acceleration in a team-like
    flight: a companion's P loop at 5 Hz (gain 1/s, +-1 m/s^2) around a slowly varying velocity
    near the formation's 0.9 m/s, with 0.3 m/s^2 of command noise. Returns (lag_s, residual)."""
    rng = np.random.default_rng(seed)
    ts, dt = 0.2, DT_S
    plant = Plant(params, np.zeros((1, 2)), np.zeros((1, 2)), dt)
    vs, us = [], []
    for k in range(int(seconds / ts)):
        t = k * ts
        v_ref = np.array([0.9 + 0.5 * math.sin(0.3 * t), 0.5 * math.cos(0.2 * t)])
        u = np.clip(v_ref - plant.v[0] + rng.normal(0, 0.3, 2), -1.0, 1.0)
        for _ in range(int(round(ts / dt))):
            plant.step(u[None, :])
            vs.append(plant.v[0].copy())
            us.append(u)
    acc = np.gradient(np.array(vs), dt, axis=0)
    us = np.array(us)
    best = (0.0, math.inf)
    for tau in np.arange(0.0, 0.6, 0.01):
        k1 = math.exp(-dt / tau) if tau > 0 else 0.0
        a, f = np.zeros(2), np.empty_like(us)
        for i, x in enumerate(us):
            a = k1 * a + (1 - k1) * x
            f[i] = a
        e = float(np.sqrt(np.mean((f - acc) ** 2)))
        if e < best[1]:
            best = (float(tau), e)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.fit_stacks", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--no-fit", action="store_true", help="only evaluate the presets")
    ap.add_argument(
        "--team-lag", action="store_true", help="the presets' apparent lag in a team-like flight"
    )
    args = ap.parse_args(argv)
    if args.team_lag:
        for name in ("arducopter-4.5", "px4-sih-accel", "ideal"):
            lag, res = team_lag(PRESETS[name])
            print(f"{name}: commanded-to-measured acceleration lag {lag:.2f} s (rms {res:.3f})")
        return 0
    ardu = arducopter_cases(args.data)
    px4 = [px4_case(args.data)]
    if args.no_fit:
        report("arducopter-4.5", PRESETS["arducopter-4.5"], ardu)
        report("px4-sih-accel", PRESETS["px4-sih-accel"], px4)
        report("ideal (on ArduCopter)", PRESETS["ideal"], ardu)
        report("ideal (on PX4)", PRESETS["ideal"], px4)
        return 0
    p, sol = fit(ARDU_START, ardu, ARDU_FREE)
    report("arducopter-4.5 (fitted)", p, ardu)
    print(f"  cost {sol.cost:.5g}, {sol.nfev} evaluations")
    q, sol = fit(PX4_START, px4, PX4_FREE, PX4_FIT_AXES)
    report("px4-sih (fitted)", q, px4)
    print(f"  cost {sol.cost:.5g}, {sol.nfev} evaluations")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
