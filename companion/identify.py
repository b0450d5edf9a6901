"""Identify the controller's belief of a plant preset: delay, lag, drag and the model error.

A stack's closed loop is not always the belief model's structure: ArduCopter integrates
acceleration setpoints into a jerk-limited reference that its own PID tracks
(:mod:`companion.plant`, structure "reference"). Its step response shows a 0.08 s dead time and
a 0.03 s lag, but in flight the commanded-to-measured acceleration looks like a 0.2 s lag. The
belief that P_i(t) plans with must be the *flight* behaviour, and whatever it still gets wrong
becomes a bounded model error in the tube (:mod:`companion.robust`).

:func:`identify_belief` flies the plant preset at the control period with plan-like commands
(a seeded random walk of waypoints tracked by a PD law within the nominal acceleration, and
every fifth 4-s window full reversals between the acceleration limits, the worst a plan does), fits
``(delay_s, tau_s, drag_per_s)`` of :func:`companion.robust.axis_model` by least squares on the
velocity response (the belief simulated from the plant's measured positions and velocities
every period, its further states carried over), and reports the per-period acceleration
residual: its RMS is the belief's ``model_error_m_s2`` (a standard deviation, see
:class:`companion.robust.Disturbances`), its largest value ``model_error_m_s2`` of the fit.
Deterministic for a seed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from companion.plant import Plant, PlantParams
from companion.robust import InnerLoop, axis_model
from companion.setpoints import drag_feedforward

__all__ = [
    "BeliefFit",
    "belief_residuals",
    "fit_segments",
    "flight_record",
    "identify_belief",
    "identify_preset",
]


@dataclass(frozen=True)
class BeliefFit:
    """``inner`` the fitted belief; ``model_error_m_s2`` the largest per-period acceleration
    residual; ``rms_m_s2`` its RMS; ``periods`` how many periods were fitted;
    ``drag_ff_per_s``, ``drag_ff_quad_per_m`` the drag law fed forward in that flight
    (:mod:`companion.setpoints`)."""

    inner: InnerLoop
    model_error_m_s2: float
    rms_m_s2: float
    periods: int
    drag_ff_per_s: float = 0.0
    drag_ff_quad_per_m: float = 0.0


def flight_record(
    params: PlantParams,
    period_s: float,
    a_max_m_s2: float,
    periods: int = 1500,
    substeps: int = 10,
    seed: int = 0,
    drag_ff_per_s: float = 0.0,
    v_max_m_s: float | None = None,
    plan_inner: InnerLoop | None = None,
    drag_ff_quad_per_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Commands (T,), positions and velocities (T + 1,) of one axis under plan-like commands.

    The setpoints are sent as the companion sends them (:mod:`companion.setpoints`): with
    ``params.setpoint_mode == "velocity_ff"`` also the plan's mid-period velocity, the plan
    being the commands flown by the belief ``plan_inner`` from rest (what the nominal state
    does; the double integrator without one), and with ``drag_ff_per_s`` and
    ``drag_ff_quad_per_m`` the drag feed-forward on that velocity. ``v_max_m_s`` keeps the
    plan's speed within the nominal bound (as P_i(t) does)."""
    velff = params.setpoint_mode == "velocity_ff"
    ax = axis_model(period_s, plan_inner or InnerLoop())
    z = np.zeros(ax.A.shape[0])  # the plan's belief state [p, v, further states]
    rng = np.random.default_rng(seed)
    quiet = params.with_(position_noise_m=0.0, velocity_noise_m_s=0.0, wind_gust_m_s2=0.0)
    plant = Plant(quiet, np.zeros((1, 2)), np.zeros((1, 2)), period_s / substeps, seed=seed)
    cmd = np.zeros(periods)
    P = np.zeros(periods + 1)
    V = np.zeros(periods + 1)
    goal = 0.0
    for k in range(periods):
        if k % 15 == 0:
            goal = P[k] + rng.uniform(-12.0, 12.0)  # speeds up to the nominal limits
        u = float(np.clip(0.4 * (goal - P[k]) - 1.0 * V[k], -a_max_m_s2, a_max_m_s2))
        if (k // 20) % 5 == 4:  # every fifth 4-s window: full reversals, the worst a plan does
            u = a_max_m_s2 if (k // 5) % 2 == 0 else -a_max_m_s2
        if v_max_m_s is not None:  # |v_{k+1}| <= v_max, v_{k+1} = free response + B[1] u
            v_free = float(ax.A[1] @ z)
            u = float(np.clip(u, (-v_max_m_s - v_free) / ax.B[1], (v_max_m_s - v_free) / ax.B[1]))
        cmd[k] = u
        z_next = ax.A @ z + ax.B * u
        v_mid = 0.5 * (z[1] + z_next[1])  # what companion.setpoints sends
        z = z_next
        ff = drag_feedforward(np.array([[v_mid, 0.0]]), drag_ff_per_s, drag_ff_quad_per_m)
        sent = np.array([[u, 0.0]]) + ff
        v_sp = np.array([[v_mid, 0.0]]) if velff else None
        for _ in range(substeps):
            plant.step(sent, v_sp)
        P[k + 1], V[k + 1] = plant.p[0, 0], plant.v[0, 0]
    return cmd, P, V


def _residuals(theta: np.ndarray, period_s: float, cmd, P, V) -> np.ndarray:
    """Per-period acceleration residual of the belief ``theta = (delay, tau, drag)``: the belief
    steps from the plant's (p, v) with its own further states (which depend on the commands
    only, so they are one linear filter of the command sequence)."""
    from scipy.signal import dlsim

    inner = InnerLoop(*[max(0.0, float(t)) for t in theta])
    ax = axis_model(period_s, inner)
    ex = list(ax.extra)
    if ex:
        Ae = ax.A[np.ix_(ex, ex)]
        Be = ax.B[ex][:, None]
        _, _, xe = dlsim((Ae, Be, np.eye(len(ex)), np.zeros((len(ex), 1)), period_s), cmd)
        xe = np.asarray(xe).reshape(len(cmd), len(ex))
        extra_term = xe @ ax.A[1, ex]
    else:
        extra_term = np.zeros(len(cmd))
    v_next = ax.A[1, 0] * P[:-1] + ax.A[1, 1] * V[:-1] + extra_term + ax.B[1] * cmd
    return (V[1:] - v_next) / period_s


def identify_belief(
    params: PlantParams,
    period_s: float,
    a_max_m_s2: float,
    seed: int = 0,
    drag_ff_per_s: float = 0.0,
    v_max_m_s: float | None = None,
    drag_ff_quad_per_m: float = 0.0,
) -> BeliefFit:
    """Fit the belief of ``params`` at ``period_s`` (module docstring), flown with the drag
    feed-forward ``(drag_ff_per_s, drag_ff_quad_per_m)`` and the plan's speed within
    ``v_max_m_s`` (:func:`flight_record`)."""
    if params.is_ideal:
        return BeliefFit(InnerLoop(), 0.0, 0.0, 0)
    warm = 50  # let the structure's states settle
    # with velocity targets the plan's velocity is the belief's own: refit from each fit
    rounds = 3 if params.setpoint_mode == "velocity_ff" else 1
    plan_inner: InnerLoop | None = None
    x0s = [
        (params.delay_s, params.tau_s, params.drag_per_s),
        (params.delay_s, 0.2, params.drag_per_s),
        (0.0, 0.1, 0.0),
    ]
    for _ in range(rounds):
        cmd, P, V = flight_record(
            params,
            period_s,
            a_max_m_s2,
            seed=seed,
            drag_ff_per_s=drag_ff_per_s,
            v_max_m_s=v_max_m_s,
            plan_inner=plan_inner,
            drag_ff_quad_per_m=drag_ff_quad_per_m,
        )

        theta = fit_segments([(cmd, P, V)], period_s, x0s, warm)
        plan_inner = InnerLoop(*[float(t) for t in theta])
    r = _residuals(theta, period_s, cmd, P, V)[warm:]
    inner = InnerLoop(*[round(float(t), 4) for t in theta])
    return BeliefFit(inner, float(np.max(np.abs(r))), float(np.sqrt(np.mean(r**2))), len(r))


def fit_segments(
    segments: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    period_s: float,
    x0s: list[tuple[float, float, float]] | None = None,
    warm: int = 0,
) -> np.ndarray:
    """Least-squares belief ``(delay_s, tau_s, drag_per_s)`` over several flight segments.

    Each segment is ``(cmd (T,), P (T + 1,), V (T + 1,))`` of one axis (commands held over the
    period and the measured position and velocity at the period boundaries); the first
    ``warm`` periods of each are left out of the cost. Nelder-Mead from each start in ``x0s``
    (default: no inner loop, a 0.1 s lag, a 0.1 s delay); the best is returned, >= 0."""
    starts = x0s or [(0.0, 0.0, 0.0), (0.0, 0.1, 0.0), (0.1, 0.02, 0.0)]

    def cost(theta):
        r = np.concatenate([_residuals(theta, period_s, c, P, V)[warm:] for c, P, V in segments])
        return float(np.mean(r**2))

    best = None
    for x0 in starts:
        r = minimize(
            cost,
            np.array(x0, dtype=float),
            method="Nelder-Mead",
            options={"xatol": 1e-4, "fatol": 1e-10, "maxiter": 600},
        )
        if best is None or r.fun < best.fun:
            best = r
    return np.maximum(best.x, 0.0)


def belief_residuals(
    inner: InnerLoop, period_s: float, cmd: np.ndarray, P: np.ndarray, V: np.ndarray
) -> np.ndarray:
    """Per-period acceleration residual (T,) of belief ``inner`` on one segment (see
    :func:`fit_segments`): what the model error of :mod:`companion.robust` must cover."""
    return _residuals(np.array([inner.delay_s, inner.tau_s, inner.drag_per_s]), period_s, cmd, P, V)


def identify_preset(
    name: str, period_s: float = 0.2, a_max_m_s2: float = 0.6096, v_max_m_s: float = 2.032
) -> BeliefFit:
    """The belief of preset ``name`` as :data:`companion.config.IDENTIFIED_BELIEFS` holds it
    (the paper's control period, nominal acceleration and nominal speed bound by default).

    A velocity + feed-forward preset is flown with the preset's own drag law as the drag
    feed-forward (:mod:`companion.setpoints`; the law identified from the stack's responses,
    :mod:`tools.fit_stacks`) and the plan's speed within the nominal bound."""
    from companion.plant import PRESETS

    params = PRESETS[name]
    if params.setpoint_mode != "velocity_ff":
        return identify_belief(params, period_s, a_max_m_s2)
    c1, c2 = params.drag_per_s, params.drag_quad_per_m
    fit = identify_belief(
        params,
        period_s,
        a_max_m_s2,
        drag_ff_per_s=c1,
        drag_ff_quad_per_m=c2,
        v_max_m_s=v_max_m_s,
    )
    return dataclasses.replace(fit, drag_ff_per_s=c1, drag_ff_quad_per_m=c2)


def main() -> int:  # pragma: no cover - regenerates companion.config.IDENTIFIED_BELIEFS
    from companion.plant import PRESETS

    for name, params in PRESETS.items():
        if params.is_ideal:
            continue
        f = identify_preset(name)
        print(
            f"{name}: delay_s {f.inner.delay_s:.4f}, tau_s {f.inner.tau_s:.4f}, drag_per_s "
            f"{f.inner.drag_per_s:.4f}, model_error_m_s2 (rms) {f.rms_m_s2:.4f} "
            f"(max {f.model_error_m_s2:.4f}, {f.periods} periods), drag_ff_per_s "
            f"{f.drag_ff_per_s:.4f}, drag_ff_quad_per_m {f.drag_ff_quad_per_m:.4f}"
        )
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
