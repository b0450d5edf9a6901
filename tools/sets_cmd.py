"""``formation sets [CONFIG] [--json] [--plot FILE] [--tune]``: the emergency stop off-line.

Prints the LQR gain K (4), the closed-loop eigenvalues, Xi (6)(8) (half-spaces, Gilbert-Tan
iterations, time), the Xi_v bounds (7) per axis in the config's units and SI, the protection
zone (Section V) and the validation result. ``--json`` prints one JSON object (SI) instead;
``--plot FILE`` draws Fig. 1 of the paper; ``--tune`` searches the LQR weights first and
reports the design with the tuned weights.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from companion.config import DEFAULT_CONFIG, ConfigError, EmergencyWeights, load_scenario
from companion.emergency import NotStabilizableError
from companion.sets import SetsDesign, design_sets, tune_weights, vertices

__all__ = ["main", "summary", "plot_fig1"]


def summary(design: SetsDesign, tuned: tuple[EmergencyWeights, float] | None = None) -> dict:
    """The JSON object of ``formation sets --json`` (SI units)."""
    L, v = design.limits, design.validation
    assert v is not None
    ctrl = design.controller
    out = {
        "period_s": design.model.period_s,
        "n_axes": design.model.n_axes,
        "v_emergency_m_s": L.v_emergency_m_s,
        "a_emergency_m_s2": L.a_emergency_m_s2,
        "emergency_box_m": L.emergency_box_m,
        "lqr_q": [design.weights.q_pos, design.weights.q_vel],
        "lqr_r": design.weights.r,
        "K": ctrl.K.tolist(),
        "closed_loop_eigenvalues": [
            [float(z.real), float(z.imag)] for z in np.linalg.eigvals(ctrl.closed_loop_A)
        ],
        "xi_halfspaces": design.xi.n_halfspaces,
        "xi_iterations": design.xi.iterations,
        "xi_computation_s": design.xi.computation_s,
        "xi_axis_halfspaces": [s.n_halfspaces for s in design.xi_axes],
        "xi_v_halfspaces": int(design.xi_v.H.shape[0]),
        "xi_v_max_m_s": [float(b) for b in design.xi_v.box_bound_m_s],
        "protection_half_width_m": design.zone.half_width_m,
        "worst_case_step_m": design.zone.worst_case_step_m,
        "collision_distance_m": design.protection.collision_distance_m,
        "min_separation_m": design.protection.min_separation_m,
        "time_optimal_v_max_m_s": design.time_optimal_v_max_m_s,
        "time_optimal_continuous_m_s": design.time_optimal_continuous_m_s,
        "xi_v_fraction_of_time_optimal": design.fraction_of_time_optimal,
        "validation": {
            "samples": v.samples,
            "violations": v.violations,
            "vertices": v.vertices,
            "steps": v.steps,
            "settling_steps": v.settling_steps,
            "max_position_m": v.max_position_m,
            "max_speed_m_s": v.max_speed_m_s,
            "max_accel_m_s2": v.max_accel_m_s2,
            "tight_axes": v.tight_axes,
            "zone_trials": v.zone_trials,
            "zone_violations": v.zone_violations,
            "zone_min_distance_m": v.zone_min_distance_m,
            "neighbour_overshoot_m": v.neighbour_overshoot_m,
            "ok": v.ok,
        },
    }
    if tuned is not None:
        w, frac = tuned
        out["tuned"] = {"lqr_q": [w.q_pos, w.q_vel], "lqr_r": w.r, "fraction": frac}
    return out


def _human(design: SetsDesign, unit: str, scale: float, src: str, tuned) -> str:
    L, z, v = design.limits, design.zone, design.validation
    assert v is not None
    lines = [f"sets of {src}"]
    if tuned is not None:
        w, frac = tuned
        lines.append(
            f"tuned LQR weights: q_pos={w.q_pos:g} q_vel={w.q_vel:g} r={w.r:g} "
            f"-> Xi_v bound {100 * frac:.1f} % of time-optimal"
        )
    lines.append(
        f"limits: v_er={L.v_emergency_m_s / scale:g} {unit}/s, "
        f"a_er={L.a_emergency_m_s2 / scale:g} {unit}/s^2, "
        f"emergency box {L.emergency_box_m / scale:g} {unit}; Ts={design.model.period_s:g} s"
    )
    wts = design.weights
    lines.append(f"LQR weights (4): q_pos={wts.q_pos:g} q_vel={wts.q_vel:g} r={wts.r:g}")
    lines.append("K =")
    lines += ["  [" + " ".join(f"{k:+.5f}" for k in row) + "]" for row in design.controller.K]
    eig = np.linalg.eigvals(design.controller.closed_loop_A)
    lines.append(
        "closed-loop eigenvalues: " + ", ".join(f"{z.real:.5f}{z.imag:+.5f}j" for z in eig)
    )
    lines.append(
        f"Xi (6)(8): {design.xi.n_halfspaces} half-spaces, {design.xi.iterations} Gilbert-Tan "
        f"iterations, {1000 * design.xi.computation_s:.1f} ms ({design.xi.lp_solves} LPs)"
    )
    if design.decoupled:
        lines.append(
            "  per axis: "
            + ", ".join(f"{s.n_halfspaces} half-spaces/{s.iterations} it" for s in design.xi_axes)
        )
    b = design.xi_v.box_bound_m_s
    lines.append(
        f"Xi_v (7): {design.xi_v.H.shape[0]} half-spaces; per-axis bounds "
        + ", ".join(f"{x / scale:.4f} {unit}/s ({x:.4f} m/s)" for x in b)
    )
    lines.append(
        f"  time-optimal bound {design.time_optimal_v_max_m_s / scale:.4f} {unit}/s "
        f"({design.time_optimal_v_max_m_s:.4f} m/s; continuous sqrt(2ar) "
        f"{design.time_optimal_continuous_m_s:.4f} m/s): Xi_v is "
        f"{100 * design.fraction_of_time_optimal:.1f} % of it"
    )
    lines.append(
        f"protection zone: half-width {z.half_width_m / scale:.4f} {unit} ({z.half_width_m:.4f} m)"
        f" = emergency box {z.emergency_box_m:.4f} + worst-case step {z.worst_case_step_m:.4f}"
        f" (v_max Ts + a_er Ts^2/2) + collision/2 {z.collision_half_m:.4f}"
        f" + min_sep/2 {z.min_separation_m / 2:.4f} m"
    )
    lines.append(
        f"validation: {v.samples} stops ({v.vertices} vertices) x {v.steps} steps: "
        f"{v.violations} violations (max |p| {v.max_position_m:.4f} m, |v| "
        f"{v.max_speed_m_s:.4f} m/s, |a| {v.max_accel_m_s2:.4f} m/s^2); tight on "
        f"{v.tight_axes}/{v.n_axes} axes; zone: {v.zone_trials} pairs, {v.zone_violations} "
        f"collisions, min distance {v.zone_min_distance_m:.4f} m "
        f"(collision {design.protection.collision_distance_m:.4f} m) -> "
        + ("OK" if v.ok else "FAILED")
    )
    return "\n".join(lines)


def plot_fig1(design: SetsDesign, path: str | Path, axis: int = 0, n_trajectories: int = 8):
    """Fig. 1: (p, v) cross-section of Xi for one axis, Xi_v, emergency stops from its boundary.

    The cross-section is the per-axis set (other axes at rest at their stop position).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = design.model
    if design.decoupled:
        V = vertices(design.xi_axes[axis])[:, :2]  # (p, v) of this axis
    else:  # slice of the full set: other states zero
        from companion.sets import InvariantSet

        keep = [m.pos.start + axis, m.vel.start + axis]
        H = design.xi.H[:, keep]
        V = vertices(InvariantSet(H, design.xi.h, 0, 0.0))
    ang = np.arctan2(V[:, 1] / np.ptp(V[:, 1]), V[:, 0] / np.ptp(V[:, 0]))
    V = V[np.argsort(ang)]
    fig, ax = plt.subplots(figsize=(7, 5))
    poly = np.vstack([V, V[:1]])
    ax.fill(poly[:, 0], poly[:, 1], color="tab:blue", alpha=0.15, label="Xi (cross-section)")
    ax.plot(poly[:, 0], poly[:, 1], color="tab:blue", lw=1.5)
    b = design.xi_v.box_bound_m_s[axis]
    ax.plot([0, 0], [-b, b], color="tab:red", lw=4, label=f"Xi_v: |v| <= {b:.3f} m/s")
    L = design.limits
    ax.axvline(L.emergency_box_m, color="k", ls=":", lw=1)
    ax.axvline(-L.emergency_box_m, color="k", ls=":", lw=1, label="emergency box")
    ctrl = design.controller
    steps = 10 * ctrl.settling_steps()
    # starts spread evenly along the boundary (arc length in normalized coordinates)
    scale = np.ptp(V, axis=0)
    seg = np.linalg.norm(np.diff(poly, axis=0) / scale, axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    starts = []
    for s_ in (np.arange(n_trajectories) + 0.5) / n_trajectories * cum[-1]:
        i = min(int(np.searchsorted(cum, s_, side="right")) - 1, len(seg) - 1)
        f = (s_ - cum[i]) / seg[i] if seg[i] > 0 else 0.0
        starts.append(poly[i] + f * (poly[i + 1] - poly[i]))
    for k, pv in enumerate(starts):
        x0 = np.zeros(m.n_states)
        x0[m.pos.start + axis], x0[m.vel.start + axis] = pv
        tr = ctrl.simulate(x0, np.zeros(m.n_states), steps)
        ax.plot(
            tr[:, m.pos.start + axis],
            tr[:, m.vel.start + axis],
            color="tab:green",
            lw=0.9,
            label="emergency stops from the boundary" if k == 0 else None,
        )
        ax.plot(*pv, "o", color="tab:green", ms=4)
    ax.set_xlabel(f"position error p - p(t_e), axis {axis} [m]")
    ax.set_ylabel(f"velocity, axis {axis} [m/s]")
    ax.set_title(
        f"Fig. 1: invariant set Xi of the LQR stop (q_vel={design.weights.q_vel:g}, "
        f"r={design.weights.r:g})"
    )
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation sets", description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG), help="scenario TOML")
    ap.add_argument("--json", action="store_true", help="print one JSON object (SI)")
    ap.add_argument("--plot", metavar="FILE", help="write Fig. 1 (PNG) to FILE")
    ap.add_argument("--tune", action="store_true", help="search the LQR weights first")
    ap.add_argument(
        "--samples", type=int, default=1000, help="states for the robust set's validation"
    )
    args = ap.parse_args(argv)
    try:
        scenario = load_scenario(args.config)
    except ConfigError as e:
        print(f"formation sets: {e}", file=sys.stderr)
        return 2
    tuned = tune_weights(scenario) if args.tune else None
    try:
        design = design_sets(scenario, tuned[0] if tuned else None)
    except NotStabilizableError as e:
        print(f"formation sets: {e}", file=sys.stderr)
        return 2
    if args.plot:
        plot_fig1(design, args.plot)
    robust, rval, rerr = _robust(scenario, design, args.samples)
    if args.json:
        out = summary(design, tuned)
        out["robust"] = robust_summary(robust, rval, rerr)
        print(json.dumps(out))
    else:
        print(_human(design, scenario.length_unit, scenario.unit_scale, args.config, tuned))
        print(_human_robust(robust, rval, rerr))
        if args.plot:
            print(f"Fig. 1 written to {args.plot}")
    assert design.validation is not None
    ok = design.validation.ok and rerr is None and (rval is None or _robust_ok(rval, robust))
    return 0 if ok else 1


def _robust(scenario, design: SetsDesign, samples: int):
    """The robust design and its validation (None when the belief is ideal and undisturbed)."""
    from companion.robust_design import design_robust
    from companion.sets import SetComputationError

    try:
        rd = design_robust(scenario, design)
    except SetComputationError as e:
        return None, None, str(e)
    if not rd.active:
        return rd, None, None
    return rd, rd.validate(scenario, n_samples=samples), None


def _robust_ok(val, rd) -> bool:
    """No disturbance: no violation at all; with Gaussian terms (kappa sigma) each constraint
    at each step is violated at most as often as the two-sided kappa-sigma tail."""
    return val.ok_at(rd.kappa)


def robust_summary(rd, val, err) -> dict:
    if err is not None:
        return {"error": err}
    out = rd.report()
    if val is not None:
        out["validation"] = {
            "states": val.states,
            "sequences": val.sequences,
            "violations": val.violations,
            "checks": val.checks,
            "check_violations": val.check_violations,
            "violation_rate": val.violation_rate,
            "worst_ratio": val.worst,
            "ok": _robust_ok(val, rd),
        }
    return out


def _human_robust(rd, val, err) -> str:
    if err is not None:
        return f"\nRobust design: NONE EXISTS: {err}"
    if not rd.active:
        return (
            "\nRobust design: belief is the ideal double integrator, no disturbance: the sets above"
        )
    r = rd.report()
    lines = [
        "",
        "Robust design (belief: delay {delay_s:g} s, lag {tau_s:g} s, drag {drag_per_s:g} /s; "
        "{states_per_axis} states per axis)".format(**r["belief"]),
        f"  tube (kappa {rd.kappa:g} sigma): position {rd.tube.e_pos_m:.3f} m, velocity "
        f"{rd.tube.e_vel_m_s:.3f} m/s, command {rd.tube.du_m_s2:.3f} m/s^2",
        f"  robust Xi: {rd.xi.G.shape[0]} rows per axis over (p, v, further states); largest "
        f"true speed {rd.v_max_true_m_s:.3f} m/s",
        f"  nominal: |v| <= {rd.v_nominal_m_s:.3f} m/s, |u| <= {rd.a_nominal_m_s2:.3f} m/s^2, "
        f"zone half-width {rd.zone_half_width_m:.3f} m, obstacle margin "
        f"{rd.obstacle_margin_m:.3f} m",
        f"  stop lead {rd.stop_lead_s:.2f} s: r_e = p + lead v, zones and margins around that "
        f"stop point; speed at rest {rd.nominal_speed_at_rest_m_s():.3f} m/s (docs/ROBUST.md)",
    ]
    if val is not None:
        lines.append(
            f"  validation: {val.states} states x {val.sequences // max(val.states, 1)} "
            f"disturbance sequences x 200 steps: {val.violations} trajectories touched a limit, "
            f"{val.violation_rate:.2e} of the step checks (allowed "
            f"{math.erfc(rd.kappa / math.sqrt(2.0)):.2e}), worst ratio {val.worst:.3f}: "
            + ("ok" if _robust_ok(val, rd) else "FAILED")
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
