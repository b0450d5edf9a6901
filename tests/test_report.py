"""formation report: loading run dirs, figures, animation, report.md, errors.

Synthetic run dirs are written by the real writer (tools.sim_cmd.write_run) from hand-built
trajectories; one test flies the real team simulation and reports it.
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from companion.config import load_scenario
from companion.randomize import scenario_toml
from tests.campaign_scenarios import small_base
from tools import report_cmd
from tools.report import (
    RunDirError,
    collision_pairs,
    emergency_intervals,
    load_run,
    make_report,
    pairwise_separation,
    separation_figure,
)
from tools.sim_cmd import write_run

HW = 2.3  # protection half-width written to design.json [m]


def _scenario(tmp_path: Path, n: int = 3):
    f = tmp_path / "base.toml"
    f.write_text(scenario_toml(small_base(n)))
    return load_scenario(f)


def write_synthetic(
    out: Path,
    tmp_path: Path,
    *,
    T: int = 60,
    crash_at: int | None = None,
    summary: dict | None = None,
) -> Path:
    """Three vehicles flying north side by side, converging; vehicle 2 in emergency for steps
    10-19 and vehicle 3 for 30-31. With ``crash_at``, vehicle 2 jumps onto vehicle 1 from then."""
    s = _scenario(tmp_path)
    nv, ts = s.n_vehicles, s.model.period_s
    t = np.arange(T) * ts
    p0 = np.array([v.position_m for v in s.vehicles])
    pos = p0[None] + np.outer(t, [1.0, 0.0, 0.0])[:, None, :]
    pos[:, :, 1] *= (1 - 0.5 * t / t[-1])[:, None]  # converge east-west
    if crash_at is not None:
        pos[crash_at:, 1] = pos[crash_at:, 0] + np.array([0.1, 0.0, 0.0])
    vel = np.gradient(pos, ts, axis=0)
    acc = np.gradient(vel, ts, axis=0)[:, :, :2]
    mode = np.zeros((T, nv), int)
    mode[10:20, 1] = 1
    mode[30:32, 2] = 1
    reason = [["infeasible" if mode[k, i] else "feasible" for i in range(nv)] for k in range(T)]
    solve = np.random.default_rng(0).lognormal(1.0, 0.4, (T, nv))
    nb = [[tuple(j + 1 for j in range(nv) if j != i) for i in range(nv)] for _ in range(T)]
    run = SimpleNamespace(
        scenario=s,
        design=SimpleNamespace(zone=SimpleNamespace(half_width_m=HW)),
        ids=[v.id for v in s.vehicles],
        t_s=t,
        pos_m=pos,
        vel_m_s=vel,
        u_m_s2=acc,
        mode=mode,
        reason=reason,
        neighbours=nb,
        solve_ms=solve,
    )
    write_run(run, summary if summary is not None else {"scenario": s.name}, out)
    return out


@pytest.fixture
def run_dir(tmp_path):
    return write_synthetic(tmp_path / "run", tmp_path)


def test_report_writes_every_figure_and_the_animation(run_dir, tmp_path):
    out = tmp_path / "rep"
    files = make_report(run_dir, out, animation=True, max_frames=12)
    names = [f.name for f in files]
    for n in ("trajectories.png", "separation.png", "modes.png", "solve_times.png", "flight.gif"):
        assert n in names
        with Image.open(out / n) as im:
            assert im.size[0] > 300 and im.size[1] > 200
    with Image.open(out / "flight.gif") as im:
        assert im.n_frames >= 12  # sub-sampled to at most 12 (+ the last step)
        assert im.n_frames <= 13
    md = (out / "report.md").read_text()
    for n in names[:-1]:
        assert n in md
    assert "No collision" in md
    # the figures went to --out, not into the run dir
    assert not (run_dir / "separation.png").exists()


def test_default_out_is_the_run_dir(run_dir):
    files = make_report(run_dir, animation=False)
    assert all(f.parent == run_dir for f in files)
    assert (run_dir / "report.md").exists() and not (run_dir / "flight.gif").exists()


def _independent_distances(run_dir: Path) -> tuple[list[float], dict[tuple[int, int], list]]:
    """Read the CSVs with the csv module and compute planar distances with math.hypot."""
    rows = {}
    for f in sorted(run_dir.glob("vehicle_*.csv")):
        with open(f) as fh:
            rows[int(f.stem.split("_")[1])] = [
                (float(r["t_s"]), float(r["north_m"]), float(r["east_m"]))
                for r in csv.DictReader(fh)
            ]
    ids = sorted(rows)
    t = [r[0] for r in rows[ids[0]]]
    dist = {}
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            dist[(a, b)] = [
                math.hypot(ra[1] - rb[1], ra[2] - rb[2])
                for ra, rb in zip(rows[a], rows[b], strict=True)
            ]
    return t, dist


def test_separation_plot_data_equals_an_independent_computation(run_dir):
    run = load_run(run_dir)
    t, dist = _independent_distances(run_dir)
    pairs, d = pairwise_separation(run)
    for j, (a, b) in enumerate(pairs):
        np.testing.assert_allclose(d[:, j], dist[(run.ids[a], run.ids[b])], atol=1e-9)
    expected_min = [min(col[k] for col in dist.values()) for k in range(len(t))]
    fig = separation_figure(run)
    (line,) = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "minimum over pairs"]
    np.testing.assert_allclose(line.get_xdata(), t, atol=1e-9)
    np.testing.assert_allclose(line.get_ydata(), expected_min, atol=1e-9)
    hlines = {
        round(float(ln.get_ydata()[0]), 9)
        for ln in fig.axes[0].get_lines()
        if ln.get_label() in ("collision distance", "2 x zone half-width")
    }
    assert hlines == {round(run.collision_distance_m, 9), round(2 * HW, 9)}


def test_mode_intervals_are_the_emergency_steps(run_dir):
    run = load_run(run_dir)
    assert run.ids == (1, 2, 3)
    ts = run.period_s
    assert emergency_intervals(run.mode[:, 0], run.t_s, ts) == []
    (iv,) = emergency_intervals(run.mode[:, 1], run.t_s, ts)
    assert iv == pytest.approx((10 * ts, 10 * ts))
    (iv,) = emergency_intervals(run.mode[:, 2], run.t_s, ts)
    assert iv == pytest.approx((30 * ts, 2 * ts))


def test_a_run_with_a_collision_is_reported_as_such(tmp_path, capsys):
    d = write_synthetic(tmp_path / "crash", tmp_path, crash_at=40)
    run = load_run(d)
    assert collision_pairs(run) == [(1, 2)]
    rc = report_cmd.main([str(d), "--out", str(tmp_path / "o"), "--no-animation"])
    assert rc == report_cmd.EXIT_COLLISION
    assert "COLLISION between [(1, 2)]" in capsys.readouterr().err
    assert "COLLISION between [(1, 2)]" in (tmp_path / "o" / "report.md").read_text()


def test_a_collision_only_the_summary_saw_is_reported(tmp_path):
    """Between control steps only the sim's sub-step check sees it: the summary decides."""
    d = write_synthetic(
        tmp_path / "sub", tmp_path, summary={"collisions": 1, "collision_pairs": [[2, 3]]}
    )
    assert collision_pairs(load_run(d)) == [(2, 3)]
    assert report_cmd.main([str(d), "--no-animation"]) == report_cmd.EXIT_COLLISION


def test_clean_run_exit_zero_and_prints_where(run_dir, capsys):
    assert report_cmd.main([str(run_dir), "--no-animation"]) == 0
    out = capsys.readouterr().out
    assert str(run_dir / "separation.png") in out and str(run_dir / "report.md") in out


@pytest.mark.parametrize(
    "breakage, message",
    [
        ("missing", "no such file"),
        ("empty", "not a run"),
        ("no_column", "missing column(s) solve_ms"),
        ("bad_number", "line 4: malformed row"),  # lines[3] is line 4 of the file
        ("short", "rows, but vehicle_1.csv has"),
        ("bad_json", "design.json: not valid JSON"),
        ("no_design", "protection"),
    ],
)
def test_malformed_run_dirs_are_clear_errors_exit_2(tmp_path, capsys, breakage, message):
    d = tmp_path / "run"
    if breakage == "missing":
        pass
    elif breakage == "empty":
        d.mkdir()
    else:
        write_synthetic(d, tmp_path)
        f = d / "vehicle_2.csv"
        lines = f.read_text().splitlines()
        if breakage == "no_column":
            f.write_text("\n".join(ln.rsplit(",", 1)[0] for ln in lines) + "\n")
        elif breakage == "bad_number":
            parts = lines[3].split(",")
            parts[1] = "north?"
            lines[3] = ",".join(parts)
            f.write_text("\n".join(lines) + "\n")
        elif breakage == "short":
            f.write_text("\n".join(lines[:-3]) + "\n")
        elif breakage == "bad_json":
            (d / "design.json").write_text("{half")
        elif breakage == "no_design":
            (d / "design.json").write_text(json.dumps({"collision_distance_m": 1.0}))
            (d / "scenario.toml").unlink()
    with pytest.raises(RunDirError, match=re.escape(message)):
        load_run(d)
    assert report_cmd.main([str(d), "--no-animation"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("formation report: ") and message in err


def test_report_of_a_real_simulated_run(tmp_path):
    """The real team simulation (3 vehicles, 3 s) through write_run, then the report."""
    from tools.sim_cmd import simulate_to_dir

    s = small_base(3, duration_s=3.0)
    f = tmp_path / "small.toml"
    f.write_text(scenario_toml(s))
    summary, run, _ = simulate_to_dir(
        load_scenario(f), tmp_path / "sim", progress=False, plots=False
    )
    files = make_report(tmp_path / "sim", tmp_path / "rep", animation=True, max_frames=8)
    assert (tmp_path / "rep" / "flight.gif").exists() and len(files) == 6
    data = load_run(tmp_path / "sim")
    np.testing.assert_allclose(data.pos_m, run.pos_m, atol=1e-4)  # CSVs hold 4 decimals
    np.testing.assert_array_equal(data.mode, run.mode)
    assert data.half_width_m == pytest.approx(run.design.zone.half_width_m)
    # control-step separations can only be >= the sim's sub-step minimum
    _, d = pairwise_separation(data)
    assert d.min() >= summary["min_separation_m"] - 1e-3
    md = (tmp_path / "rep" / "report.md").read_text()
    assert ("No collision" in md) == (summary["collisions"] == 0)
