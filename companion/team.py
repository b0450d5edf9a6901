"""In-process team simulation: every vehicle's scheme, one plant per vehicle, no sockets.

Each vehicle runs its own :class:`~companion.scheme.VehicleScheme` on its own view of the others
(states as last received, optionally delayed and lost, dead-reckoned by their age). The plant is
the linear model integrated on ``substeps`` sub-intervals of each period, with an optional
first-order inner-loop lag that the controller does not model, seeded wind gusts and sensor
noise. Collisions and the minimum separation are measured on the sub-interval samples by
:func:`separation_stats`, written independently of the controller.

Deterministic for a given scenario and seed: the only randomness is ``numpy.random.default_rng``.
Solver wall time is the one measured quantity that varies between runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.config import Scenario
from companion.model import double_integrator, double_integrator_with_lag
from companion.plant import Plant, PlantParams
from companion.preflight import preflight
from companion.scheme import Mode, PeerInfo, StepReason, StepResult, VehicleScheme
from companion.setpoints import step_setpoints
from companion.sets import SetsDesign, design_sets

__all__ = [
    "TeamRun",
    "run_team",
    "step_plant",
    "plant_model",
    "plant_params_from_scenario",
    "separation_stats",
    "time_to_formation",
    "summarize",
]


@dataclass
class TeamRun:
    """Everything a run produced. Arrays indexed [step, vehicle, ...]; ``fine_pos_m`` holds the
    plant positions at every sub-step (for collision checks and plots)."""

    scenario: Scenario
    t_s: np.ndarray  # (T,)
    pos_m: np.ndarray  # (T, Nv, 3) measured-free true positions at the start of each step
    vel_m_s: np.ndarray  # (T, Nv, 3)
    u_m_s2: np.ndarray  # (T, Nv, n_axes) commanded acceleration
    mode: np.ndarray  # (T, Nv) logic state
    reason: list[list[str]]  # (T, Nv)
    neighbours: list[list[tuple[int, ...]]]  # (T, Nv) neighbour ids
    solve_ms: np.ndarray  # (T, Nv)
    fine_t_s: np.ndarray  # (T * substeps + 1,)
    fine_pos_m: np.ndarray  # (T * substeps + 1, Nv, 3)
    design: SetsDesign
    r_e_m: np.ndarray  # (T, Nv, n_axes) emergency reference (nan when nominal)
    extras: dict = field(default_factory=dict)

    @property
    def ids(self) -> list[int]:
        return [v.id for v in self.scenario.vehicles]


def plant_model(s: Scenario, substeps: int):
    dt = s.model.period_s / substeps
    n = s.model.dimensions
    if s.model.inner_loop_tau_s > 0:
        return double_integrator_with_lag(dt, s.model.inner_loop_tau_s, n)
    return double_integrator(dt, n)


def plant_params_from_scenario(s: Scenario) -> PlantParams:
    """The plant of the scenario: its ``[plant]`` preset with the section's overrides (older
    files: ``[model] inner_loop_tau_s`` as the lag and the ``[sim]`` noise and gust, a white
    gust redrawn every control period, as before)."""
    from companion.plant import PRESETS

    cfg = s.plant
    base = PRESETS.get(cfg.preset, PRESETS["ideal"])
    shared = (
        "delay_s",
        "tau_s",
        "jerk_limit_m_s3",
        "drag_per_s",
        "accel_limit_m_s2",
        "wind_gust_m_s2",
        "wind_tau_s",
        "position_noise_m",
        "velocity_noise_m_s",
        "nav_velocity_error_m_s",
        "nav_velocity_error_east_m_s",
        "nav_velocity_error_tau_s",
        "nav_position_error_m",
        "nav_position_error_tau_s",
        "nav_error_shared",
        "nav_accel_underread_s",
        "nav_accel_underread_east_s",
        "nav_accel_underread_tau_s",
    )
    name = cfg.preset
    if name == "ideal" and cfg.tau_s > 0:
        name = "legacy-lag"
    return base.with_(preset=name, **{f: getattr(cfg, f) for f in shared})


def step_plant(
    plant,
    x: np.ndarray,
    u: np.ndarray,
    a_limit_m_s2: float,
    gust_std_m_s2: float,
    rng: np.random.Generator,
    substeps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """One control period of every vehicle's plant.

    The commanded acceleration ``u`` (Nv, n_axes) is saturated at the physical (emergency)
    limit and held over ``substeps`` steps of ``plant``; a seeded wind gust, drawn once per
    period, is a disturbance acceleration that bypasses the inner-loop lag.

    Returns the new states (Nv, n_states) and the states after every sub-step
    (substeps, Nv, n_states).
    """
    n = plant.n_axes
    nv = x.shape[0]
    gust = rng.normal(0, gust_std_m_s2, (nv, n)) if gust_std_m_s2 > 0 else None
    u_apply = np.clip(u, -a_limit_m_s2, a_limit_m_s2)
    out = np.empty((substeps,) + x.shape)
    dt = plant.period_s
    for sub in range(substeps):
        if gust is not None:
            x[:, n : 2 * n] += gust * dt
            x[:, :n] += 0.5 * gust * dt**2
        x = x @ plant.A.T + u_apply @ plant.B.T
        out[sub] = x
    return x, out


def run_team(
    scenario: Scenario,
    *,
    design: SetsDesign | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    substeps: int = 10,
    progress: Callable[[int, int], None] | None = None,
    initial_states: np.ndarray | None = None,
    check: bool = True,
    plant: PlantParams | None = None,
) -> TeamRun:
    """Fly ``scenario`` in-process.

    Parameters
    ----------
    scenario : Scenario
    design : SetsDesign, optional
        Off-line design; computed (cached) when omitted.
    duration_s : float, optional
        Defaults to ``scenario.sim.duration_s``.
    seed : int, optional
        Defaults to ``scenario.sim.seed``.
    substeps : int
        Plant integration sub-steps per control period.
    progress : callable(step, total), optional
    initial_states : ndarray, shape (Nv, 2 n_axes), optional
        Override the configured initial states (team frame).
    check : bool
        Refuse a scenario that cannot start safely (:func:`companion.preflight.preflight`).
    plant : PlantParams, optional
        What the vehicles really are (:mod:`companion.plant`); default
        :func:`plant_params_from_scenario` (the legacy ``[model]``/``[sim]`` keys).

    Raises
    ------
    UnsafeScenarioError
        From the pre-flight check.
    """
    s = scenario
    design = design if design is not None else design_sets(s)
    if check:
        preflight(s, design)
    n = s.model.dimensions
    nv = s.n_vehicles
    ts = s.model.period_s
    T = int(round((duration_s if duration_s is not None else s.sim.duration_s) / ts))
    rng = np.random.default_rng(s.sim.seed if seed is None else seed)
    pp = plant if plant is not None else plant_params_from_scenario(s)
    p0 = np.array([v.position_m[:n] for v in s.vehicles], dtype=float)
    v0 = np.array([v.velocity_m_s[:n] for v in s.vehicles], dtype=float)
    if initial_states is not None:
        p0, v0 = initial_states[:, :n].copy(), initial_states[:, n : 2 * n].copy()
    truth = Plant(pp, p0, v0, ts / substeps, seed=s.sim.seed if seed is None else seed)
    x = truth.state()
    x_used = x[:, : 2 * n].copy()  # the state each companion stepped from (its setpoints)
    drag_ff = (s.belief.drag_ff_per_s, s.belief.drag_ff_quad_per_m)
    down = np.array([v.position_m[2] for v in s.vehicles])  # planar: altitude held

    schemes = [VehicleScheme(s, k, design=design) for k in range(nv)]
    ids = [v.id for v in s.vehicles]
    a_lim = s.limits.a_emergency_m_s2

    # what each vehicle last received of each other: (time, state, emergency, r_e)
    last_rx: list[list[tuple[float, np.ndarray, bool, np.ndarray | None] | None]] = [
        [None] * nv for _ in range(nv)
    ]
    history: list[list[tuple[np.ndarray, bool, np.ndarray | None]]] = []
    prev_results: list[StepResult | None] = [None] * nv
    recovery_starts: list[tuple[float, tuple[int, ...]]] = []

    def full3(p2: np.ndarray, k: int) -> np.ndarray:
        return p2 if n == 3 else np.array([p2[0], p2[1], down[k]])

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
    for k in range(nv):
        fine[0, k] = full3(x[k, :n], k)

    for step in range(T):
        t = step * ts
        t_arr[step] = t
        x = truth.state()
        for k in range(nv):
            pos[step, k] = full3(x[k, :n], k)
            vel[step, k, :n] = x[k, n : 2 * n]

        # what everybody broadcasts this period (true state; noise is added per receiver below)
        bc = []
        for k in range(nv):
            pr = prev_results[k]
            em = pr is not None and pr.mode is Mode.EMERGENCY
            # robust mode broadcasts the nominal state (what the peer plans from), else the state
            xb = pr.next_state if pr is not None and pr.next_state is not None else x[k, : 2 * n]
            bc.append((np.array(xb, dtype=float), em, None if pr is None else pr.r_e_pos_m))
        history.append(bc)
        src = history[max(0, step - s.sim.peer_delay_steps)]
        t_src = max(0, step - s.sim.peer_delay_steps) * ts

        step_results = []
        # radio range of the sim: 2 d_min, every neighbour candidate and its own neighbours (the
        # one hop a dead-lock cluster needs); farther vehicles cannot enter P_i(t) and are not
        # heard, which keeps a vehicle's cost per step bounded as the team grows
        P = x[:, :n]
        hear = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2) <= 2.0 * s.rhc.d_min_m
        for i in range(nv):
            near = np.flatnonzero(hear[i])
            for j in near:
                if j != i and (s.sim.peer_loss == 0 or rng.random() >= s.sim.peer_loss):
                    last_rx[i][j] = (t_src, src[j][0], src[j][1], src[j][2])
            peers = []
            for j in near:
                if j == i or last_rx[i][j] is None:
                    continue
                t_rx, xj, em, rej = last_rx[i][j]
                age = t - t_rx
                xj = xj.copy()
                xj[:n] += xj[n : 2 * n] * age  # dead-reckon by constant velocity over its age
                peers.append(
                    PeerInfo(
                        id=ids[j],
                        x=xj,
                        emergency=em,
                        r_e_pos_m=rej,
                        stale=age > s.rhc.peer_timeout_s,
                        age_s=age,
                    )
                )
            meas = np.concatenate(truth.measure(rng, i))
            x_used[i] = meas[: 2 * n]
            res = schemes[i].step(t, meas, peers)
            step_results.append(res)

        reasons.append([r.reason.value for r in step_results])
        nbr_log.append([r.neighbours for r in step_results])
        for i, r in enumerate(step_results):
            u_arr[step, i] = r.u
            mode[step, i] = int(r.mode)
            solve_ms[step, i] = 1e3 * r.solve_time_s
            if r.r_e_pos_m is not None:
                r_e_arr[step, i] = r.r_e_pos_m
        for i, r in enumerate(step_results):
            if (
                prev_results[i] is not None
                and r.recovery_episodes > prev_results[i].recovery_episodes
            ):
                order = schemes[i].recovery.order if schemes[i].recovery else ()
                recovery_starts.append((t, tuple(order) or (ids[i],)))
            elif prev_results[i] is None and r.recovery_episodes > 0:
                recovery_starts.append((t, (ids[i],)))
        prev_results = step_results

        # plant: the commanded acceleration, saturated at the physical (emergency) limit and
        # held over the period; the gust is drawn once per period
        truth.update_wind(rng, ts)
        truth.nav_error(rng, ts)  # the stack's estimate error (no draw when it has none)
        u_apply = np.clip(u_arr[step], -a_lim, a_lim)
        # what the companion sends (companion/setpoints.py): row 0's mid-period velocity target
        # and the drag feed-forward, held over the period as the stack holds a setpoint
        v_target = np.full((nv, n), np.nan)
        for i, r in enumerate(step_results):
            _, vel_rows, ff_rows = step_setpoints(r, x_used[i], ts, *drag_ff)
            v_target[i] = vel_rows[0]
            u_apply[i] += ff_rows[0]
        for sub in range(substeps):
            if pp.setpoint_mode == "velocity_ff":
                truth.step(u_apply, v_target)
            else:
                truth.step(u_apply)
            idx = step * substeps + sub + 1
            fine_t[idx] = t + (sub + 1) * truth.dt_s
            for k in range(nv):
                fine[idx, k] = full3(truth.p[k], k)
        if progress is not None:
            progress(step + 1, T)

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
        extras={"recovery_starts": recovery_starts},
    )


def separation_stats(
    positions_m: np.ndarray, collision_distance_m: float, n_axes: int = 3
) -> tuple[float, list[tuple[int, int]]]:
    """Minimum pairwise distance and the pairs that ever came closer than the collision distance.

    Parameters
    ----------
    positions_m : ndarray, shape (T, Nv, 3)
    collision_distance_m : float
    n_axes : int
        Axes used for the distance (2 for planar scenarios).

    Returns
    -------
    (min_separation_m, [(a, b), ...]) with row indices a < b.
    """
    P = positions_m[:, :, :n_axes]
    nv = P.shape[1]
    best = np.inf
    pairs = []
    for a in range(nv):
        for b in range(a + 1, nv):
            d = np.linalg.norm(P[:, a] - P[:, b], axis=1)
            dmin = float(np.min(d))
            best = min(best, dmin)
            if dmin < collision_distance_m:
                pairs.append((a, b))
    return best, pairs


def time_to_formation(run: TeamRun) -> float | None:
    """First time from which every slot error stays within the tolerance for the hold time."""
    s = run.scenario
    n = s.model.dimensions
    ref = s.formation.reference_start_m[:n] + np.outer(
        run.t_s, s.formation.reference_velocity_m_s[:n]
    )
    err = run.pos_m[:, :, :n] - ref[:, None, :] - s.formation.slots_m[None, :, :n]
    ok = np.all(np.linalg.norm(err, axis=2) <= s.sim.formation_tolerance_m, axis=1)
    hold = int(np.ceil(s.sim.formation_hold_s / s.model.period_s))
    run_len = 0
    for k, good in enumerate(ok):
        run_len = run_len + 1 if good else 0
        if run_len >= max(hold, 1):
            return float(run.t_s[k - run_len + 1])
    return None


def _obstacle_intrusions(run: TeamRun) -> int:
    s = run.scenario
    n = s.model.dimensions
    half = 0.5 * s.protection.collision_distance_m
    count = 0
    for ob in s.obstacles:
        lo, hi = ob.min_m[:n] - half, ob.max_m[:n] + half
        inside = np.all((run.fine_pos_m[:, :, :n] > lo) & (run.fine_pos_m[:, :, :n] < hi), axis=2)
        count += int(np.sum(np.any(inside, axis=0)))
    return count


def _count_episodes(run: TeamRun) -> int:
    """Recovery episodes of the team: starts seen by members of one cluster within one window
    count once (each member detects the same dead-lock from the same shared data)."""
    starts = run.extras.get("recovery_starts", [])
    window = run.scenario.rhc.deadlock_window_s
    merged: list[tuple[float, frozenset]] = []
    for t, order in sorted(starts, key=lambda e: e[0]):
        key = frozenset(order)
        if not any(abs(t - t0) <= window and (key & k0) for t0, k0 in merged):
            merged.append((t, key))
    return len(merged)


def summarize(run: TeamRun) -> dict:
    """The summary of DESIGN §1 (keys shared with ``formation launch``)."""
    s = run.scenario
    n = s.model.dimensions
    min_sep, pairs = separation_stats(run.fine_pos_m, s.protection.collision_distance_m, n)
    entered = np.diff(np.vstack([np.zeros((1, s.n_vehicles), int), run.mode]), axis=0) == 1
    # holds ordered by the dead-lock recovery are not emergencies of the scheme
    hold = np.array([[r == StepReason.RECOVERY_HOLD.value for r in row] for row in run.reason])
    entered &= ~hold.reshape(entered.shape)
    solved = np.array([[r != StepReason.BAD_STATE.value for r in row] for row in run.reason])
    solve = run.solve_ms[solved] if solved.size else np.zeros(0)
    reasons = [r for row in run.reason for r in row]
    ttf = time_to_formation(run)
    per_vehicle_em = {str(v.id): int(entered[:, k].sum()) for k, v in enumerate(s.vehicles)}
    return {
        "scenario": s.name,
        "vehicles": s.n_vehicles,
        "steps": int(len(run.t_s)),
        "period_s": s.model.period_s,
        "duration_s": float(len(run.t_s) * s.model.period_s),
        "collisions": len(pairs),
        "collision_pairs": [[s.vehicles[a].id, s.vehicles[b].id] for a, b in pairs],
        "min_separation_m": float(min_sep),
        "collision_distance_m": s.protection.collision_distance_m,
        "obstacle_intrusions": _obstacle_intrusions(run),
        "emergency_events": int(entered.sum()),
        "emergency_events_per_vehicle": per_vehicle_em,
        "emergency_steps": int(run.mode.sum() - hold.sum()),
        "recovery_hold_steps": int(hold.sum()),
        "time_to_formation_s": ttf,
        "solve_time_ms": {
            "p50": float(np.percentile(solve, 50)) if solve.size else None,
            "p95": float(np.percentile(solve, 95)) if solve.size else None,
            "max": float(np.max(solve)) if solve.size else None,
        },
        "deadline_misses": reasons.count(StepReason.TIMEOUT.value),
        "deadline_miss_rate": reasons.count(StepReason.TIMEOUT.value) / max(len(reasons), 1),
        "infeasible_steps": reasons.count(StepReason.INFEASIBLE.value),
        "solver_errors": reasons.count(StepReason.SOLVER_ERROR.value),
        "deadlock_recoveries": _count_episodes(run),
    }
