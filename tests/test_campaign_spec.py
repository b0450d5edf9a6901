"""Campaign files (tools/campaign_spec.py): every RandomizeOptions field, base-file units,
errors that name file, key and expectation, CLI overrides, the shipped files, plant presets."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

import companion.config as config
from companion.config import FT, ConfigError
from companion.randomize import RandomizeOptions, scenario_toml
from tests.campaign_scenarios import small_base
from tools import montecarlo_cmd
from tools.campaign_spec import RANDOMIZE_KEYS, CampaignSpec, load_campaign, with_plant

ROOT = Path(__file__).resolve().parent.parent
CAMPAIGNS = ROOT / "configs" / "campaigns"
HAS_PLANT = hasattr(config, "PlantConfig")
NO_PLANT = "companion.config has no [plant] section (PlantConfig) yet"


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_every_randomize_option_has_a_campaign_key():
    assert set(RANDOMIZE_KEYS) == {f.name for f in dataclasses.fields(RandomizeOptions)}
    keys = [k for k, *_ in RANDOMIZE_KEYS.values()]
    assert len(set(keys)) == len(keys)


def test_default_file_is_the_default_randomization():
    spec = load_campaign(CAMPAIGNS / "default.toml")
    # the only change: obstacles spread over the campaign's duration, as run_campaign does
    assert spec.options == dataclasses.replace(RandomizeOptions(), route_duration_s=20.0)
    assert spec.base().name == "paper_six_uav" and spec.plants == ()


def test_geometry_only_file_has_no_disturbance_and_default_geometry():
    spec = load_campaign(CAMPAIGNS / "geometry_only.toml")
    o, d = spec.options, RandomizeOptions()
    for name in (
        "wind_gust_m_s2",
        "inner_loop_tau_s",
        "position_noise_m",
        "velocity_noise_m_s",
        "peer_loss",
    ):
        assert getattr(o, name) == (0.0, 0.0), name
    assert o.peer_delay_steps == (0, 0)
    for name in ("shapes", "n_obstacles", "route_turn_deg", "speed_fraction", "slot_jitter"):
        assert getattr(o, name) == getattr(d, name)
    s = spec.scenario("", 3)  # a real randomized run: disturbances off, geometry randomized
    assert (s.sim.wind_gust_m_s2, s.sim.position_noise_m, s.sim.peer_loss) == (0.0, 0.0, 0.0)
    assert s.sim.peer_delay_steps == 0 and s.model.inner_loop_tau_s == 0.0
    assert s.vehicles[0].position_m.tolist() != spec.base().vehicles[0].position_m.tolist()


def test_lengths_are_in_the_base_files_units_and_other_fields_are_not(tmp_path):
    (tmp_path / "scenarios").mkdir()
    paper = (ROOT / "configs" / "paper_six_uav.toml").read_text()
    (tmp_path / "scenarios" / "paper.toml").write_text(paper)  # feet
    (tmp_path / "campaigns").mkdir()
    p = _write(
        tmp_path / "campaigns",
        'base = "../scenarios/paper.toml"\n'  # relative to the campaign file, not the cwd
        "[randomize]\nwind_gust = [0.0, 1.0]\nhalf_width = 10.0\nposition_noise = 0.5\n"
        "route_turn_deg = [-10, 10]\ninner_loop_tau_s = 0.2\nn_obstacles = 2\n",
    )
    spec = load_campaign(p)
    assert spec.base().length_unit == "ft"
    o = spec.options
    assert o.wind_gust_m_s2 == pytest.approx((0.0, FT))
    assert o.half_width_m == pytest.approx(10 * FT)
    assert o.position_noise_m == pytest.approx((0.5 * FT, 0.5 * FT))
    assert o.route_turn_deg == (-10.0, 10.0) and o.inner_loop_tau_s == (0.2, 0.2)
    assert o.n_obstacles == (2, 2)
    # ... and the run's scenario, written back in feet, carries the drawn gust in feet
    s = spec.scenario("", 0)
    assert 0.0 <= s.raw["sim"]["wind_gust"] <= 1.0
    assert s.sim.wind_gust_m_s2 == pytest.approx(s.raw["sim"]["wind_gust"] * FT)


def test_a_metre_base_is_not_converted(tmp_path):
    base = _write(tmp_path, scenario_toml(small_base(3)), "small.toml")  # small_base: feet
    metric = tmp_path / "metric.toml"
    metric.write_text(base.read_text().replace('length_unit = "ft"', 'length_unit = "m"'))
    p = _write(tmp_path, 'base = "metric.toml"\n[randomize]\nstart_margin = 0.7\n')
    assert load_campaign(p).options.start_margin_m == 0.7


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("runs = 0\n", "c.toml: runs: expected an integer in [1, inf], got 0"),
        ('seed = "x"\n', "c.toml: seed: expected an integer, got 'x'"),
        ("runz = 3\n", "c.toml: runz: unknown key"),
        ("[randomize]\npeer_loss = [0.2, 0.1]\n", "c.toml: randomize.peer_loss: expected [lo, hi]"),
        (
            "[randomize]\npeer_loss = [0.0, 1.5]\n",
            "randomize.peer_loss: expected numbers in [0, 1]",
        ),
        ("[randomize]\nwind_gust = [-1.0, 0.0]\n", "randomize.wind_gust: expected numbers >= 0"),
        ("[randomize]\nn_obstacles = [0.5, 2]\n", "randomize.n_obstacles: expected [lo, hi]"),
        ('[randomize]\nshapes = ["circle"]\n', "randomize.shapes: expected a non-empty list of"),
        ('[randomize]\nhalf_width = "big"\n', 'randomize.half_width: expected a number or "auto"'),
        ("[randomize]\nwind_gust_m_s2 = 0.0\n", "randomize.wind_gust_m_s2: unknown key"),
        ('[randomize]\nslot_assignment = "any"\n', "randomize.slot_assignment: expected one of"),
        ('base = "nowhere.toml"\n', "c.toml: base: expected a scenario file, got 'nowhere.toml'"),
        ('plants = ["a", "a"]\n', "c.toml: plants: expected distinct preset names"),
        ('plants = "ideal"\n', "c.toml: plants: expected a list of strings"),
        ("runs = [\n", "c.toml: not valid TOML"),
    ],
)
def test_errors_name_file_key_and_expectation(tmp_path, text, needle):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_campaign(p)
    assert needle in str(e.value)
    assert str(e.value).count("\n") == 0


def test_a_bad_base_is_the_scenario_loaders_error(tmp_path):
    _write(tmp_path, "name = 3\n", "bad.toml")
    p = _write(tmp_path, 'base = "bad.toml"\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: name: expected a string"):
        load_campaign(p)


def test_an_unknown_plant_preset_is_refused_at_load(tmp_path):
    # holds with and without the [plant] section: the loader refuses the name either way
    p = _write(tmp_path, 'plants = ["no-such-plant"]\n')
    with pytest.raises(ConfigError) as e:
        load_campaign(p)
    assert "c.toml: plants[0]: expected a plant preset" in str(e.value)
    assert "'no-such-plant'" in str(e.value)


def test_command_line_overrides_the_file(tmp_path):
    p = _write(tmp_path, "runs = 40\nseed = 3\nduration_s = 20.0\n")
    spec = load_campaign(p, runs=2, seed=5, duration_s=1.0)
    assert (spec.runs, spec.seed, spec.duration_s) == (2, 5, 1.0)
    base = _write(tmp_path, scenario_toml(small_base(3)), "small.toml")
    assert load_campaign(p, base=base).base().n_vehicles == 3


def test_cli_flies_a_campaign_file_with_flags_overriding(tmp_path, capsys):
    base = _write(tmp_path, scenario_toml(small_base(3, duration_s=1.0)), "small.toml")
    p = _write(
        tmp_path,
        'name = "tiny"\nbase = "small.toml"\nruns = 50\nseed = 8\nduration_s = 1.0\n'
        "[randomize]\npeer_loss = 0.0\nn_obstacles = 1\n",
    )
    assert base.is_file()
    out = tmp_path / "mc"
    rc = montecarlo_cmd.main(
        ["--campaign", str(p), "--runs", "2", "--out", str(out), "--jobs", "1", "--quiet"]
    )
    agg = json.loads((out / "aggregate.json").read_text())
    assert rc == (montecarlo_cmd.EXIT_COLLISION if agg["runs_with_collision"] else 0)
    assert agg["runs"] == 2 and agg["seed"] == 8 and agg["campaign"]["name"] == "tiny"
    assert tuple(agg["randomize_options"]["n_obstacles"]) == (1, 1)
    assert "runs           2 (2 ok, 0 failed), seed 8" in capsys.readouterr().out
    s1 = (out / "runs" / "1" / "scenario.toml").read_text()
    assert s1.count("[[obstacles]]") == 1 and "peer_loss = 0.0" in s1


def test_cli_bad_campaign_exits_2(tmp_path, capsys):
    p = _write(tmp_path, "[randomize]\npeer_loss = 2\n")
    assert montecarlo_cmd.main(["--campaign", str(p), "--out", str(tmp_path / "x")]) == 2
    assert "c.toml: randomize.peer_loss" in capsys.readouterr().err


def test_spec_survives_json_round_trip():
    spec = CampaignSpec.from_scenario(small_base(3), 4, 7, duration_s=1.0, plants=("a", "b"))
    back = CampaignSpec.from_json(json.loads(json.dumps(spec.to_json())))
    assert back.fingerprint() == spec.fingerprint() and back.options == spec.options
    assert back.presets == ("a", "b")


@pytest.mark.skipif(HAS_PLANT, reason="companion.config has a [plant] section now")
def test_without_a_plant_section_the_sweep_is_refused_clearly():
    with pytest.raises(ConfigError, match=r"plant_presets\.toml: plants\[0\]: .*'ideal'"):
        load_campaign(CAMPAIGNS / "plant_presets.toml")


@pytest.mark.skipif(not HAS_PLANT, reason=NO_PLANT)
def test_plant_sweep_multiplies_runs_keyed_by_preset(tmp_path):
    spec = load_campaign(CAMPAIGNS / "plant_presets.toml", runs=1, duration_s=1.0)
    assert len(spec.plants) >= 2
    s = with_plant(spec.scenario("", 0), spec.plants[1])
    assert s.raw["plant"] == {"preset": spec.plants[1]}
    # the preset's identified lag, not the randomized one; the randomized gust stays
    presets = config.plant_presets()
    for p in spec.plants:
        sp = spec.scenario(p, 0)
        assert sp.plant.tau_s == pytest.approx(presets[p]["tau_s"]), p
        assert sp.raw["sim"]["wind_gust"] == spec.scenario("", 0).raw["sim"]["wind_gust"]
    small = CampaignSpec.from_scenario(
        small_base(3, duration_s=1.0), 2, 1, duration_s=1.0, plants=("ideal", spec.plants[1])
    )
    agg = montecarlo_cmd.run_spec(small, tmp_path, jobs=1, progress=False, plot=False)
    assert agg["runs_expected"] == 4 and agg["runs"] == 4
    assert set(agg["plants"]) == {"ideal", spec.plants[1]}
    for p in small.plants:
        assert agg["plants"][p]["runs"] == 2
        toml = (tmp_path / "runs" / p / "1" / "scenario.toml").read_text()
        assert f'preset = "{p}"' in toml
    # the presets fly the same randomized geometry (paired), only the plant differs
    a = (tmp_path / "runs" / "ideal" / "0" / "scenario.toml").read_text().splitlines()
    b = (tmp_path / "runs" / spec.plants[1] / "0" / "scenario.toml").read_text().splitlines()
    assert [x for x in a if "position" in x] == [x for x in b if "position" in x]
