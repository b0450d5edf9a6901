"""[plant] (the truth) and the belief in [model]: parsing, presets, older keys, errors."""

import copy
import tomllib

import pytest

from companion.config import (
    DEFAULT_CONFIG,
    FT,
    IDENTIFIED_BELIEFS,
    ConfigError,
    parse_scenario,
    plant_presets,
)


def _doc() -> dict:
    return copy.deepcopy(tomllib.loads(DEFAULT_CONFIG.read_text()))


def test_default_is_the_ideal_plant_and_the_controller_believes_it():
    s = parse_scenario(_doc(), "x.toml")
    assert s.plant.preset == "ideal" and s.plant.tau_s == 0.0
    assert s.belief.plant == "same" and s.belief.ideal


def test_presets_are_the_identified_stacks():
    names = set(plant_presets())
    assert {"ideal", "arducopter-4.5", "px4-sih-accel", "px4-sih-velff"} <= names
    d = _doc()
    d["plant"] = {"preset": "px4-sih-accel"}
    s = parse_scenario(d, "x.toml")
    assert s.plant.delay_s > 0 and s.plant.drag_per_s > 0
    # belief "same" of a stack preset: its identified flight behaviour (companion/identify.py)
    ident = IDENTIFIED_BELIEFS["px4-sih-accel"]
    assert s.belief.delay_s == ident["delay_s"] and s.belief.drag_per_s == ident["drag_per_s"]
    assert s.belief.model_error_m_s2 == ident["model_error_m_s2"] > 0
    # a plant whose dynamics are overridden is believed as given (no identification for it)
    d["plant"] = {"preset": "px4-sih-accel", "delay_s": 0.2}
    s = parse_scenario(d, "x.toml")
    assert s.belief.delay_s == 0.2 and s.belief.drag_per_s == s.plant.drag_per_s


def test_overrides_are_in_the_files_units_and_the_older_keys_still_work():
    d = _doc()  # feet
    d["plant"] = {"preset": "ideal", "tau_s": 0.2, "position_noise": 1.0, "wind_gust": 0.5}
    s = parse_scenario(d, "x.toml")
    assert s.plant.tau_s == 0.2
    assert s.plant.position_noise_m == pytest.approx(FT)
    assert s.plant.wind_gust_m_s2 == pytest.approx(0.5 * FT)
    assert s.sim.position_noise_m == pytest.approx(FT)  # the sim flies the plant's noise
    old = _doc()
    old["model"]["inner_loop_tau_s"] = 0.3
    old["sim"]["velocity_noise"] = 0.1
    s = parse_scenario(old, "old.toml")
    assert s.plant.tau_s == 0.3 and s.model.inner_loop_tau_s == 0.3
    assert s.plant.velocity_noise_m_s == pytest.approx(0.1 * FT)
    assert s.belief.tau_s == 0.3


def test_belief_can_differ_from_the_plant():
    d = _doc()
    d["plant"] = {"tau_s": 0.3}
    d["model"]["plant"] = "ideal"
    s = parse_scenario(d, "x.toml")
    assert s.plant.tau_s == 0.3 and s.belief.ideal  # the paper's controller on a lagged plant
    d["model"]["plant"] = "same"
    d["model"]["tau_s"] = 0.25
    d["model"]["kappa_sigma"] = 2.0
    s = parse_scenario(d, "x.toml")
    assert s.belief.tau_s == 0.25 and s.belief.kappa_sigma == 2.0


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d.setdefault("plant", {}).update(preset="px5"), "plant.preset"),
        (lambda d: d.setdefault("plant", {}).update(tau_s=-1.0), "plant.tau_s"),
        (lambda d: d.setdefault("plant", {}).update(delay_s="0.1"), "plant.delay_s"),
        (lambda d: d.setdefault("plant", {}).update(lag=0.1), "plant.lag"),
        (lambda d: d["model"].update(plant="px5"), "model.plant"),
        (lambda d: d["model"].update(kappa_sigma=0.0), "model.kappa_sigma"),
        (
            lambda d: (d["model"].update(inner_loop_tau_s=0.1), d.update(plant={"tau_s": 0.2})),
            "model.inner_loop_tau_s",
        ),
    ],
)
def test_errors_name_the_file_and_the_key(edit, key):
    d = _doc()
    edit(d)
    with pytest.raises(ConfigError) as e:
        parse_scenario(d, "bad.toml")
    assert str(e.value).startswith(f"bad.toml: {key}")


def test_drag_feedforward_comes_with_the_velff_preset_and_is_checked():
    d = _doc()  # feet
    d["plant"] = {"preset": "px4-sih-velff"}
    s = parse_scenario(d, "x.toml")
    ident = IDENTIFIED_BELIEFS["px4-sih-velff"]
    assert s.belief.drag_ff_per_s == ident["drag_ff_per_s"] > 0
    assert s.belief.drag_ff_quad_per_m == ident["drag_ff_quad_per_m"] > 0
    # given in [model] it overrides, in the file's units (1/ft for the quadratic term)
    d["model"]["drag_feedforward"] = 0.3
    d["model"]["drag_feedforward_quad"] = 0.1
    s = parse_scenario(d, "x.toml")
    assert s.belief.drag_ff_per_s == 0.3
    assert s.belief.drag_ff_quad_per_m == pytest.approx(0.1 / FT)
    # other presets send no feed-forward
    d2 = _doc()
    d2["plant"] = {"preset": "px4-sih-accel"}
    assert parse_scenario(d2, "x.toml").belief.drag_ff_per_s == 0.0
    d["model"]["drag_feedforward"] = -0.1
    with pytest.raises(ConfigError, match=r"x\.toml.*model\.drag_feedforward"):
        parse_scenario(d, "x.toml")


def test_the_stacks_estimate_error_reaches_the_belief_and_widens_the_tube():
    """PX4's estimate error is in its preset; a belief of the same plant covers it (a wider tube,
    a lower robust speed), and [model] nav_velocity_error = 0 leaves it out, as
    configs/launch_three_px4.toml does (the 5 ft box cannot hold it at formation speed)."""
    from companion.robust_design import design_robust
    from companion.sets import design_sets

    d = _doc()  # feet
    d["plant"] = {"preset": "px4-sih-velff"}
    s = parse_scenario(d, "x.toml")
    assert s.plant.nav_velocity_error_m_s == pytest.approx(0.13)
    assert s.plant.nav_velocity_error_east_m_s == pytest.approx(0.22)
    assert s.plant.nav_error_shared == pytest.approx(0.6)
    assert s.belief.nav_velocity_error_m_s == s.plant.nav_velocity_error_east_m_s  # the larger
    d["model"]["nav_velocity_error"] = 0.0
    s0 = parse_scenario(d, "x.toml")
    assert s0.belief.nav_velocity_error_m_s == 0.0 and s0.plant.nav_velocity_error_m_s > 0
    wide = design_robust(s, design_sets(s)).tube
    narrow = design_robust(s0, design_sets(s0)).tube
    assert wide.e_vel_m_s > 2 * narrow.e_vel_m_s and wide.e_pos_m > 2 * narrow.e_pos_m
    # in the file's units, and checked
    d["plant"]["nav_velocity_error"] = 0.5  # ft/s, both axes
    pl = parse_scenario(d, "x.toml").plant
    assert pl.nav_velocity_error_m_s == pytest.approx(0.5 * FT)
    assert pl.nav_velocity_error_east_m_s == pytest.approx(0.5 * FT)
    d["plant"]["nav_velocity_error_east"] = 0.8  # east of its own
    pl = parse_scenario(d, "x.toml").plant
    assert pl.nav_velocity_error_m_s == pytest.approx(0.5 * FT)
    assert pl.nav_velocity_error_east_m_s == pytest.approx(0.8 * FT)
    d["plant"]["nav_error_shared"] = 0.3  # a fraction, no unit
    assert parse_scenario(d, "x.toml").plant.nav_error_shared == pytest.approx(0.3)
    for key, bad in (("nav_velocity_error", -1.0), ("nav_error_shared", 1.5)):
        d2 = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
        d2["plant"][key] = bad
        with pytest.raises(ConfigError, match=rf"x\.toml.*plant\.{key}"):
            parse_scenario(d2, "x.toml")


def test_the_estimates_under_read_comes_with_the_px4_presets_and_is_checked():
    """EKF2's transient under-read (docs/plants.md): in both px4 presets north only, in seconds
    (no unit conversion), overridable per key, a bad value names the file and the key, and the
    plant that sim and the emulator fly carries it."""
    from companion.team import plant_params_from_scenario

    d = _doc()
    assert parse_scenario(d, "x.toml").plant.nav_accel_underread_s == 0.0  # ideal: none
    for name in ("px4-sih-accel", "px4-sih-velff"):
        d["plant"] = {"preset": name}
        pl = parse_scenario(d, "x.toml").plant
        assert pl.nav_accel_underread_s == pytest.approx(1.29)
        assert pl.nav_accel_underread_east_s == 0.0
        assert pl.nav_accel_underread_tau_s == pytest.approx(3.15)
    d["plant"] = {"preset": "px4-sih-velff", "nav_accel_underread_s": 0.5}
    d["plant"]["nav_accel_underread_tau_s"] = 2.0
    s = parse_scenario(d, "x.toml")
    pp = plant_params_from_scenario(s)
    assert (pp.nav_accel_underread_s, pp.nav_accel_underread_tau_s) == (0.5, 2.0)
    for key, bad in (("nav_accel_underread_s", -1.0), ("nav_accel_underread_east_s", "x")):
        d2 = copy.deepcopy(d)
        d2["plant"][key] = bad
        with pytest.raises(ConfigError, match=rf"x\.toml.*plant\.{key}"):
            parse_scenario(d2, "x.toml")
    d["plant"]["nav_accel_underread_tau_s"] = 0.0  # a gain needs a kernel: refused on load
    with pytest.raises(ConfigError, match=r"x\.toml.*plant\.nav_accel_underread_tau_s.*> 0"):
        parse_scenario(d, "x.toml")
    d["plant"]["nav_accel_underread_s"] = 0.0  # no gain: a zero scale is harmless
    assert parse_scenario(d, "x.toml").plant.nav_accel_underread_tau_s == 0.0
