"""companion.randomize: validated, separated, seeded scenarios."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import DEFAULT_CONFIG, load_scenario, parse_scenario
from companion.randomize import (
    RandomizeOptions,
    randomize,
    scenario_toml,
    start_separation_violations,
)
from companion.sets import design_sets
from tests.campaign_scenarios import small_base

PAPER = load_scenario(DEFAULT_CONFIG)
SMALL = small_base(3)
OPTS = RandomizeOptions()


def _hw(s) -> float:
    return float(design_sets(s).zone.half_width_m)


def _check(base, s, opts=OPTS) -> None:
    """Every rule of the randomization, computed here independently of the module."""
    n = base.model.dimensions
    hw = _hw(base)
    parse_scenario(s.raw, "<roundtrip>")  # the document validates
    assert s.n_vehicles == base.n_vehicles
    assert [v.id for v in s.vehicles] == [v.id for v in base.vehicles]
    P = np.array([v.position_m[:n] for v in s.vehicles])
    for a in range(len(P)):
        for b in range(a + 1, len(P)):
            assert np.max(np.abs(P[a] - P[b])) >= 2 * hw + opts.start_margin_m - 1e-9
    S = np.asarray(s.formation.slots_m)[:, :n]
    for a in range(len(S)):
        for b in range(a + 1, len(S)):
            assert np.max(np.abs(S[a] - S[b])) >= 2 * hw + opts.slot_margin_m - 1e-9
    # initial speed: nominal and inside Xi_v's box
    d = design_sets(base)
    v_bound = min(base.limits.v_nominal_m_s, float(np.min(d.xi_v.box_bound_m_s)))
    for v in s.vehicles:
        assert np.linalg.norm(v.velocity_m_s[:n]) <= opts.speed_fraction[1] * v_bound + 1e-9
    # obstacles clear of every start by the clearance
    clear = 2 * hw + opts.start_margin_m
    for ob in s.obstacles:
        for p in P:
            inside = np.all((p > ob.min_m[:n] - clear) & (p < ob.max_m[:n] + clear))
            assert not inside, (ob, p)
    lo, hi = opts.inner_loop_tau_s
    assert lo <= s.model.inner_loop_tau_s <= hi
    assert opts.peer_loss[0] <= s.sim.peer_loss <= opts.peer_loss[1]
    assert opts.peer_delay_steps[0] <= s.sim.peer_delay_steps <= opts.peer_delay_steps[1]
    assert opts.wind_gust_m_s2[0] - 1e-12 <= s.sim.wind_gust_m_s2 <= opts.wind_gust_m_s2[1] + 1e-12
    assert opts.n_obstacles[0] <= len(s.obstacles) <= opts.n_obstacles[1]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_paper_randomizations_pass_every_rule(seed):
    _check(PAPER, randomize(PAPER, np.random.default_rng(seed)))


@pytest.mark.parametrize("seed", range(10))
def test_small_randomizations_pass_every_rule(seed):
    _check(SMALL, randomize(SMALL, np.random.default_rng(seed)))


def test_same_seed_same_scenario_other_seed_other():
    a = randomize(PAPER, np.random.default_rng(42))
    b = randomize(PAPER, np.random.default_rng(42))
    c = randomize(PAPER, np.random.default_rng(43))
    assert scenario_toml(a) == scenario_toml(b)
    for va, vb in zip(a.vehicles, b.vehicles, strict=True):
        np.testing.assert_array_equal(va.position_m, vb.position_m)
    assert a.sim == b.sim
    assert scenario_toml(a) != scenario_toml(c)
    starts_a = np.array([v.position_m for v in a.vehicles])
    starts_c = np.array([v.position_m for v in c.vehicles])
    assert not np.allclose(starts_a, starts_c)


def test_toml_written_reads_back_to_the_same_scenario(tmp_path):
    s = randomize(PAPER, np.random.default_rng(5), replace(OPTS, n_obstacles=(2, 2)))
    f = tmp_path / "r.toml"
    f.write_text(scenario_toml(s))
    r = load_scenario(f)
    assert r.name == s.name and len(r.obstacles) == len(s.obstacles) == 2
    for va, vb in zip(r.vehicles, s.vehicles, strict=True):
        np.testing.assert_allclose(va.position_m, vb.position_m, rtol=0, atol=1e-12)
        np.testing.assert_allclose(va.velocity_m_s, vb.velocity_m_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.formation.slots_m, s.formation.slots_m, atol=1e-12)
    np.testing.assert_allclose(
        r.formation.reference_velocity_m_s, s.formation.reference_velocity_m_s, atol=1e-12
    )
    for oa, ob in zip(r.obstacles, s.obstacles, strict=True):
        np.testing.assert_allclose(oa.min_m, ob.min_m, atol=1e-9)
    assert r.sim == replace(s.sim)
    assert math.isclose(r.model.inner_loop_tau_s, s.model.inner_loop_tau_s)


def test_fixed_ranges_give_fixed_values_and_every_shape_is_reachable():
    o = replace(
        OPTS,
        inner_loop_tau_s=(0.07, 0.07),
        peer_loss=(0.0, 0.0),
        peer_delay_steps=(2, 2),
        n_obstacles=(0, 0),
        wind_gust_m_s2=(0.0, 0.0),
    )
    seen = set()
    for seed in range(40):
        s = randomize(PAPER, np.random.default_rng(seed), o)
        assert s.model.inner_loop_tau_s == pytest.approx(0.07)
        assert s.sim.peer_loss == 0.0 and s.sim.peer_delay_steps == 2
        assert s.sim.wind_gust_m_s2 == 0.0 and not s.obstacles
        seen.add(s.description.split("shape ")[1].split(",")[0])
    assert seen == set(OPTS.shapes)


def test_a_tighter_start_rule_is_honoured():
    """A larger half-width than the design's spreads the starts accordingly."""
    o = replace(OPTS, half_width_m=6.0)
    for seed in range(5):
        s = randomize(SMALL, np.random.default_rng(seed), o)
        assert start_separation_violations(s, 12.0 + o.start_margin_m - 1e-9) == []
        n = SMALL.model.dimensions
        P = np.array([v.position_m[:n] for v in s.vehicles])
        d = np.max(np.abs(P[:, None] - P[None]), axis=2) + np.eye(len(P)) * 1e9
        assert d.min() >= 12.5 - 1e-9


def test_bad_options_are_named_errors():
    with pytest.raises(ValueError, match="shapes"):
        RandomizeOptions(shapes=("circle",))
    with pytest.raises(ValueError, match="peer_loss"):
        RandomizeOptions(peer_loss=(0.5, 0.1))
    with pytest.raises(ValueError, match="slot_assignment"):
        RandomizeOptions(slot_assignment="by-id")


def _three_d_base():
    import copy
    import tomllib

    d = copy.deepcopy(tomllib.loads(DEFAULT_CONFIG.read_text()))
    d["model"]["dimensions"] = 3
    for v in d["vehicles"]:
        v["position"] = v["position"] + [-33.0]
        v["velocity"] = v["velocity"] + [0.0]
    d["formation"]["reference_start"] = [0.0, 0.0, -33.0]
    d["formation"]["reference_velocity"] = d["formation"]["reference_velocity"] + [0.0]
    d["formation"]["slots"] = [s + [0.0] for s in d["formation"]["slots"]]
    for o in d["obstacles"]:
        o["min"], o["max"] = o["min"] + [-100.0], o["max"] + [0.0]
    return parse_scenario(d, "<3d>")


@pytest.mark.parametrize("seed", range(4))
def test_three_dimensional_scenarios_pass_every_rule(seed):
    base = _three_d_base()
    _check(base, randomize(base, np.random.default_rng(seed)))
