"""Campaign results table (tools/campaign_store.py): runs written as they land, resume after an
interruption, refusal of another campaign's directory, exactly once per run, --report, progress
without tqdm. Real campaigns of tiny real simulations (3 vehicles, 5-10 control steps)."""

from __future__ import annotations

import functools
import json
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.randomize import RandomizeOptions, scenario_toml
from companion.team import run_team
from tests.campaign_scenarios import small_base
from tools import montecarlo_cmd
from tools.campaign_spec import CampaignSpec
from tools.campaign_store import TABLE_NAME, CampaignMismatch, CampaignStore
from tools.montecarlo_cmd import run_campaign

ROOT = Path(__file__).resolve().parent.parent
BASE = small_base(3, duration_s=1.0)
DUR = 1.0
VOLATILE = ("timing", "solve_time_ms", "lost")  # wall-clock dependent, or about one attempt


def _strip(agg: dict) -> dict:
    return {k: v for k, v in agg.items() if k not in VOLATILE}


def _rows(out: Path) -> list[tuple]:
    with sqlite3.connect(out / TABLE_NAME) as db:
        return db.execute("SELECT plant, run, status FROM runs ORDER BY plant, run").fetchall()


FLOWN: list[int] = []  # runs flown in this process by fly_counting
STOP_AT: set[int] = set()  # fly_counting raises KeyboardInterrupt at these runs


def fly_counting(scenario, duration_s=None, exit_flag: str | None = None):
    """The real flight; records the run index; a Ctrl-C at the runs in STOP_AT; a dead worker
    process (os._exit) at run 1 while the file ``exit_flag`` exists."""
    k = int(scenario.name.rsplit("_mc", 1)[1])
    if exit_flag is not None and k == 1 and os.path.exists(exit_flag):
        os._exit(17)
    if k in STOP_AT:
        raise KeyboardInterrupt
    FLOWN.append(k)
    return run_team(scenario, duration_s=duration_s)


def test_an_interrupted_campaign_flies_only_what_is_missing(tmp_path):
    FLOWN.clear()
    STOP_AT.clear()
    STOP_AT.add(1)
    with pytest.raises(KeyboardInterrupt):
        run_campaign(BASE, 3, 6, 1, tmp_path / "a", DUR, progress=False, fly=fly_counting)
    assert FLOWN == [0]
    assert _rows(tmp_path / "a") == [("", 0, "ok")]  # landed before the stop
    STOP_AT.clear()
    FLOWN.clear()
    agg = run_campaign(BASE, 3, 6, 1, tmp_path / "a", DUR, progress=False, fly=fly_counting)
    assert FLOWN == [1, 2] and agg["timing"]["runs_flown"] == 2
    assert _rows(tmp_path / "a") == [("", k, "ok") for k in range(3)]
    fresh = run_campaign(BASE, 3, 6, 1, tmp_path / "b", DUR, progress=False, fly=fly_counting)
    assert _strip(agg) == _strip(fresh)
    FLOWN.clear()  # the same command once more flies nothing
    again = run_campaign(BASE, 3, 6, 1, tmp_path / "a", DUR, progress=False, fly=fly_counting)
    assert FLOWN == [] and again["timing"]["runs_flown"] == 0 and _strip(again) == _strip(fresh)


def test_more_runs_in_the_same_directory_extend_the_campaign(tmp_path):
    FLOWN.clear()
    STOP_AT.clear()
    run_campaign(BASE, 2, 4, 1, tmp_path, DUR, progress=False, plot=False, fly=fly_counting)
    agg = run_campaign(BASE, 3, 4, 1, tmp_path, DUR, progress=False, plot=False, fly=fly_counting)
    assert FLOWN == [0, 1, 2] and agg["runs"] == 3
    fewer = run_campaign(BASE, 1, 4, 1, tmp_path, DUR, progress=False, plot=False, fly=fly_counting)
    assert fewer["runs"] == 1 and len(_rows(tmp_path)) == 3  # the table keeps every run


def test_a_killed_client_resumes_with_the_same_command(tmp_path):
    """SIGKILL the real `formation montecarlo` process after its first run landed; the same
    command again flies only the missing runs, each exactly once."""
    cfg = tmp_path / "small.toml"
    cfg.write_text(scenario_toml(small_base(3, duration_s=1.0)))
    out = tmp_path / "mc"
    cmd = [sys.executable, "-m", "tools.montecarlo_cmd", str(cfg), "--runs", "4", "--seed", "2"]
    cmd += ["--out", str(out), "--jobs", "1", "--duration", "1", "--quiet", "--no-plot"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / TABLE_NAME).is_file():
                try:
                    if _rows(out):
                        break
                except sqlite3.OperationalError:  # the table is being created
                    pass
            time.sleep(0.05)
        proc.kill()
    finally:
        proc.wait(timeout=30)
    before = _rows(out)
    assert 1 <= len(before) < 4, before
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, montecarlo_cmd.EXIT_COLLISION), r.stderr
    assert f"({4 - len(before)} runs flown now" in r.stdout
    assert _rows(out) == [("", k, "ok") for k in range(4)]
    for k in range(4):
        assert json.loads((out / "runs" / str(k) / "summary.json").read_text())["run"] == k


def test_a_dead_local_worker_loses_runs_but_records_no_false_failure(tmp_path):
    STOP_AT.clear()
    flag = tmp_path / "exit_at_run_1"
    flag.touch()
    fly = functools.partial(fly_counting, exit_flag=str(flag))
    agg = run_campaign(BASE, 2, 9, 2, tmp_path, DUR, progress=False, plot=False, fly=fly)
    assert agg["runs_failed"] == 0 and agg["runs_missing"] >= 1
    assert 1 in [x["run"] for x in agg["lost"]]
    assert ("", 1, "ok") not in _rows(tmp_path)
    assert montecarlo_cmd._exit_status(agg, tmp_path) == montecarlo_cmd.EXIT_FAILED
    flag.unlink()
    agg = run_campaign(BASE, 2, 9, 2, tmp_path, DUR, progress=False, plot=False, fly=fly)
    assert agg["runs_missing"] == 0 and _rows(tmp_path) == [("", k, "ok") for k in range(2)]


def test_a_directory_of_another_campaign_is_refused(tmp_path, capsys):
    run_campaign(BASE, 1, 1, 1, tmp_path, DUR, progress=False, plot=False)
    with pytest.raises(CampaignMismatch, match=r"another campaign \(different seed\)"):
        run_campaign(BASE, 1, 2, 1, tmp_path, DUR, progress=False, plot=False)
    o = RandomizeOptions(peer_loss=(0.0, 0.5))
    with pytest.raises(CampaignMismatch, match=r"different randomize\.peer_loss\)"):
        run_campaign(BASE, 1, 1, 1, tmp_path, DUR, o, progress=False, plot=False)
    with pytest.raises(CampaignMismatch, match=r"different duration_s, randomize\."):
        run_campaign(BASE, 1, 1, 1, tmp_path, 2.0, progress=False, plot=False)
    assert len(_rows(tmp_path)) == 1  # nothing was flown into it
    cfg = tmp_path / "small.toml"
    cfg.write_text(scenario_toml(BASE))
    argv = [str(cfg), "--runs", "1", "--seed", "3", "--duration", "1", "--out", str(tmp_path)]
    assert montecarlo_cmd.main([*argv, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"formation montecarlo: {tmp_path}: holds results of another campaign" in err
    assert "different seed)" in err


def test_each_run_is_in_the_table_once(tmp_path):
    spec = CampaignSpec.from_scenario(BASE, 2, 0, duration_s=DUR)
    store = CampaignStore.open(tmp_path, spec)
    rec = {"plant": "", "run": 0, "status": "ok", "solve_ms": [1.0, 2.0], "files": {}}
    assert store.add(rec) is True
    assert store.add({**rec, "status": "failed"}) is False  # a second landing changes nothing
    assert store.count() == 1 and store.records()[0]["status"] == "ok"
    assert store.records()[0]["solve_ms"].tolist() == [1.0, 2.0]
    store.close()


def test_report_rebuilds_the_aggregate_and_plots_from_the_table(tmp_path, capsys):
    agg = run_campaign(BASE, 3, 5, 1, tmp_path, DUR, progress=False)
    (tmp_path / "aggregate.json").unlink()
    (tmp_path / "montecarlo.png").unlink()
    rc = montecarlo_cmd.main(["--report", str(tmp_path)])
    assert rc == (montecarlo_cmd.EXIT_COLLISION if agg["runs_with_collision"] else 0)
    rebuilt = json.loads((tmp_path / "aggregate.json").read_text())
    assert _strip(rebuilt) == _strip(json.loads(json.dumps(agg)))
    assert rebuilt["solve_time_ms"] == json.loads(json.dumps(agg["solve_time_ms"]))
    assert (tmp_path / "montecarlo.png").stat().st_size > 10_000
    assert "runs           3 (3 ok, 0 failed), seed 5" in capsys.readouterr().out
    assert montecarlo_cmd.main(["--report", str(tmp_path / "nothing")]) == 2
    assert "not a campaign directory" in capsys.readouterr().err


def test_progress_without_tqdm_prints_done_failed_and_eta(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tqdm", None)  # `import tqdm` now raises ImportError
    run_campaign(BASE, 2, 0, 1, tmp_path, DUR, progress=True, plot=False)
    err = capsys.readouterr().err
    assert "montecarlo small: 2/2 runs, 0 failed, 0 collided, done" in err


def test_progress_bar_counts_earlier_attempts(tmp_path, capsys):
    run_campaign(BASE, 1, 0, 1, tmp_path, DUR, progress=False, plot=False)
    run_campaign(BASE, 2, 0, 1, tmp_path, DUR, progress=True, plot=False)
    err = capsys.readouterr().err
    assert "montecarlo small" in err and "2/2" in err and "failed=0" in err
