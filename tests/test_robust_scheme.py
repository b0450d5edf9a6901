"""The robust scheme (issue 10): plans from the nominal state under tightened constraints.

Each test flies the same disturbed scenario twice: with the robust design (the default: the
controller believes in the plant and its noise) and with the paper's scheme (``[model] plant =
"ideal"``: it believes in the exact double integrator). The robust run must do what the
nominal one cannot.
"""

import numpy as np
import pytest

from companion.robust_design import design_robust
from companion.scheme import VehicleScheme
from companion.sets import design_sets
from companion.team import run_team, summarize
from tests.scenarios import base_dict, parse_scenario


def _cruise(speed: float, v0: float, belief_ideal: bool, noise: tuple[float, float]):
    """One vehicle cruising north with the formation reference at ``speed`` [m/s]."""
    d = base_dict()
    d["name"] = "cruise"
    d["formation"] = {
        "reference_start": [0.0, 0.0],
        "reference_velocity": [speed, 0.0],
        "slots": [[0.0, 0.0]],
    }
    d["vehicles"] = [{"id": 1, "position": [0.0, 0.0], "velocity": [v0, 0.0]}]
    d["sim"].update(
        duration_s=30.0,
        seed=3,
        position_noise=noise[0],
        velocity_noise=noise[1],
    )
    d["rhc"]["time_limit_s"] = 10.0  # never binds: the outcome must not depend on the machine
    if belief_ideal:
        d["model"]["plant"] = "ideal"
    return parse_scenario(d, "<cruise>")


def _transitions(run) -> int:
    m = run.mode[:, 0]
    return int(np.sum(m[1:] != m[:-1]))


def test_noise_near_the_xi_v_boundary_makes_the_paper_scheme_stop_but_not_the_robust_one():
    noise = (0.05, 0.05)
    nominal = run_team(_cruise(1.45, 1.45, belief_ideal=True, noise=noise))
    robust = run_team(_cruise(1.45, 1.45, belief_ideal=False, noise=noise))
    assert summarize(nominal)["emergency_events"] >= 3  # measured speed outside Xi_v at k = 0
    s = summarize(robust)
    assert s["emergency_events"] == 0
    assert s["time_to_formation_s"] is not None


def test_leaving_an_emergency_does_not_flap_at_the_xi_boundary():
    # the vehicle starts faster than Xi_v allows: it stops, and once P_i(t) is feasible again it
    # stays nominal; the paper's scheme with the same noise switches back and forth
    noise = (0.02, 0.04)
    robust = run_team(_cruise(1.45, 1.75, belief_ideal=False, noise=noise), check=False)
    nominal = run_team(_cruise(1.45, 1.75, belief_ideal=True, noise=noise), check=False)
    assert _transitions(robust) <= 2
    assert _transitions(nominal) > 2


def test_the_robust_design_is_inactive_for_the_ideal_plant_and_tightens_otherwise():
    s = _cruise(1.0, 1.0, belief_ideal=True, noise=(0.0, 0.0))
    d = design_sets(s)
    assert not design_robust(s, d).active
    assert VehicleScheme(s, 0, design=d).estimator is None  # the paper's scheme, bit for bit
    noisy = _cruise(1.0, 1.0, belief_ideal=False, noise=(0.1, 0.05))
    rd = design_robust(noisy, design_sets(noisy))
    assert rd.active
    assert rd.tube.e_pos_m > 0
    assert rd.zone_half_width_m > d.zone.half_width_m
    assert rd.obstacle_margin_m > s.limits.emergency_box_m + 0.5 * s.protection.collision_distance_m
    assert rd.v_nominal_m_s < s.limits.v_nominal_m_s


def test_a_robust_vehicle_tells_its_peers_the_nominal_state_it_plans_from():
    s = _cruise(1.0, 1.0, belief_ideal=False, noise=(0.1, 0.05))
    v = VehicleScheme(s, 0)
    rng = np.random.default_rng(0)
    x = np.array([0.0, 0.0, 1.0, 0.0])
    prev = None
    for k in range(5):
        meas = x + np.concatenate([rng.normal(0, 0.1, 2), rng.normal(0, 0.05, 2)])
        told = v.broadcast_state(meas)
        res = v.step(0.2 * k, meas, [])
        if prev is not None:  # the previous plan's x_1, not the noisy measurement
            np.testing.assert_allclose(told, prev[:4])
            assert not np.allclose(told, meas)
        prev = res.next_state
        x = x + np.array([0.2 * x[2], 0.2 * x[3], 0.0, 0.0])


def test_symmetric_xi_rows_are_the_same_constraint_as_both_halves():
    """P_i(t) writes the robust (16c) rows as ranged rows; the same set as the +/- pairs."""
    import dataclasses

    from companion.local_problem import LocalProblem
    from companion.scheme import PeerInfo, local_params

    d = base_dict()
    d["model"]["inner_loop_tau_s"] = 0.3
    d["rhc"]["time_limit_s"] = 10.0
    d["formation"] = {
        "reference_start": [0.0, 0.0],
        "reference_velocity": [1.0, 0.0],
        "slots": [[0.0, 0.0], [0.0, 6.0]],
    }
    d["vehicles"] = [
        {"id": 1, "position": [0.0, 0.0], "velocity": [1.0, 0.0]},
        {"id": 2, "position": [0.0, 6.0], "velocity": [1.0, 0.0]},
    ]
    s = parse_scenario(d, "<sym>")
    design = design_sets(s)
    rd = design_robust(s, design)
    half = local_params(s, design, robust=rd)
    assert half.xi_v_symmetric and half.xi_v_H.shape[0] * 2 == rd.xi_H.shape[0]
    both = dataclasses.replace(half, xi_v_H=rd.xi_H, xi_v_h=rd.xi_h, xi_v_symmetric=False)
    scheme = VehicleScheme(s, 0, design=design)
    rng = np.random.default_rng(5)
    seen = set()
    for _ in range(12):
        x = np.zeros(rd.model.n_states)
        x[:4] = [0.0, 0.0, rng.uniform(0.0, 1.6), rng.uniform(-0.6, 0.6)]
        x[4:6] = rng.uniform(-0.6, 0.6, 2)  # the achieved acceleration
        peer = PeerInfo(id=2, x=np.array([rng.uniform(-3, 3), 6.0, 1.0, 0.0]))
        inp, _, _ = scheme.local_input(0.0, x, [peer])
        a = LocalProblem(half, 1, 0).solve(inp)
        b = LocalProblem(both, 1, 0).solve(inp)
        assert a.status is b.status
        seen.add(a.feasible)
        if a.feasible:
            assert a.objective == pytest.approx(b.objective, rel=1e-6, abs=1e-6)
    assert seen == {True, False}  # the instances test both verdicts
