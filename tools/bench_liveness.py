"""``formation bench --only liveness``: dead-lock freedom on random geometry (issue 11).

The geometry-only randomization: :class:`companion.randomize.RandomizeOptions` with every
disturbance zeroed (wind, lag, noise, peer loss and delay), obstacles spread over a 40 s route,
for 6 vehicles (the paper preset as base), 12 (configs/scale_12.toml) and 20 (the first 20 of
configs/scale_50.toml). Each run flies in-process (:func:`companion.team.run_team`), 90 s for
6 vehicles and 150 s for 12 and 20 (``DURATIONS_S``; ``--duration`` overrides), with
the solver time limit lifted, so that the figures do not depend on how busy the machine is.

Per team size: completion rate (formation reached and held), time to formation p50 / p95 and
its ratio to a lower bound, recovery episodes per run, collisions. The lower bound of a run is
the largest over its vehicles of the straight-line time to the slot at the nominal limits:
accelerate at ``a_er / alpha`` to ``v_er / beta``, plus the initial speed all the way, over the
distance between the start and the moving slot (the earliest interception time, by
bisection). Nothing can be faster (Xi_v (7) caps the speed lower still, 1.49 m/s per axis on
the preset against 2.03 m/s nominal); a ratio of 1 is out of reach of any planner that has to
go round others.

A second, tighter bound (:func:`lower_bound_axis_s`) applies the speed cap P_i(t) really has,
per axis (the nominal box and Xi_v), from the initial speed: a vehicle whose slot is ahead in
the direction of flight closes in at ``v_axis - |v_r|`` only. Some random runs cannot be
finished in 90 s by any planner (12-vehicle runs 1 and 3: 90 s and 110 s); ``reachable``
counts the runs whose axis bound plus the hold time fits in the run, and
``completion_reachable`` is the completion among those.

Seeds: campaign seed 1111 (6), 1212 (12), 2020 (20); run k uses the generator of
``tools.montecarlo_cmd.run_seed_sequence(seed, k)``.
"""

from __future__ import annotations

import copy
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.config import DEFAULT_CONFIG, load_scenario, parse_scenario
from companion.randomize import RandomizeOptions

GEOMETRY_ONLY = RandomizeOptions(
    wind_gust_m_s2=(0.0, 0.0),
    inner_loop_tau_s=(0.0, 0.0),
    position_noise_m=(0.0, 0.0),
    velocity_noise_m_s=(0.0, 0.0),
    peer_delay_steps=(0, 0),
    peer_loss=(0.0, 0.0),
    route_duration_s=40.0,
)
SEEDS = {6: 1111, 12: 1212, 20: 2020}
DURATION_S = 90.0
# per team size: the issue's 90 s for 6; the large teams' random slots can lie further ahead
# than any planner with this Xi_v closes in 90 s (12-vehicle runs 1, 3, 7: axis lower bounds
# 90-110 s), so they get 150 s, the same geometry given more time (fly()).
DURATIONS_S = {6: DURATION_S, 12: 150.0, 20: 150.0}
TARGETS = {6: 0.98, 12: 0.95, 20: 0.95}  # completion
TARGET_P50_RATIO = 1.5  # 6 vehicles


def base_scenario(n_vehicles: int):
    """The base a randomized run of ``n_vehicles`` is drawn around."""
    cfg = Path(__file__).resolve().parent.parent / "configs"
    if n_vehicles == 6:
        base = load_scenario(DEFAULT_CONFIG)
    elif n_vehicles == 12:
        base = load_scenario(cfg / "scale_12.toml")
    else:
        big = load_scenario(cfg / "scale_50.toml")
        d = copy.deepcopy(big.raw)
        d["vehicles"] = d["vehicles"][:n_vehicles]
        d["formation"]["slots"] = d["formation"]["slots"][:n_vehicles]
        d["name"] = f"scale_{n_vehicles}"
        base = parse_scenario(d, f"{big.source}#first{n_vehicles}")
    d = copy.deepcopy(base.raw)
    d.setdefault("rhc", {})["time_limit_s"] = 10.0  # never binds: machine-independent figures
    d.setdefault("sim", {})["duration_s"] = DURATION_S
    return parse_scenario(d, base.source)


def scenario(n_vehicles: int, k: int, seed: int | None = None):
    """Run ``k`` of the campaign for ``n_vehicles`` (geometry only)."""
    from tools.montecarlo_cmd import randomized_scenario

    base = base_scenario(n_vehicles)
    s = randomized_scenario(base, SEEDS[n_vehicles] if seed is None else seed, k, GEOMETRY_ONLY)
    return replace(s, name=f"liveness{n_vehicles}_{k}")


def _starts_and_slots(s):
    """(n_axes, reference velocity, [(vehicle, start p0, slot at t = 0)]) of scenario ``s``."""
    n = s.model.dimensions
    r0 = s.formation.reference_start_m[:n]
    rv = s.formation.reference_velocity_m_s[:n]
    rows = [
        (v, v.position_m[:n], r0 + s.formation.slots_m[k][:n]) for k, v in enumerate(s.vehicles)
    ]
    return n, rv, rows


def _earliest(covered) -> float:
    """Earliest t in [0, 1e4] s with ``covered(t)`` (monotone), by bisection."""
    lo, hi = 0.0, 1e4
    for _ in range(60):
        t = 0.5 * (lo + hi)
        if covered(t):
            hi = t
        else:
            lo = t
    return hi


def lower_bound_s(s) -> float:
    """Largest straight-line time of any vehicle to its (moving) slot at the nominal limits."""
    n, rv, rows = _starts_and_slots(s)
    v_max, a_max = s.limits.v_nominal_m_s, s.limits.a_nominal_m_s2
    worst = 0.0
    for v, p0, slot in rows:

        def reach(t):
            # farthest a vehicle gets in t from rest at the nominal limits (2), (3)
            ta = v_max / a_max
            return 0.5 * a_max * t * t if t <= ta else 0.5 * a_max * ta * ta + v_max * (t - ta)

        # the initial speed is credited in full on top (more reach: still a lower bound)
        v0 = float(np.linalg.norm(v.velocity_m_s[:n]))
        # earliest t with reach(t) + v0 t >= |slot(t) - p0|
        hi = _earliest(
            lambda t, p0=p0, slot=slot, reach=reach, v0=v0: (
                reach(t) + v0 * t >= float(np.linalg.norm(slot + rv * t - p0))
            )
        )
        worst = max(worst, hi)
    return worst


def axis_speed_limits_m_s(s, design=None) -> np.ndarray:
    """Largest speed per axis that any plan of P_i(t) can have, (n_axes,) [m/s]: the nominal box
    (2) intersected with Xi_v (16c), which every planned velocity (k >= 0) must satisfy, by LP
    over Xi_v = {H v <= h} (exact for a polytope Xi_v, not only for a box)."""
    from scipy.optimize import linprog

    from companion.sets import design_sets

    design = design if design is not None else design_sets(s)
    n = s.model.dimensions
    H, h = design.xi_v.H, design.xi_v.h
    v_nom = s.limits.v_nominal_m_s
    out = np.full(n, v_nom)
    for a in range(n):
        for sign in (1.0, -1.0):
            c = np.zeros(n)
            c[a] = -sign
            r = linprog(c, A_ub=H, b_ub=h, bounds=[(-v_nom, v_nom)] * n, method="highs")
            if r.status == 0:
                out[a] = min(out[a], abs(float(r.x[a])))
    return out


def lower_bound_axis_s(s, design=None) -> float:
    """Tighter lower bound, per axis: the largest over vehicles and axes of the earliest time at
    which the axis distance to the moving slot can be covered from the initial speed at the
    nominal acceleration up to :func:`axis_speed_limits_m_s`. Each axis is a necessary
    condition on its own, so the maximum over axes is still a lower bound. It is the one a
    planner with this Xi_v can approach: a vehicle whose slot is ahead of it in the direction
    of flight closes in at ``v_axis - |v_r|`` only (0.5 m/s in 12-vehicle run 3), where
    :func:`lower_bound_s` credits the initial speed on top of the full nominal speed."""
    n, rv, rows = _starts_and_slots(s)
    a_max = s.limits.a_nominal_m_s2
    vlim = axis_speed_limits_m_s(s, design)
    tol = s.sim.formation_tolerance_m
    worst = 0.0
    for v, p0, slot in rows:
        for a in range(n):
            # start at the initial speed (towards the slot, credited whichever its sign), speed
            # up at a_max to the cap: no plan is faster than that cap, whatever it starts at
            v0 = abs(float(v.velocity_m_s[a]))
            vm = max(float(vlim[a]), v0)

            def reach(t, vm=vm, v0=v0):
                ta = (vm - v0) / a_max
                if t <= ta:
                    return v0 * t + 0.5 * a_max * t * t
                return v0 * ta + 0.5 * a_max * ta * ta + vm * (t - ta)

            # "in formation" is an error within the tolerance: that much less to go
            hi = _earliest(
                lambda t, a=a, p0=p0, slot=slot, reach=reach: (
                    reach(t) >= abs(float(slot[a] + rv[a] * t - p0[a])) - tol
                )
            )
            worst = max(worst, hi)
    return worst


def fly(
    n_vehicles: int,
    k: int,
    seed: int | None = None,
    terminal_set: bool | None = None,
    duration_s: float = DURATION_S,
) -> dict:
    """Run ``k`` flown in-process for ``duration_s``; ``terminal_set`` overrides the scenario's
    ``[rhc] terminal_set`` (the on / off comparison of BENCHMARKS.md). The geometry does not
    depend on ``duration_s`` (the obstacles are spread over the fixed 40 s route), so a longer
    flight is the same run given more time: the way to fly the 12- and 20-vehicle runs whose
    lower bound exceeds 90 s."""
    from companion.team import run_team, summarize

    s = scenario(n_vehicles, k, seed)
    if terminal_set is not None:
        s = replace(s, rhc=replace(s.rhc, terminal_set=terminal_set))
    if duration_s != DURATION_S:
        s = replace(s, sim=replace(s.sim, duration_s=duration_s))
    t0 = time.perf_counter()
    run = run_team(s, duration_s=duration_s)
    summ = summarize(run)
    tf = summ["time_to_formation_s"]
    lb = lower_bound_s(s)
    lb_axis = lower_bound_axis_s(s, run.design)
    return {
        "vehicles": n_vehicles,
        "run": k,
        "duration_s": duration_s,
        "time_to_formation_s": tf,
        "lower_bound_s": round(lb, 2),
        "ratio": None if tf is None else round(tf / max(lb, 1e-6), 2),
        "lower_bound_axis_s": round(lb_axis, 2),
        "ratio_axis": None if tf is None else round(tf / max(lb_axis, 1e-6), 2),
        "collisions": summ["collisions"],
        "obstacle_intrusions": summ["obstacle_intrusions"],
        "emergency_events": summ["emergency_events"],
        "recoveries": summ["deadlock_recoveries"],
        "min_separation_m": round(summ["min_separation_m"], 2),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def _pct(xs, q):
    return None if not xs else round(float(np.percentile(xs, q)), 1)


def _ratio(rows: list[dict], key: str, q: float):
    xs = [r[key] for r in rows if r.get(key) is not None]
    return None if not xs else round(float(np.percentile(xs, q)), 2)


HOLD_S = 2.0  # the preset's formation_hold_s: a run needs bound + hold <= its duration


def summarize_rows(rows: list[dict]) -> dict:
    done = [r for r in rows if r["time_to_formation_s"] is not None]
    reach = [
        r
        for r in rows
        if r.get("lower_bound_axis_s", 0.0) + HOLD_S <= r.get("duration_s", DURATION_S)
    ]
    tf = [r["time_to_formation_s"] for r in done]
    ratio = [r["ratio"] for r in done]
    return {
        "runs": len(rows),
        "completed": len(done),
        "completion": round(len(done) / max(len(rows), 1), 3),
        "formation_p50_s": _pct(tf, 50),
        "formation_p95_s": _pct(tf, 95),
        "ratio_p50": None if not ratio else round(float(np.percentile(ratio, 50)), 2),
        "ratio_p95": None if not ratio else round(float(np.percentile(ratio, 95)), 2),
        "ratio_axis_p50": _ratio(done, "ratio_axis", 50),
        "ratio_axis_p95": _ratio(done, "ratio_axis", 95),
        # runs that any planner with this Xi_v could finish in the run's time (bound + hold)
        "reachable": len(reach),
        "completion_reachable": round(sum(r in done for r in reach) / max(len(reach), 1), 3),
        "recoveries_per_run": round(float(np.mean([r["recoveries"] for r in rows])), 2)
        if rows
        else None,
        "collisions": sum(r["collisions"] for r in rows),
        "obstacle_intrusions": sum(r["obstacle_intrusions"] for r in rows),
        "never": [r["run"] for r in rows if r["time_to_formation_s"] is None],
    }


def bench_liveness(quick: bool = False, runs: dict[int, int] | None = None) -> dict:
    """Fly ``runs[n]`` scenarios per team size (default 12 / 5 / 3; ``quick``: 3 / 1 / 0)."""
    runs = runs or ({6: 3, 12: 1, 20: 0} if quick else {6: 12, 12: 5, 20: 3})
    out: dict = {"duration_s": DURATIONS_S, "seeds": SEEDS, "sizes": {}}
    table = [
        "| vehicles | duration | runs | completion | reachable runs: completion "
        "| formation p50 / p95 "
        "| ratio to bound p50 / p95 | ratio to axis bound p50 / p95 | recoveries / run "
        "| collisions |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for nv, count in runs.items():
        if count <= 0:
            continue
        rows = [fly(nv, k, duration_s=DURATIONS_S[nv]) for k in range(count)]
        summ = summarize_rows(rows)
        summ["target_completion"] = TARGETS[nv]
        summ["meets_target"] = bool(
            summ["completion"] >= TARGETS[nv]
            and summ["collisions"] == 0
            and (nv != 6 or (summ["ratio_p50"] or np.inf) <= TARGET_P50_RATIO)
        )
        out["sizes"][str(nv)] = {"summary": summ, "rows": rows}
        table.append(
            f"| {nv} | {DURATIONS_S[nv]:g} s | {summ['runs']} | {100 * summ['completion']:.0f} % | "
            f"{summ['reachable']}: {100 * summ['completion_reachable']:.0f} % | "
            f"{summ['formation_p50_s']} / {summ['formation_p95_s']} s | "
            f"{summ['ratio_p50']} / {summ['ratio_p95']} | "
            f"{summ['ratio_axis_p50']} / {summ['ratio_axis_p95']} | {summ['recoveries_per_run']} | "
            f"{summ['collisions']} |"
        )
    out["table"] = "\n".join(table)
    return out


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - thin CLI
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m tools.bench_liveness")
    ap.add_argument("--vehicles", type=int, default=6, choices=sorted(SEEDS))
    ap.add_argument("--runs", default="0:12", help="range a:b of run indices")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument(
        "--terminal-set",
        choices=("on", "off"),
        default=None,
        help="fly P_i(t) with / without the braking terminal set whatever the default "
        "([rhc] terminal_set, docs/LIVENESS.md section 4)",
    )
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        help="flight time per run, s (default 90 for 6 vehicles, 150 for 12 and 20; the same "
        "geometry given more time, for runs whose lower bound exceeds it)",
    )
    args = ap.parse_args(argv)
    if args.duration is None:
        args.duration = DURATIONS_S[args.vehicles]
    if not args.duration > 0:
        ap.error(f"--duration must be a positive number of seconds, got {args.duration}")
    terminal_set = None if args.terminal_set is None else args.terminal_set == "on"
    a, b = (int(x) for x in args.runs.split(":"))
    for k in range(a, b):
        row = fly(args.vehicles, k, args.seed, terminal_set, args.duration)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
