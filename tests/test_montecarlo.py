"""formation montecarlo: determinism, aggregation, failed-run isolation, progress, CLI.

Real campaigns of tiny real simulations (3 vehicles, a few control steps)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from companion.randomize import RandomizeOptions, scenario_toml
from companion.team import run_team
from tests.campaign_scenarios import small_base
from tools import montecarlo_cmd
from tools.montecarlo_cmd import randomized_scenario, run_campaign

BASE = small_base(3, duration_s=1.0)
DUR = 1.0  # 5 control steps per run
TIMING_KEYS = ("timing", "solve_time_ms")  # wall-clock dependent


class InjectedFault(RuntimeError):
    pass


def fly_failing_odd(scenario, duration_s=None):
    """Fault injection: the real flight, except that runs with an odd index raise."""
    if int(scenario.name.rsplit("_mc", 1)[1]) % 2 == 1:
        raise InjectedFault(f"injected fault in {scenario.name}")
    return run_team(scenario, duration_s=duration_s)


def _strip(agg: dict) -> dict:
    return {k: v for k, v in agg.items() if k not in TIMING_KEYS}


def test_campaign_is_deterministic_and_independent_of_jobs(tmp_path):
    a = run_campaign(BASE, 3, 11, 1, tmp_path / "a", DUR, progress=False)
    b = run_campaign(BASE, 3, 11, 2, tmp_path / "b", DUR, progress=False)
    assert _strip(a) == _strip(b)
    assert a["runs"] == 3 and a["runs_ok"] == 3
    for k in range(3):
        sa = (tmp_path / "a" / "runs" / str(k) / "scenario.toml").read_text()
        sb = (tmp_path / "b" / "runs" / str(k) / "scenario.toml").read_text()
        assert sa == sb
    c = run_campaign(BASE, 3, 12, 1, tmp_path / "c", DUR, progress=False, plot=False)
    assert _strip(c) != _strip(a)  # another seed, other scenarios


def test_aggregate_agrees_with_the_per_run_summaries(tmp_path):
    agg = run_campaign(BASE, 3, 5, 1, tmp_path, DUR, progress=False)
    on_disk = json.loads((tmp_path / "aggregate.json").read_text())
    assert _strip(on_disk) == _strip(json.loads(json.dumps(agg)))
    runs = [json.loads((tmp_path / "runs" / str(k) / "summary.json").read_text()) for k in range(3)]
    assert [r["status"] for r in runs] == ["ok"] * 3
    assert agg["collisions_total"] == sum(r["collisions"] for r in runs)
    assert agg["runs_with_collision"] == sum(1 for r in runs if r["collisions"])
    seps = [r["min_separation_m"] for r in runs]
    assert agg["min_separation_m"]["min"] == pytest.approx(min(seps))
    assert agg["min_separation_m"]["p50"] == pytest.approx(float(np.median(seps)))
    events = sum(r["emergency_events"] for r in runs)
    veh_min = sum(r["vehicles"] * r["duration_s"] for r in runs) / 60
    assert agg["emergency"]["events_total"] == events
    assert agg["emergency"]["events_per_vehicle_minute"] == pytest.approx(events / veh_min)
    done = sum(r["time_to_formation_s"] is not None for r in runs)
    assert agg["completion_rate"] == pytest.approx(done / 3)
    misses = sum(r["deadline_misses"] for r in runs)
    assert agg["deadline_miss_rate"] == pytest.approx(misses / sum(r["steps"] * 3 for r in runs))
    st = agg["solve_time_ms"]
    assert st["samples"] > 0 and st["p50"] <= st["p95"] <= st["max"]
    assert max(r["solve_time_ms"]["max"] for r in runs) == pytest.approx(st["max"], rel=1e-6)
    assert (tmp_path / "montecarlo.png").stat().st_size > 10_000
    # each run's scenario.toml is the randomized scenario of that index
    s1 = randomized_scenario(BASE, 5, 1)
    assert (tmp_path / "runs" / "1" / "scenario.toml").read_text() == scenario_toml(s1)
    assert runs[1]["scenario"] == s1.name == "small_mc1"


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_failing_run_is_isolated(tmp_path, jobs):
    agg = run_campaign(
        BASE, 3, 3, jobs, tmp_path, DUR, progress=False, plot=False, fly=fly_failing_odd
    )
    assert agg["runs"] == 3 and agg["runs_ok"] == 2 and agg["runs_failed"] == 1
    assert [f["run"] for f in agg["failed"]] == [1]
    assert "InjectedFault: injected fault in small_mc1" in agg["failed"][0]["error"]
    tb = (tmp_path / "runs" / "1" / "traceback.txt").read_text()
    assert "Traceback" in tb and "fly_failing_odd" in tb
    assert json.loads((tmp_path / "runs" / "1" / "summary.json").read_text())["status"] == "failed"
    for k in (0, 2):
        assert (
            json.loads((tmp_path / "runs" / str(k) / "summary.json").read_text())["status"] == "ok"
        )
        assert not (tmp_path / "runs" / str(k) / "traceback.txt").exists()


def test_progress_bar_on_stderr(tmp_path, capsys):
    run_campaign(BASE, 2, 0, 1, tmp_path, DUR, progress=True, plot=False)
    err = capsys.readouterr().err
    assert "montecarlo small" in err and "2/2" in err


def test_cli_writes_the_campaign_and_exits_zero(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(scenario_toml(BASE))
    out = tmp_path / "mc"
    rc = montecarlo_cmd.main(
        [
            str(cfg),
            "--runs",
            "2",
            "--seed",
            "4",
            "--out",
            str(out),
            "--jobs",
            "1",
            "--duration",
            str(DUR),
            "--quiet",
            "--save-runs",
        ]
    )
    text = capsys.readouterr().out
    agg = json.loads((out / "aggregate.json").read_text())
    assert rc == (montecarlo_cmd.EXIT_COLLISION if agg["runs_with_collision"] else 0)
    assert "runs           2 (2 ok, 0 failed), seed 4" in text
    # --save-runs: each run is a full run dir that formation report can draw
    from tools.report import load_run

    run = load_run(out / "runs" / "0")
    assert run.n_vehicles == 3 and run.n_steps == 5


def test_cli_bad_config_and_bad_arguments_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 3\n")
    assert montecarlo_cmd.main([str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "formation montecarlo: " in capsys.readouterr().err
    assert montecarlo_cmd.main(["--runs", "0", "--out", str(tmp_path / "x")]) == 2


def test_options_reach_the_runs(tmp_path):
    o = RandomizeOptions(n_obstacles=(2, 2), peer_loss=(0.0, 0.0), inner_loop_tau_s=(0.05, 0.05))
    s = randomized_scenario(BASE, 9, 0, o)
    assert len(s.obstacles) == 2 and s.model.inner_loop_tau_s == pytest.approx(0.05)
    agg = run_campaign(BASE, 1, 9, 1, tmp_path, DUR, o, progress=False, plot=False)
    assert tuple(agg["randomize_options"]["n_obstacles"]) == (2, 2)


def fly_with_overlapping_start(scenario, duration_s=None):
    """The real flight, but run 0 starts vehicle 2 0.3 m from vehicle 1 (inside the collision
    distance): the real separation check must flag it and the campaign must count it."""
    init = None
    if scenario.name.endswith("_mc0"):
        n = scenario.model.dimensions
        init = np.array([np.r_[v.position_m[:n], v.velocity_m_s[:n]] for v in scenario.vehicles])
        init[1, :n] = init[0, :n] + 0.3 / np.sqrt(n)
    return run_team(scenario, duration_s=duration_s, initial_states=init)


def test_a_collided_run_is_counted(tmp_path):
    agg = run_campaign(
        BASE, 2, 1, 1, tmp_path, DUR, progress=False, plot=True, fly=fly_with_overlapping_start
    )
    assert agg["runs_with_collision"] >= 1
    assert 0 in [c["run"] for c in agg["collided_runs"]]
    assert agg["min_separation_m"]["min"] < BASE.protection.collision_distance_m
    s0 = json.loads((tmp_path / "runs" / "0" / "summary.json").read_text())
    assert s0["collisions"] >= 1 and [1, 2] in s0["collision_pairs"]
