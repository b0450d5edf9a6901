"""``formation bench --only robustness``: the plant ladder of issue 10.

The paper preset flown by ``formation sim`` on plants that are not the ideal double
integrator, one rung at a time: inner-loop lag, GNSS-like noise, gusts, a lossy and late peer
link, and all of them together. Each rung changes the preset's ``[model]`` / ``[sim]`` keys
exactly as the issue's table does (SI values, converted to the file's feet here); the
controller believes in the plant (``[model] plant = "same"``, the default), so its robust design
(companion/robust_design.py) is derived from the same numbers. The solver time limit is lifted
so that the outcome does not depend on how busy the machine is.

Prints (and returns) emergency events, time to formation, collisions, minimum separation and
dead-lock recovery episodes per rung, next to the targets: at most 8 events and formation
within 27.6 s (1.3 x the ideal 21.2 s) on every rung, the ideal rung unchanged.
"""

from __future__ import annotations

import copy
import time
import tomllib

from companion.config import DEFAULT_CONFIG, FT, parse_scenario

# rung -> ([model] keys, [sim] keys) in SI; lengths are converted to the preset's feet below
RUNGS: dict[str, tuple[dict, dict]] = {
    "ideal": ({}, {}),
    "lag0.1": ({"inner_loop_tau_s": 0.1}, {}),
    "lag0.3": ({"inner_loop_tau_s": 0.3}, {}),
    "lag0.9": ({"inner_loop_tau_s": 0.9}, {}),
    "gnss0.1m": ({}, {"position_noise": 0.1, "velocity_noise": 0.05}),
    "wind0.2": ({}, {"wind_gust": 0.2}),
    "loss20_delay1": ({}, {"peer_loss": 0.2, "peer_delay_steps": 1}),
    "combined": (
        {"inner_loop_tau_s": 0.3},
        {
            "position_noise": 0.1,
            "velocity_noise": 0.05,
            "wind_gust": 0.1,
            "peer_loss": 0.1,
            "peer_delay_steps": 1,
        },
    ),
}
_LENGTH_KEYS = {"position_noise", "velocity_noise", "wind_gust"}
TARGET_EVENTS = 8
TARGET_FORMATION_S = 27.6


def rung_scenario(name: str, duration_s: float = 80.0):
    """The paper preset with rung ``name``'s changes (a validated Scenario)."""
    model, sim = RUNGS[name]
    d = copy.deepcopy(tomllib.loads(DEFAULT_CONFIG.read_text()))
    d["name"] = f"paper_{name}"
    d["model"].update(model)
    d["sim"].update({k: (v / FT if k in _LENGTH_KEYS else v) for k, v in sim.items()})
    d["sim"]["duration_s"] = duration_s
    d["rhc"]["time_limit_s"] = 10.0  # never binds: the figures do not depend on machine speed
    return parse_scenario(d, f"<rung {name}>")


def fly_rung(name: str, duration_s: float = 80.0) -> dict:
    from companion.team import run_team, summarize

    s = rung_scenario(name, duration_s)
    t0 = time.perf_counter()
    try:
        run = run_team(s)
    except Exception as e:  # e.g. no robust Xi for the stated disturbances: reported, not hidden
        return {"rung": name, "error": f"{type(e).__name__}: {e}"}
    summ = summarize(run)
    tf = summ["time_to_formation_s"]
    out = {
        "rung": name,
        "emergency_events": summ["emergency_events"],
        "time_to_formation_s": None if tf is None else round(tf, 1),
        "collisions": summ["collisions"],
        "min_separation_m": round(summ["min_separation_m"], 2),
        "deadlock_recoveries": summ.get("deadlock_recoveries"),
        "solve_p95_ms": round(summ["solve_time_ms"]["p95"], 2),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    out["meets_target"] = bool(
        out["collisions"] == 0
        and out["emergency_events"] <= TARGET_EVENTS
        and tf is not None
        and tf <= TARGET_FORMATION_S
    )
    return out


def bench_robustness(quick: bool = False, rungs: list[str] | None = None) -> dict:
    """Fly every rung (``quick``: 40 s each instead of 80 s)."""
    names = rungs or list(RUNGS)
    rows = [fly_rung(n, 40.0 if quick else 80.0) for n in names]
    table = ["| rung | emergency events | formation | collisions | min sep | recoveries |"]
    table.append("|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            table.append(f"| {r['rung']} | error: {r['error']} | | | | |")
            continue
        tf = "never" if r["time_to_formation_s"] is None else f"{r['time_to_formation_s']} s"
        table.append(
            f"| {r['rung']} | {r['emergency_events']} | {tf} | {r['collisions']} | "
            f"{r['min_separation_m']} m | {r['deadlock_recoveries']} |"
        )
    return {
        "rungs": rows,
        "table": "\n".join(table),
        "rungs_meeting_target": sum(bool(r.get("meets_target")) for r in rows),
        "collisions_total": sum(r.get("collisions", 0) or 0 for r in rows),
    }


def nominal_speed_bound(name: str, emergency_box_ft: float | None = None) -> float:
    """The largest nominal speed at rest that rung ``name``'s robust design allows [m/s]
    (NaN when no robust design exists), optionally with another emergency box."""
    import dataclasses
    import math

    from companion.robust_design import design_robust
    from companion.sets import SetComputationError, design_sets

    s = rung_scenario(name, 10.0)
    if emergency_box_ft is not None:
        lim = dataclasses.replace(s.limits, emergency_box_m=emergency_box_ft * FT)
        s = dataclasses.replace(s, limits=lim)
    try:
        rd = design_robust(s, design_sets(s))
    except SetComputationError:
        return math.nan
    return rd.nominal_speed_at_rest_m_s()


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - thin CLI
    import argparse

    ap = argparse.ArgumentParser(prog="python -m tools.bench_robustness")
    ap.add_argument("rungs", nargs="*", help=f"rungs to fly (default all): {', '.join(RUNGS)}")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--speed-bounds",
        action="store_true",
        help="print each rung's robust nominal speed bound for emergency boxes of 5-10 ft",
    )
    args = ap.parse_args(argv)
    if args.speed_bounds:
        for name in args.rungs or list(RUNGS):
            row = [f"{b:g} ft {nominal_speed_bound(name, b):.2f}" for b in (5, 6, 7, 8, 10)]
            print(f"{name:14s} " + "; ".join(row) + " [m/s]")
        return 0
    out = bench_robustness(args.quick, args.rungs or None)
    print(out["table"])
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
