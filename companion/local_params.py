"""Parameters of P_i(t) from a scenario and its off-line design (Sections III, V): the
paper's, or the robust design's belief model, rows, zones and margins (docs/ROBUST.md).
Split from :mod:`companion.scheme`, which re-exports :func:`local_params`."""

from __future__ import annotations

import numpy as np

from companion.config import Scenario
from companion.local_problem import LocalProblemParams
from companion.robust_design import RobustDesign
from companion.sets import SetsDesign

__all__ = ["local_params"]


def local_params(
    scenario: Scenario,
    design: SetsDesign,
    peer_velocity_resolution_m_s: float = 0.0,
    robust: RobustDesign | None = None,
) -> LocalProblemParams:
    """Parameters of P_i(t) from a scenario and its off-line design (Sections III, V).

    ``peer_velocity_resolution_m_s``: the step of the peers' velocities as received (0 for the
    exact states of ``formation sim``); the right-of-way rule ignores closing speeds below
    twice that (:func:`companion.local_problem.right_of_way_side`). With an active ``robust``
    design the belief model, the robust (16c)(16d) rows and the tightened boxes, zones and
    margins replace the paper's values; no hand-set margin is used then."""
    lim, rhc = scenario.limits, scenario.rhc
    common = dict(
        horizon=rhc.horizon,
        v_emergency_m_s=lim.v_emergency_m_s,
        a_emergency_m_s2=lim.a_emergency_m_s2,
        d_safe_m=rhc.d_safe_m,
        rho=rhc.rho,
        w_formation_keeping=rhc.w_formation_keeping,
        w_formation_flying=rhc.w_formation_flying,
        w_terminal=rhc.w_terminal,
        w_input=rhc.w_input,
        right_of_way=rhc.right_of_way,
        right_of_way_min_closing_m_s=2.0 * peer_velocity_resolution_m_s,
        time_limit_s=rhc.time_limit_s,
        mip_rel_gap=rhc.mip_rel_gap,
    )
    if robust is not None and robust.active:
        return LocalProblemParams(
            model=robust.plan_model,  # positions are stop points (docs/ROBUST.md)
            v_nominal_m_s=robust.v_nominal_m_s,
            a_nominal_m_s2=robust.a_nominal_m_s2,
            xi_v_H=robust.xi_H_half,
            xi_v_h=np.ones(robust.xi_H_half.shape[0]),
            xi_v_symmetric=True,
            zone_half_width_m=robust.zone_half_width_m,
            obstacle_margin_m=robust.obstacle_margin_m,
            K_emergency=robust.K_plan,
            # a neighbour's prediction may reach into an obstacle margin by what the link's
            # rounding and its unknown further states (predicted as 0) can hide; its own
            # P_j(t) keeps the exact row
            neighbour_obstacle_tolerance_m=min(
                rhc.neighbour_obstacle_tolerance_m + robust.peer_extra_effect_m,
                robust.obstacle_margin_m,
            ),
            # X_f in stop-point coordinates where the belief is a double integrator (the
            # design returns None on a lag's further states: no terminal set there)
            terminal_set=rhc.terminal_set,
            **common,
        )
    # a vehicle's emergency region plus its own size must stay clear of obstacles
    obstacle_margin = lim.emergency_box_m + 0.5 * scenario.protection.collision_distance_m
    return LocalProblemParams(
        model=design.model,
        v_nominal_m_s=lim.v_nominal_m_s,
        a_nominal_m_s2=lim.a_nominal_m_s2,
        xi_v_H=design.xi_v.H,
        xi_v_h=design.xi_v.h,
        zone_half_width_m=design.zone.half_width_m,
        obstacle_margin_m=obstacle_margin,
        K_emergency=design.controller.K,
        xi_v_plan_margin=rhc.xi_v_plan_margin,
        neighbour_obstacle_tolerance_m=min(rhc.neighbour_obstacle_tolerance_m, obstacle_margin),
        # the braking terminal set X_f next to obstacles (companion/local_problem_terminal.py,
        # [rhc] terminal_set, on by default since the third liveness round: docs/LIVENESS.md,
        # section 4).
        terminal_set=rhc.terminal_set,
        **common,
    )
