"""Centralized RHC baseline: one MILP for the whole team (or a stuck cluster).

The decentralized scheme of Section IV solves, for each vehicle i, a local problem P_i(t) (16)
over i and its neighbours, in which i optimizes the inputs of every vehicle of the problem and
(16b) constrains the neighbour-neighbour pairs as well. With *all* other vehicles as neighbours
P_i(t) is therefore the centralized problem of the team: every pair is constrained by (16a)(16b)
with the slacks (19)-(22), every vehicle by (16c)(16d), the obstacles and the boxes (2). This
module flies that problem in receding horizon, the baseline that the paper's remark on the
"centralized recovery" of a dead-lock refers to (Section IV, cases ii and iii):

* every period one :class:`~companion.local_problem.LocalProblem` whose "self" is vehicle 0 and
  whose neighbours are all the other vehicles (all nominal, planned jointly), optionally with a
  longer horizon N and a longer solver time limit than the decentralized P_i(t);
* feasible: every vehicle applies its first planned input (17);
* not feasible (infeasible, time-out without incumbent, solver error): every vehicle applies its
  emergency controller g(x, r_e) (4)(18), with r_e fixed where its emergency began, until the
  problem is feasible again.

Known asymmetry, inherited from the cost of P_i(t): the formation-keeping term
``w_fk |(p_i - p_j) - (s_i - s_j)|_1`` is written for the pairs (self, neighbour) only, so here for
(0, j); the formation-flying and joining terms act on every vehicle's own slot, which is what
defines the formation, so the optimum still drives every vehicle to its slot.

The plant is the one of :func:`companion.team.run_team` (sub-stepped double integrator, optional
unmodelled inner-loop lag, seeded wind gusts and sensor noise); communication is perfect (one
computer, no peer delay or loss). The result is a :class:`~companion.team.TeamRun`, so that
:func:`companion.team.summarize` and the report work unchanged.

Pure: no I/O; the solver time limit is the only clock (inside HiGHS).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from companion.config import Scenario
from companion.local_problem import (
    LocalInput,
    LocalProblemCache,
    LocalProblemParams,
    LocalResult,
    SolveStatus,
)
from companion.scheme import Mode, StepReason, local_params
from companion.sets import SetsDesign, design_sets
from companion.team import TeamRun, plant_model, step_plant

log = logging.getLogger(__name__)

__all__ = ["CentralizedSettings", "centralized_params", "centralized_input", "run_centralized"]

#: default solver wall-time limit of the centralized problem [s]: a baseline, not real time
DEFAULT_TIME_LIMIT_S = 2.0


@dataclass(frozen=True)
class CentralizedSettings:
    """Options of the centralized baseline.

    horizon : int or None
        N of the centralized problem; None: the scenario's (``scenario.rhc.horizon``).
    time_limit_s : float or None
        HiGHS wall-time limit per solve; None: :data:`DEFAULT_TIME_LIMIT_S`.
    mip_rel_gap : float or None
        None: the scenario's.
    param_changes : tuple of (name, value)
        Further :class:`LocalProblemParams` fields to replace (e.g. cost weights), applied last.
    """

    horizon: int | None = None
    time_limit_s: float | None = None
    mip_rel_gap: float | None = None
    param_changes: tuple[tuple[str, object], ...] = ()


def centralized_params(
    scenario: Scenario, design: SetsDesign, settings: CentralizedSettings | None = None
) -> LocalProblemParams:
    """Parameters of the centralized problem: those of P_i(t) with horizon / time limit replaced."""
    st = settings or CentralizedSettings()
    p = local_params(scenario, design)
    changes: dict = {
        "time_limit_s": DEFAULT_TIME_LIMIT_S if st.time_limit_s is None else st.time_limit_s
    }
    if st.horizon is not None:
        changes["horizon"] = int(st.horizon)
    if st.mip_rel_gap is not None:
        changes["mip_rel_gap"] = float(st.mip_rel_gap)
    changes.update(dict(st.param_changes))
    return replace(p, **changes)


def centralized_input(
    scenario: Scenario,
    params: LocalProblemParams,
    t_s: float,
    x: np.ndarray,
    members: np.ndarray | None = None,
    obstacles: np.ndarray | None = None,
) -> LocalInput:
    """The centralized problem at time ``t_s`` as a :class:`LocalInput`.

    Parameters
    ----------
    scenario : Scenario
    params : LocalProblemParams
        From :func:`centralized_params` (its horizon sets the reference length).
    t_s : float
        Scenario time [s].
    x : ndarray, shape (Nv, 2 n_axes)
        States [pos; vel] of every vehicle (rows in scenario order).
    members : ndarray of int, optional
        Rows of the vehicles planned jointly (a cluster); default all. The first is "self".
    obstacles : ndarray, shape (o, 2, n_axes), optional
        Default: the scenario's obstacles.

    Returns
    -------
    LocalInput whose self is ``members[0]`` and whose neighbours are the other members, all
    nominal (so (16a)(16b) cover every pair).
    """
    n = params.n_axes
    N = params.horizon
    rows = np.arange(x.shape[0]) if members is None else np.asarray(members, int)
    f = scenario.formation
    k = np.arange(N + 1)[:, None]
    ref = f.reference_start_m[:n] + f.reference_velocity_m_s[:n] * (t_s + k * params.model.period_s)
    if obstacles is None:
        obstacles = np.array(
            [[ob.min_m[:n], ob.max_m[:n]] for ob in scenario.obstacles], dtype=float
        ).reshape(-1, 2, n)
    ids = [scenario.vehicles[r].id for r in rows]
    nb = rows[1:]
    m = len(nb)
    return LocalInput(
        x_self=np.asarray(x[rows[0], : 2 * n], float),
        x_neighbours=np.asarray(x[nb, : 2 * n], float).reshape(m, 2 * n),
        neighbour_emergency=np.zeros(m, dtype=bool),
        neighbour_r_e=np.zeros((m, 2 * n)),
        self_id=ids[0],
        neighbour_ids=tuple(ids[1:]),
        slot_self_m=f.slots_m[rows[0], :n].astype(float),
        slot_neighbours_m=f.slots_m[nb, :n].astype(float).reshape(m, n),
        reference_m=ref,
        reference_velocity_m_s=f.reference_velocity_m_s[:n].astype(float),
        obstacles=obstacles,
    )


def _plan_arrays(res: LocalResult) -> tuple[np.ndarray, np.ndarray]:
    """Planned states (Nv, N+1, 2n) and inputs (Nv, N, n) of a feasible centralized result."""
    xs = np.concatenate([res.states_self[None], res.states_neighbours], axis=0)
    us = np.concatenate([res.inputs_self[None], res.inputs_neighbours], axis=0)
    return xs, us


_REASON = {
    SolveStatus.INFEASIBLE: StepReason.INFEASIBLE,
    SolveStatus.TIMEOUT: StepReason.TIMEOUT,
}


def run_centralized(
    scenario: Scenario,
    *,
    horizon: int | None = None,
    duration_s: float | None = None,
    design: SetsDesign | None = None,
    time_limit_s: float | None = None,
    mip_rel_gap: float | None = None,
    seed: int | None = None,
    substeps: int = 10,
    keep_plans: bool = True,
    param_changes: dict | None = None,
) -> TeamRun:
    """Fly ``scenario`` under one centralized RHC (the baseline of the dead-lock recovery).

    Parameters
    ----------
    scenario : Scenario
    horizon : int, optional
        N of the centralized problem (default: ``scenario.rhc.horizon``).
    duration_s : float, optional
        Default ``scenario.sim.duration_s``.
    design : SetsDesign, optional
        Off-line design (Xi_v, K, zone); computed (cached) when omitted.
    time_limit_s : float, optional
        Solver limit per period (default :data:`DEFAULT_TIME_LIMIT_S`, longer than the real-time
        limit of P_i(t): this is an off-line baseline; the measured solve times are reported).
    mip_rel_gap : float, optional
    seed : int, optional
        Plant noise seed (default ``scenario.sim.seed``).
    substeps : int
        Plant sub-steps per period.
    keep_plans : bool
        Keep every period's joint plan in ``extras["plans"]``.
    param_changes : dict, optional
        Further :class:`LocalProblemParams` fields to replace (e.g. ``{"w_formation_flying":
        0.0}``); default none: the cost of P_i(t) unchanged.

    Returns
    -------
    TeamRun
        As :func:`companion.team.run_team`. ``mode`` is the same for every vehicle (all
        nominal, or all in emergency); ``reason`` the centralized solve's outcome for everyone;
        ``neighbours`` the other vehicles; ``solve_ms`` the centralized solve time repeated in
        every vehicle's column. ``extras``: ``"centralized": True``, ``"horizon"``,
        ``"time_limit_s"``, ``"solve_ms"`` (T,) one value per period, ``"status"`` (T,) solver
        status values, ``"objective"`` (T,) (nan when not feasible), ``"plans"`` list of (T,)
        arrays (Nv, N+1, 2n) or None, ``"recovery_starts"`` [] (no dead-lock recovery).
    """
    s = scenario
    design = design if design is not None else design_sets(s)
    params = centralized_params(
        s,
        design,
        CentralizedSettings(
            horizon, time_limit_s, mip_rel_gap, tuple(sorted((param_changes or {}).items()))
        ),
    )
    cache = LocalProblemCache(params)
    n = s.model.dimensions
    nv = s.n_vehicles
    ts = s.model.period_s
    T = int(round((duration_s if duration_s is not None else s.sim.duration_s) / ts))
    rng = np.random.default_rng(s.sim.seed if seed is None else seed)
    plant = plant_model(s, substeps)
    ns = plant.n_states
    a_lim = s.limits.a_emergency_m_s2
    ctrl = design.controller

    x = np.zeros((nv, ns))
    for k, v in enumerate(s.vehicles):
        x[k, :n] = v.position_m[:n]
        x[k, n : 2 * n] = v.velocity_m_s[:n]
    down = np.array([v.position_m[2] for v in s.vehicles])
    ids = [v.id for v in s.vehicles]

    def full3(p: np.ndarray) -> np.ndarray:
        """(Nv, n) -> (Nv, 3) with the held altitude on planar scenarios."""
        return p if n == 3 else np.column_stack([p, down])

    t_arr = np.zeros(T)
    pos = np.zeros((T, nv, 3))
    vel = np.zeros((T, nv, 3))
    u_arr = np.zeros((T, nv, n))
    mode = np.zeros((T, nv), dtype=int)
    solve_ms = np.zeros((T, nv))
    r_e_arr = np.full((T, nv, n), np.nan)
    reasons: list[list[str]] = []
    nbr_log: list[list[tuple[int, ...]]] = []
    fine_t = np.zeros(T * substeps + 1)
    fine = np.zeros((T * substeps + 1, nv, 3))
    fine[0] = full3(x[:, :n])
    step_ms = np.zeros(T)
    status: list[str] = []
    objective = np.full(T, np.nan)
    plans: list[np.ndarray | None] = []
    others = [tuple(i for i in ids if i != j) for j in ids]

    r_e: np.ndarray | None = None  # (Nv, n) while the team is in emergency
    prev: LocalResult | None = None
    for step in range(T):
        t = step * ts
        t_arr[step] = t
        pos[step] = full3(x[:, :n])
        vel[step, :, :n] = x[:, n : 2 * n]
        meas = x[:, : 2 * n].copy()
        if s.sim.position_noise_m > 0:
            meas[:, :n] += rng.normal(0, s.sim.position_noise_m, (nv, n))
        if s.sim.velocity_noise_m_s > 0:
            meas[:, n:] += rng.normal(0, s.sim.velocity_noise_m_s, (nv, n))

        res = cache.solve(centralized_input(s, params, t, meas), warm_start=prev)
        step_ms[step] = 1e3 * res.stats.solve_time_s
        status.append(res.status.value)
        if res.feasible:
            prev = res
            xs, us = _plan_arrays(res)
            u = us[:, 0, :].copy()
            if r_e is not None:
                log.info("centralized: feasible again at t=%.2f s", t)
            r_e = None
            reason = StepReason.FEASIBLE
            objective[step] = res.objective
            plans.append(xs if keep_plans else None)
        else:
            prev = None
            reason = _REASON.get(res.status, StepReason.SOLVER_ERROR)
            if r_e is None:
                log.info("centralized: %s at t=%.2f s -> emergency stop", reason.value, t)
                r_e = meas[:, :n].copy()
            r_full = np.zeros((nv, 2 * n))
            r_full[:, :n] = r_e
            u = ctrl.u(meas, r_full)
            plans.append(None)
        u_arr[step] = u
        mode[step] = int(Mode.NOMINAL if r_e is None else Mode.EMERGENCY)
        solve_ms[step] = step_ms[step]
        if r_e is not None:
            r_e_arr[step] = r_e
        reasons.append([reason.value] * nv)
        nbr_log.append(list(others))

        x, sub_states = step_plant(plant, x, u, a_lim, s.sim.wind_gust_m_s2, rng, substeps)
        for sub in range(substeps):
            idx = step * substeps + sub + 1
            fine_t[idx] = t + (sub + 1) * plant.period_s
            fine[idx] = full3(sub_states[sub, :, :n])

    return TeamRun(
        scenario=s,
        t_s=t_arr,
        pos_m=pos,
        vel_m_s=vel,
        u_m_s2=u_arr,
        mode=mode,
        reason=reasons,
        neighbours=nbr_log,
        solve_ms=solve_ms,
        fine_t_s=fine_t,
        fine_pos_m=fine,
        design=design,
        r_e_m=r_e_arr,
        extras={
            "centralized": True,
            "horizon": params.horizon,
            "time_limit_s": params.time_limit_s,
            "solve_ms": step_ms,
            "status": status,
            "objective": objective,
            "plans": plans,
            "recovery_starts": [],
        },
    )
