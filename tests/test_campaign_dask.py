"""Campaigns on Dask (tools/campaign_engine.py) with real processes on 127.0.0.1: the same seed
gives the same campaign, run by run, on the local pool, on a LocalCluster and on a two-worker
cluster started by hand (``dask scheduler`` + 2 x ``dask worker``); killing a worker mid-campaign
loses no run and duplicates none. Run inside a private network namespace (HELPERS.md)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed", reason="needs the campaign extra (dask)")

from companion.randomize import scenario_toml  # noqa: E402
from tests.campaign_scenarios import small_base  # noqa: E402
from tools.campaign_spec import CampaignSpec  # noqa: E402
from tools.campaign_store import TABLE_NAME  # noqa: E402
from tools.montecarlo_cmd import main, run_spec  # noqa: E402

pytestmark = pytest.mark.cluster

ROOT = Path(__file__).resolve().parent.parent
DUR = 2.0  # 10 control steps: a run takes about a second (the kill must land mid-run)
VOLATILE_RECORD = ("worker", "wall_time_s", "solve_ms")
VOLATILE_AGG = ("timing", "solve_time_ms", "lost")


def _spec(runs: int, seed: int, dur: float = DUR) -> CampaignSpec:
    return CampaignSpec.from_scenario(small_base(3, duration_s=dur), runs, seed, duration_s=dur)


def _table(out: Path) -> list[dict]:
    with sqlite3.connect(out / TABLE_NAME) as db:
        rows = db.execute("SELECT plant, run, record FROM runs ORDER BY plant, run").fetchall()
    return [{"key": (p, k), **json.loads(r)} for p, k, r in rows]


def _stable(out: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in VOLATILE_RECORD} for r in _table(out)]


def _strip(agg: dict) -> dict:
    return {k: v for k, v in agg.items() if k not in VOLATILE_AGG}


class HandCluster:
    """``dask scheduler`` and two ``dask worker`` processes (no nanny: a killed worker stays
    dead), one thread each, on 127.0.0.1, found through a scheduler file."""

    def __init__(self, tmp: Path, n_workers: int = 2):
        self.file = tmp / "scheduler.json"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the workers import formation
        dask = [sys.executable, "-m", "dask"]
        self.scheduler = subprocess.Popen(
            # its HTTP server too (health, metrics) on loopback: it defaults to all interfaces
            [*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard"]
            + ["--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(self.file)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self.workers = []
        deadline = time.monotonic() + 60
        while not self.file.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        for i in range(n_workers):
            self.workers.append(
                subprocess.Popen(
                    [*dask, "worker", "--scheduler-file", str(self.file), "--nthreads", "1"]
                    + ["--no-nanny", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]
                    + ["--host", "127.0.0.1", "--name", f"w{i}"],
                    env=env,
                    cwd=tmp,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        self.client = distributed.Client(scheduler_file=str(self.file), timeout="60s")
        self.client.wait_for_workers(n_workers, timeout=120)

    def close(self) -> None:
        try:
            self.client.shutdown()  # the scheduler closes its workers, then itself
        except Exception:  # noqa: BLE001 - a dead scheduler: the processes are ended below
            self.client.close()
        for p in [*self.workers, self.scheduler]:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def hand_cluster(tmp_path):
    c = HandCluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def test_same_seed_same_campaign_on_pool_localcluster_and_a_hand_started_cluster(
    tmp_path, hand_cluster
):
    spec = _spec(6, 21, dur=1.0)
    pool = run_spec(spec, tmp_path / "pool", engine="local", jobs=2, progress=False, plot=False)
    local = run_spec(spec, tmp_path / "lc", engine="dask", jobs=2, progress=False, plot=False)
    hand = run_spec(
        spec,
        tmp_path / "hand",
        engine="dask",
        scheduler=str(hand_cluster.file),
        progress=False,
        plot=False,
    )
    assert pool["runs"] == 6 and pool["runs_ok"] == 6
    assert _strip(local) == _strip(pool) and _strip(hand) == _strip(pool)
    assert _stable(tmp_path / "lc") == _stable(tmp_path / "pool")
    assert _stable(tmp_path / "hand") == _stable(tmp_path / "pool")
    for k in range(6):  # the very same scenarios, rebuilt on each worker from (spec, k)
        want = scenario_toml(spec.scenario("", k))
        for d in ("pool", "lc", "hand"):
            assert (tmp_path / d / "runs" / str(k) / "scenario.toml").read_text() == want
    # both hand-started workers flew runs (and the client process flew none)
    pids = {w.pid for w in hand_cluster.workers}
    flown_by = {int(r["worker"].rsplit(":", 1)[1]) for r in _table(tmp_path / "hand")}
    assert flown_by == pids
    assert (local["timing"]["engine"], hand["timing"]["jobs"]) == ("dask", 2)


def test_killing_a_worker_mid_campaign_loses_nothing_and_duplicates_nothing(tmp_path, hand_cluster):
    spec = _spec(6, 5)
    killed: dict = {}

    def kill_a_busy_worker(rec: dict) -> None:
        if killed:
            return
        busy = {a: ks for a, ks in hand_cluster.client.processing().items() if ks}
        assert busy, "no run in flight when the first one landed"
        addr, keys = sorted(busy.items())[0]
        pid = hand_cluster.client.run(os.getpid, workers=[addr])[addr]
        os.kill(pid, signal.SIGKILL)
        killed.update(pid=pid, keys=list(keys))

    agg = run_spec(
        spec,
        tmp_path / "mc",
        engine="dask",
        scheduler=str(hand_cluster.file),
        progress=False,
        plot=False,
        on_result=kill_a_busy_worker,
    )
    victim = next(w for w in hand_cluster.workers if w.pid == killed["pid"])
    assert victim.wait(timeout=10) == -signal.SIGKILL
    rows = _table(tmp_path / "mc")
    assert [r["key"] for r in rows] == [("", k) for k in range(6)]  # each run exactly once
    assert all(r["status"] == "ok" for r in rows)
    assert agg["runs"] == 6 and agg["runs_missing"] == 0 and agg["lost"] == []
    # the runs that were on the killed worker were flown by the survivor
    lost_runs = {int(k.rsplit("-", 1)[1]) for k in killed["keys"]}
    survivor = f":{next(w.pid for w in hand_cluster.workers if w.pid != killed['pid'])}"
    assert lost_runs and all(rows[k]["worker"].endswith(survivor) for k in lost_runs)
    for k in range(6):
        s = json.loads((tmp_path / "mc" / "runs" / str(k) / "summary.json").read_text())
        assert s["run"] == k and s["status"] == "ok"


def test_cli_dask_engine_on_a_local_cluster(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(scenario_toml(small_base(3, duration_s=1.0)))
    out = tmp_path / "mc"
    argv = [str(cfg), "--runs", "2", "--duration", "1", "--out", str(out), "--engine", "dask"]
    rc = main([*argv, "--jobs", "1", "--quiet", "--no-plot"])
    agg = json.loads((out / "aggregate.json").read_text())
    assert rc == (3 if agg["runs_with_collision"] else 0)
    assert agg["runs"] == 2 and agg["timing"]["engine"] == "dask"
    assert "2 runs flown now, dask, 1 workers" in capsys.readouterr().out
    argv[argv.index(str(out))] = str(tmp_path / "other")  # runs missing: the engine starts
    assert main([*argv, "--scheduler", "tcp://127.0.0.1:9", "--quiet"]) == 2
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in capsys.readouterr().err
    assert main([str(cfg), "--scheduler", "tcp://127.0.0.1:9", "--out", str(out)]) == 2
    assert "--scheduler: needs --engine dask" in capsys.readouterr().err


def test_the_local_cluster_listens_on_loopback_only():
    import psutil

    from tools.campaign_engine import _dask_client

    client, cluster = _dask_client(1, None)
    try:
        me = psutil.Process()
        procs = [me, *me.children(recursive=True)]
        listening = [
            c.laddr
            for p in procs
            for c in p.net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN
        ]
    finally:
        client.close()
        cluster.close()
    assert len(listening) >= 3  # scheduler, its HTTP server, the worker
    assert {a.ip for a in listening} == {"127.0.0.1"}, listening
    assert 8787 not in {a.port for a in listening}  # no fixed (dashboard) port
