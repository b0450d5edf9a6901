"""Xi (6)(8), Xi_v (7), protection zone (Section V), validation, tuning and `formation sets`.

Expected values come from independent computations in this file: LPs written here, stops
simulated with the model and the gain only, bisection on simulated stops, closed-form kinematics.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from companion.config import DEFAULT_CONFIG, EmergencyWeights, load_scenario
from companion.emergency import EmergencyController, NotStabilizableError, lqr_gain
from companion.model import LinearModel, double_integrator, double_integrator_with_lag
from companion.sets import (
    InvariantSet,
    axis_indices,
    clear_cache,
    design_sets,
    design_sets_for,
    product_of_axes,
    section_bound,
    set_contains_set,
    time_optimal_speed,
    tune_weights,
    validate,
    vertices,
)
from tools import sets_cmd

PRESET = Path(__file__).resolve().parents[1] / "configs" / "paper_six_uav.toml"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(PRESET)


@pytest.fixture(scope="module")
def design(scenario):
    return design_sets(scenario)


def _limits_ok(design, traj, rtol=1e-7):
    """Stop trajectory (T, q, n) in error coordinates within (3)(8), per start (q,)."""
    m, L = design.model, design.limits
    p = np.abs(traj[..., m.pos]).max(axis=(0, 2)) <= L.emergency_box_m * (1 + rtol)
    v = np.abs(traj[..., m.vel]).max(axis=(0, 2)) <= L.v_emergency_m_s * (1 + rtol)
    u = np.abs(traj @ design.controller.K.T).max(axis=(0, 2)) <= L.a_emergency_m_s2 * (1 + rtol)
    return p & v & u


def _rollout(model, K, X0, steps):
    """Independent closed loop x+ = A x + B (-K x), X0 (q, n) -> (steps + 1, q, n)."""
    out = [np.asarray(X0, dtype=float)]
    for _ in range(steps):
        x = out[-1]
        out.append(x @ model.A.T + (-(x @ K.T)) @ model.B.T)
    return np.array(out)


def _support(H, h, directions):
    vals = []
    for c in directions:
        res = linprog(-c, A_ub=H, b_ub=h, bounds=(None, None), method="highs")
        assert res.status == 0
        vals.append(-res.fun)
    return np.array(vals)


# ------------------------------------------------------------------------------------- Xi itself


def test_xi_is_positively_invariant_and_inside_the_constraints(design):
    """LP check of the definition (6): A_cl Xi ⊂ Xi and Xi ⊂ {|Y x| <= y}."""
    H, h = np.asarray(design.xi.H), np.asarray(design.xi.h)
    A_cl = design.controller.closed_loop_A
    for Hi, hi in zip(H, h, strict=True):
        res = linprog(-(Hi @ A_cl), A_ub=H, b_ub=h, bounds=(None, None), method="highs")
        assert -res.fun <= hi + 1e-8
    m, L = design.model, design.limits
    n = m.n_states
    rows = [(np.eye(n)[m.vel.start + j], L.v_emergency_m_s) for j in range(m.n_axes)]
    rows += [(np.eye(n)[m.pos.start + j], L.emergency_box_m) for j in range(m.n_axes)]
    rows += [(k, L.a_emergency_m_s2) for k in design.controller.K]
    for c, bound in rows:
        assert _support(H, h, [c, -c]).max() <= bound * (1 + 1e-8)


def test_xi_is_maximal(design):
    """Every vertex pushed 1 % outwards starts a stop that violates a limit (Xi is maximal)."""
    V = vertices(design.xi)
    steps = 20 * design.controller.settling_steps()
    ok = _limits_ok(design, _rollout(design.model, design.controller.K, 1.01 * V, steps))
    assert not np.any(ok)
    ok_in = _limits_ok(design, _rollout(design.model, design.controller.K, V, steps))
    assert np.all(ok_in)


def test_per_axis_and_full_dimension_agree(design):
    assert design.decoupled and len(design.xi_axes) == design.model.n_axes
    prod = product_of_axes(design)
    assert set_contains_set(design.xi, prod) and set_contains_set(prod, design.xi)
    # and independently: support functions in many directions
    rng = np.random.default_rng(7)
    D = rng.standard_normal((60, design.model.n_states))
    np.testing.assert_allclose(
        _support(design.xi.H, design.xi.h, D), _support(prod.H, prod.h, D), rtol=1e-7, atol=1e-9
    )
    assert design.xi.n_halfspaces == sum(s.n_halfspaces for s in design.xi_axes)


def test_gilbert_tan_records_iterations_and_rows(design):
    xi = design.xi
    assert xi.iterations >= 2 and xi.rows_generated > xi.n_halfspaces > 0
    assert xi.lp_solves > 0 and xi.computation_s > 0
    assert xi.H.shape == (xi.n_halfspaces, design.model.n_states)
    assert xi.contains(np.zeros(design.model.n_states))


@settings(max_examples=60, deadline=None)
@given(
    idx=st.lists(st.integers(0, 10**6), min_size=4, max_size=4),
    w=st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4),
    scale=st.floats(0.0, 1.0),
)
def test_property_states_in_xi_stay_in_xi(idx, w, scale):
    """Any state of Xi (convex combination of vertices, scaled) stays in Xi along its stop."""
    design = design_sets(load_scenario(PRESET))
    V = _vertices_cache(design)
    wts = np.asarray(w) + 1e-12
    x0 = scale * (wts / wts.sum()) @ V[np.asarray(idx) % len(V)]
    assert design.xi.contains(x0, tol=1e-9)
    traj = _rollout(
        design.model, design.controller.K, x0[None], 3 * design.controller.settling_steps()
    )
    assert np.all(design.xi.contains(traj[:, 0], tol=1e-8))
    assert _limits_ok(design, traj)[0]


_VERTS: dict[int, np.ndarray] = {}


def _vertices_cache(design):
    key = id(design)
    if key not in _VERTS:
        _VERTS[key] = vertices(design.xi)
    return _VERTS[key]


# ----------------------------------------------------------------------------------------- Xi_v


def _bisect_stop_bound(model, K, limits, axis, steps):
    """Largest speed along one axis at p = 0 whose simulated stop stays within the limits."""

    def ok(s):
        x0 = np.zeros(model.n_states)
        x0[model.vel.start + axis] = s
        tr = _rollout(model, K, x0[None], steps)[:, 0]
        return (
            np.abs(tr[:, model.pos]).max() <= limits.emergency_box_m
            and np.abs(tr[:, model.vel]).max() <= limits.v_emergency_m_s
            and np.abs(tr @ K.T).max() <= limits.a_emergency_m_s2
        )

    lo, hi = 0.0, limits.v_emergency_m_s * 2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def test_xi_v_bound_matches_simulated_stops(design):
    steps = 20 * design.controller.settling_steps()
    for j in range(design.model.n_axes):
        b = _bisect_stop_bound(design.model, design.controller.K, design.limits, j, steps)
        assert design.xi_v.box_bound_m_s[j] == pytest.approx(b, rel=1e-7)
        assert section_bound(design.model, design.controller.K, design.limits, j) == (
            pytest.approx(b, rel=1e-7)
        )


def test_xi_v_is_the_section_of_xi(design):
    m = design.model
    rng = np.random.default_rng(1)
    V = rng.uniform(-2.5, 2.5, (3000, m.n_axes))
    X = np.zeros((len(V), m.n_states))
    X[:, m.vel] = V
    np.testing.assert_array_equal(design.xi_v.contains(V), design.xi.contains(X))
    b = design.xi_v.box_bound_m_s
    corners = np.array(np.meshgrid(*[[-1, 1]] * m.n_axes)).reshape(m.n_axes, -1).T * b
    assert np.all(design.xi_v.contains(corners))
    assert not np.any(design.xi_v.contains(1.001 * corners))


# ------------------------------------------------------------------------ tuning, time-optimal


def test_time_optimal_bound_is_about_sqrt_2ar(scenario):
    L = scenario.limits
    cont = math.sqrt(2 * L.a_emergency_m_s2 * L.emergency_box_m)
    v = time_optimal_speed(scenario.model.period_s, L)
    # sample-instant constraints allow a hair more than the continuous bound, never much more
    assert cont * (1 - 1e-9) <= v <= cont * 1.005


def test_shipped_weights_reach_85_percent_and_identity_weights_do_not(scenario, design):
    frac = design.fraction_of_time_optimal
    assert frac >= 0.85
    untuned = design_sets(scenario, EmergencyWeights(1.0, 1.0, 1.0))
    assert untuned.fraction_of_time_optimal < 0.5  # "about a third"
    assert untuned.fraction_of_time_optimal < frac - 0.3
    # the fraction really is bound / time-optimal
    assert frac == pytest.approx(
        design.xi_v.box_bound_m_s.min()
        / time_optimal_speed(scenario.model.period_s, scenario.limits)
    )


def test_tune_weights_finds_at_least_85_percent(scenario):
    w, frac = tune_weights(scenario)
    assert frac >= 0.85
    d = design_sets(scenario, w)
    assert d.fraction_of_time_optimal == pytest.approx(frac, rel=1e-9)
    assert d.validation.ok


# ------------------------------------------------------------------------------ protection zone


def test_zone_half_width_formula(scenario, design):
    L, P, Ts = scenario.limits, scenario.protection, scenario.model.period_s
    b = _bisect_stop_bound(
        design.model, design.controller.K, L, 0, 20 * design.controller.settling_steps()
    )
    step = b * Ts + 0.5 * L.a_emergency_m_s2 * Ts**2
    z = design.zone
    assert z.worst_case_step_m == pytest.approx(step, rel=1e-7)
    assert z.half_width_m == pytest.approx(
        L.emergency_box_m + step + P.collision_distance_m / 2 + P.min_separation_m / 2, rel=1e-7
    )


def _head_on_min_distance(design, half_width):
    """i stops from speed b towards j; j, 2 w away, steps once at a_er towards i, then stops."""
    Ts, L = design.model.period_s, design.limits
    b = design.xi_v.box_bound_m_s[0]
    K = design.controller.K[:1, [0, design.model.n_axes]]  # axis-0 gain
    sub = 50
    h = Ts / sub

    def run(p0, v0, first_u=None, steps=400):
        """Per-axis stop with ZOH inputs, sampled sub times per period."""
        p, v, r = p0, v0, p0
        pts = []
        for k in range(steps):
            if k == 0 and first_u is not None:
                u = first_u
            else:
                if k == 1 and first_u is not None:
                    r = p
                u = -(K @ np.array([p - r, v]))[0]
            for _ in range(sub):
                pts.append(p)
                p, v = p + v * h + 0.5 * u * h * h, v + u * h
        return np.array(pts)

    pi = run(0.0, b)
    pj = run(2 * half_width, -b, first_u=-L.a_emergency_m_s2)
    return float(np.min(np.abs(pj - pi)))


def test_zone_keeps_worst_case_neighbours_apart_and_is_needed(design):
    c = design.protection.collision_distance_m
    z = design.zone
    assert _head_on_min_distance(design, z.half_width_m) >= c
    # without the one-step allowance the same encounter is a collision
    assert _head_on_min_distance(design, z.half_width_m - z.worst_case_step_m) < c


# ----------------------------------------------------------------------------------- validation


def test_validation_counts(design):
    v = design.validation
    assert v.samples >= 1000 + v.vertices and v.vertices >= 4
    assert v.violations == 0 and v.zone_violations == 0
    assert v.tight_axes == v.n_axes == 2
    assert v.steps == 10 * v.settling_steps
    assert v.zone_min_distance_m >= design.protection.collision_distance_m
    assert v.neighbour_overshoot_m < design.zone.worst_case_step_m
    assert v.max_position_m <= design.limits.emergency_box_m * (1 + 1e-7)
    assert v.max_accel_m_s2 <= design.limits.a_emergency_m_s2 * (1 + 1e-7)
    assert v.ok


def test_validation_detects_a_loose_bound_and_a_wrong_gain(design, scenario):
    b = design.xi_v.box_bound_m_s
    loose = replace(design, xi_v=replace(design.xi_v, box_bound_m_s=0.98 * b))
    assert validate(loose, n_samples=200).tight_axes == 0
    aggressive = lqr_gain(design.model, EmergencyWeights(1.0, 1.0, 1.0))
    wrong = replace(design, controller=EmergencyController(design.model, aggressive))
    assert validate(wrong, n_samples=200).violations > 0


# ----------------------------------------------------------------------------- other models


def test_lag_model_decouples_and_agrees(scenario):
    m = double_integrator_with_lag(0.2, 0.15, n_axes=2)
    d = design_sets_for(
        m, EmergencyWeights(1.0, 0.01, 10.0), scenario.limits, scenario.protection, n_samples=300
    )
    assert len(d.axis_index) == 2 and d.xi.dim == 6
    prod = product_of_axes(d)
    assert set_contains_set(d.xi, prod) and set_contains_set(prod, d.xi)
    assert d.validation.violations == 0 and d.validation.tight_axes == 2


def test_three_axes(scenario):
    m = double_integrator(0.2, 3)
    d = design_sets_for(m, scenario.emergency, scenario.limits, scenario.protection)
    assert d.xi.dim == 6 and len(d.xi_axes) == 3
    planar = design_sets(scenario)
    np.testing.assert_allclose(d.xi_v.box_bound_m_s, planar.xi_v.box_bound_m_s[0], rtol=1e-9)
    assert d.validation.ok


def test_coupled_input_gives_a_coupled_set(scenario):
    """Inputs through a rotation: K couples the axes, Xi is computed in full dimension only."""
    base = double_integrator(0.2, 2)
    th = 0.4
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    m = LinearModel(base.A, base.B @ rot, 0.2, 2, name="rotated")
    w = scenario.emergency
    K = lqr_gain(m, w)
    assert axis_indices(m, K) == ()
    d = design_sets_for(m, w, scenario.limits, scenario.protection, n_samples=300)
    assert not d.decoupled and d.xi_axes == ()
    b = d.xi_v.box_bound_m_s
    assert b[0] == b[1] > 0
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * b
    assert np.all(d.xi_v.contains(corners))
    assert not np.all(d.xi_v.contains(1.001 * corners))
    assert d.validation.violations == 0


def test_not_stabilizable_model_is_refused(scenario):
    m = LinearModel(np.diag([1.0, 1.2]), np.array([[1.0], [0.0]]), 0.2, 1)
    with pytest.raises(NotStabilizableError):
        design_sets_for(m, scenario.emergency, scenario.limits, scenario.protection)


def test_cache_returns_the_same_design(scenario):
    clear_cache()
    a = design_sets(scenario)
    assert design_sets(scenario) is a
    assert design_sets(scenario, EmergencyWeights(1.0, 1.0, 1.0)) is not a
    clear_cache()
    assert design_sets(scenario) is not a


def test_vertices_of_a_square():
    s = InvariantSet(
        np.array([[1.0, 0], [0, 1.0], [-1.0, 0], [0, -1.0], [0.5, 0.5]]),
        np.array([1.0, 1.0, 1.0, 1.0, 5.0]),
        0,
        0.0,
    )
    V = vertices(s)
    assert len(V) == 4
    np.testing.assert_allclose(np.sort(np.abs(V).ravel()), np.ones(8))


# ------------------------------------------------------------------------------------------ CLI


def test_cli_json_matches_the_library(capsys, scenario, design):
    assert sets_cmd.main([str(PRESET), "--json"]) == 0
    out = capsys.readouterr().out
    data = json.loads(out)  # exactly one JSON object
    for key in (
        "period_s v_emergency_m_s a_emergency_m_s2 emergency_box_m lqr_q lqr_r K xi_halfspaces "
        "xi_v_max_m_s protection_half_width_m worst_case_step_m collision_distance_m "
        "time_optimal_v_max_m_s validation"
    ).split():
        assert key in data, key
    assert data["period_s"] == 0.2
    assert data["v_emergency_m_s"] == pytest.approx(10 * 0.3048)
    assert data["a_emergency_m_s2"] == pytest.approx(3 * 0.3048)
    assert data["emergency_box_m"] == pytest.approx(5 * 0.3048)
    assert data["collision_distance_m"] == pytest.approx(3 * 0.3048)
    assert data["lqr_q"] == [scenario.emergency.q_pos, scenario.emergency.q_vel]
    assert data["lqr_r"] == scenario.emergency.r
    np.testing.assert_allclose(data["K"], design.controller.K)
    assert np.array(data["K"]).shape == (2, 4)
    assert data["xi_halfspaces"] == design.xi.n_halfspaces
    np.testing.assert_allclose(data["xi_v_max_m_s"], design.xi_v.box_bound_m_s)
    assert len(data["xi_v_max_m_s"]) == 2
    assert data["protection_half_width_m"] == pytest.approx(design.zone.half_width_m)
    assert data["worst_case_step_m"] == pytest.approx(design.zone.worst_case_step_m)
    assert data["time_optimal_v_max_m_s"] == pytest.approx(
        math.sqrt(2 * 3 * 0.3048 * 5 * 0.3048), rel=5e-3
    )
    assert data["validation"]["samples"] >= 1000 and data["validation"]["violations"] == 0


def test_cli_default_config_and_human_output(capsys):
    assert sets_cmd.main([]) == 0
    out = capsys.readouterr().out
    assert str(DEFAULT_CONFIG) in out
    for word in ("K =", "eigenvalues", "half-spaces", "Gilbert-Tan", "ft/s", "m/s", "half-width"):
        assert word in out, word


def test_cli_tune_reports_fraction(capsys):
    assert sets_cmd.main([str(PRESET), "--json", "--tune"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["tuned"]["fraction"] >= 0.85
    assert data["xi_v_fraction_of_time_optimal"] == pytest.approx(data["tuned"]["fraction"])


def test_cli_plot_writes_png(tmp_path, capsys):
    out = tmp_path / "fig1.png"
    assert sets_cmd.main([str(PRESET), "--plot", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_cli_bad_config_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(PRESET.read_text().replace("alpha = 1.5", "alpha = 0.5"))
    assert sets_cmd.main([str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "limits.alpha" in err and str(bad) in err
