"""What a step sends to the stack: acceleration rows, velocity targets and drag feed-forward.

One pure function for the companion (:meth:`companion.step.StepCore.command_plan`) and the
in-process sim (:func:`companion.team.run_team`), so both send the same setpoints.

Velocity targets (the velocity + feed-forward mode). A stack holds one setpoint until the next,
so row j's velocity target is the plan's velocity at the *middle* of row j,
``(v_j + v_{j+1}) / 2`` (``v_j + u_j Ts / 2`` for the double integrator): the constant closest
to the planned ramp over the period. The end-of-row value would lead the vehicle by
``u_j Ts / 2`` all the time, and the stack's velocity loop would add ``kv u_j Ts / 2`` of
acceleration nobody planned. ``v_0`` is the state the step planned from: the measured
(estimated) state in the paper scheme, the nominal state in the robust scheme, so the stack's
own velocity loop pulls the vehicle towards the plan that the tube is built around.

Drag feed-forward. P_i(t) plans the *net* acceleration of model (1), bounded by the nominal
limit (2). A stack that applies an acceleration setpoint open loop (PX4 offboard) loses part of
it to drag, so that at the paper's nominal 0.61 m/s^2 the PX4 SIH quad cannot fly much faster
than the formation's 0.91 m/s, and a velocity loop with a small integral gain trails the target
by ``drag v / kv``. With a drag law ``c1 v + c2 |v_h| v_h`` (the plant's identified one,
:data:`companion.config.IDENTIFIED_BELIEFS`) every acceleration sent carries that law at the
velocity target on top of the planned one. The belief the plan is made with is then the stack
*with* that compensation (identified that way, :mod:`companion.identify`), and what the
compensation gets wrong is part of the belief's model error. The bound (2) stays on the planned
net acceleration; the stack's own lean cap (45 deg on PX4) is far above ``a_nom`` plus the drag.
"""

from __future__ import annotations

import numpy as np

from companion.scheme import Mode, StepResult

__all__ = ["drag_feedforward", "step_setpoints"]


def drag_feedforward(vel: np.ndarray, linear_per_s: float, quad_per_m: float) -> np.ndarray:
    """``c1 v + c2 |v_h| v_h`` for velocity rows ``vel`` (m, n) (the quadratic term on the
    horizontal axes 0 and 1, as the plant's drag law); NaN rows give zeros."""
    v = np.where(np.isfinite(vel), vel, 0.0)
    ff = linear_per_s * v
    if quad_per_m > 0:
        h = min(2, v.shape[1])
        speed = np.linalg.norm(v[:, :h], axis=1, keepdims=True)
        ff[:, :h] += quad_per_m * speed * v[:, :h]
    return ff


def step_setpoints(
    res: StepResult,
    x: np.ndarray,
    period_s: float,
    drag_ff_per_s: float = 0.0,
    drag_ff_quad_per_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The setpoint rows of step ``res`` taken from state ``x``.

    Parameters
    ----------
    res : the scheme's step result.
    x : ndarray (2 n,): the state the step used (position, velocity) [m, m/s].
    period_s : control period Ts [s].
    drag_ff_per_s, drag_ff_quad_per_m : the drag law fed forward, ``c1 v + c2 |v_h| v_h``
        [1/s, 1/m] (module docstring); 0 = none.

    Returns
    -------
    accel : ndarray (m, n): planned accelerations, row 0 exactly ``res.u`` [m/s^2].
    vel : ndarray (m, n): velocity targets at mid-row [m/s] (NaN when ``x`` is not finite).
    ff : ndarray (m, n): the drag feed-forward to add to each row when it is sent [m/s^2].

    A nominal step with a plan gives its whole horizon (m = N); anything else (emergency,
    recovery command, no plan) one row.
    """
    u = np.asarray(res.u, dtype=float).reshape(1, -1)
    n = u.shape[1]
    x = np.asarray(x, dtype=float)
    plan = res.plan
    robust = res.next_state is not None
    if (
        res.mode is Mode.NOMINAL
        and plan is not None
        and plan.feasible
        and plan.inputs_self is not None
        and plan.states_self is not None
        and (np.allclose(plan.inputs_self[0], u[0], atol=1e-9) or robust)
    ):
        acc = np.array(plan.inputs_self, dtype=float)
        acc[0] = u[0]  # bit for bit what is sent (robust: u_0 plus the tube's correction)
        # the plan's velocity midway through each row (a belief model's further states are not
        # sent); for the double integrator that is v_j + u_j Ts / 2
        v_plan = np.array(plan.states_self[:, n : 2 * n], dtype=float)
        vel = 0.5 * (v_plan[:-1] + v_plan[1:])
    else:
        acc = u.copy()
        if np.all(np.isfinite(x)):
            vel = (x[n : 2 * n] + 0.5 * period_s * u[0]).reshape(1, n)
        else:
            vel = np.full_like(u, np.nan)
    ff = drag_feedforward(vel, drag_ff_per_s, drag_ff_quad_per_m)
    return acc, vel, ff
