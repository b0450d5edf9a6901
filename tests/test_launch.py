"""``formation launch`` end to end: SITL, radio hub and one companion process per vehicle, all
as OS processes on 127.0.0.1; the run directory and summary.json; ``formation report`` reads it;
``formation replay`` re-emits and re-runs its tlogs. The comparison with ``formation sim`` is
marked slow."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_scenario
from mavlink_bridge.testing import free_port_range
from mavlink_bridge.tlog import read_tlog

REPO = Path(__file__).resolve().parents[1]
THREE = REPO / "configs" / "launch_three.toml"
LAUNCH_SPEEDUP = 1.0


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    from tools.launch import launch

    out = tmp_path_factory.mktemp("launch")
    # real time: the companions' guarantees (a step per period, the solver within its limit)
    # are for real time; at speed-up 2 the period and the solver limit halve, and what passes
    # depends on how fast and idle the machine is (19 missed steps at load 8 on 2 cores)
    res = launch(
        THREE,
        out,
        speedup=LAUNCH_SPEEDUP,
        duration_s=10.0,
        base_port=free_port_range(3),
        team_port=free_port_range(3),
        run_up_s=3.0,
    )
    return res


@pytest.mark.sitl
def test_launch_writes_a_run_dir_with_the_sim_summary_keys(launched):
    from companion.team import run_team, summarize

    out = launched.out
    assert launched.exit_codes == {1: 0, 2: 0, 3: 0}
    s = json.loads((out / "summary.json").read_text())
    sim = summarize(run_team(load_scenario(THREE), duration_s=1.0))
    assert set(sim) <= set(s)
    assert s["steps"] == 50 and s["vehicles"] == 3
    assert s["collisions"] == 0
    assert s["launch"]["missed_steps"] <= 3
    for vid in (1, 2, 3):
        assert (out / f"vehicle_{vid}.tlog").stat().st_size > 10_000
        rows = (out / f"vehicle_{vid}.csv").read_text().splitlines()
        assert len(rows) == 51
    # summary positions come from the autopilots' streams: check one against the tlog directly
    from tools.launch import read_vehicle_tlog

    d = read_vehicle_tlog(out / "vehicle_2.tlog", load_scenario(THREE), 2)
    t0 = json.loads((out / "start.json").read_text())["t0_s"]
    k = int(np.searchsorted(d["lpn_t"], t0 + 5.0))
    row = rows = (out / "vehicle_2.csv").read_text().splitlines()[1 + 25].split(",")
    assert float(row[0]) == pytest.approx(5.0)
    assert float(row[1]) == pytest.approx(d["lpn_pos"][k, 0], abs=0.05)
    # separation recomputed independently from the raw LOCAL_POSITION_NED samples
    P = {}
    for vid in (1, 2, 3):
        dv = read_vehicle_tlog(out / f"vehicle_{vid}.tlog", load_scenario(THREE), vid)
        sel = (dv["lpn_t"] >= t0) & (dv["lpn_t"] <= t0 + 10.0)
        P[vid] = (dv["lpn_t"][sel], dv["lpn_pos"][sel])
    grid = np.arange(t0 + 0.05, t0 + 9.95, 0.05)
    pos = {v: np.stack([np.interp(grid, *[P[v][0], P[v][1][:, j]]) for j in range(2)], 1)
           for v in P}  # fmt: skip
    dmin = min(np.min(np.linalg.norm(pos[a] - pos[b], axis=1)) for a, b in ((1, 2), (1, 3), (2, 3)))
    assert s["min_separation_m"] == pytest.approx(dmin, abs=0.05)


@pytest.mark.sitl
def test_report_reads_the_launch_dir(launched):
    from tools.report import load_run

    run = load_run(launched.out)
    assert run.t_s.shape[0] == 50


@pytest.mark.sitl
def test_replay_rerun_reproduces_the_recorded_setpoints(launched):
    for vid in (1, 2, 3):
        r = subprocess.run(
            [sys.executable, "-m", "tools.cli", "replay",
             str(launched.out / f"vehicle_{vid}.tlog"), "--rerun",
             "--speedup", str(LAUNCH_SPEEDUP)],
            cwd=REPO, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("rerun")][0]
        compared = int(line.split(" compared")[0].split()[-1])
        assert compared >= 10, line  # not vacuous (time-limited steps under load are not compared)


@pytest.mark.sitl
def test_replay_rerun_detects_a_different_scheme(launched, tmp_path):
    """Same inputs, a different controller weight: the re-run must disagree (exit 1)."""
    src = (launched.out / "scenario.toml").read_text()
    assert "w_input = 0.1" in src
    (tmp_path / "other.toml").write_text(src.replace("w_input = 0.1", "w_input = 3.0"))
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "replay", str(launched.out / "vehicle_1.tlog"),
         "--rerun", "--config", str(tmp_path / "other.toml"), "--speedup", str(LAUNCH_SPEEDUP)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr


@pytest.mark.sitl
def test_replay_reemits_every_record_with_its_timing(launched):
    from mavlink_bridge.connection import open_connection
    from tools.replay_cmd import emit_tlog

    tlog = launched.out / "vehicle_3.tlog"
    recs = list(read_tlog(tlog, types=["HEARTBEAT"]))
    span = recs[-1].timestamp_s - recs[0].timestamp_s
    port = free_port_range(1)
    rx = open_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    got = []

    def listen():
        while True:
            m = rx.recv(["HEARTBEAT"], 3.0)
            if m is None:
                return
            got.append(m)

    th = threading.Thread(target=listen)
    th.start()
    import time

    t0 = time.monotonic()
    sent = emit_tlog(str(tlog), f"udpout:127.0.0.1:{port}", speed=20.0, types=["HEARTBEAT"])
    wall = time.monotonic() - t0
    th.join(10)
    rx.close()
    assert sent == len(recs) == len(got)
    assert wall == pytest.approx(span / 20.0, rel=0.2, abs=0.3)
    assert [m.get_srcSystem() for m in got] == [r.msg.get_srcSystem() for r in recs]


@pytest.mark.sitl
def test_launch_names_the_vehicle_that_does_not_come_up(tmp_path):
    """Vehicle 3's companion points at a port where no autopilot talks: a clear error."""
    from tools.launch import LaunchError, launch

    dead = free_port_range(1)
    with pytest.raises(LaunchError, match=r"vehicle\(s\) not ready .*3 \(connecting\)"):
        launch(
            THREE,
            tmp_path,
            speedup=2.0,
            duration_s=2.0,
            base_port=free_port_range(3),
            team_port=free_port_range(3),
            ready_timeout_s=8.0,
            extra_companion_args={3: ["--autopilot", f"udpin:127.0.0.1:{dead}"]},
        )
    # nothing left running: every child was terminated
    out = subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True, text=True)
    assert out.stdout.strip() == ""


@pytest.mark.sitl
def test_ctrl_c_stops_every_child_and_still_writes_the_run_dir(tmp_path):
    """Ctrl-C in a terminal: SIGINT to the launcher's whole process group."""
    import os
    import signal
    import time

    out = tmp_path / "run"
    team_port = free_port_range(3)
    p = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "launch", str(THREE), "--out", str(out),
         "--speedup", "2", "--duration", "60", "--base-port", str(free_port_range(3)),
         "--team-port", str(team_port)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        end = time.monotonic() + 60
        while not (out / "start.json").exists():
            assert p.poll() is None and time.monotonic() < end, p.communicate()
            time.sleep(0.1)
        time.sleep(5.0)  # flying
        os.killpg(p.pid, signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, stdout + stderr
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert left.stdout.strip() == ""  # SITL and companions (their command lines name DIR)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sk:
        sk.bind(("127.0.0.1", team_port))  # the radio hub's port is free again
    s = json.loads((out / "summary.json").read_text())
    assert s["launch"]["interrupted"] and s["collisions"] == 0
    assert all(c == 0 for c in s["launch"]["exit_codes"].values())  # companions stopped cleanly
    assert 0 < s["steps"] < 300
    for vid in (1, 2, 3):
        sps = list(read_tlog(out / f"vehicle_{vid}.tlog", types=["SET_POSITION_TARGET_LOCAL_NED"]))
        assert sps[-1].msg.type_mask == 3527  # each braked


@pytest.mark.sitl
@pytest.mark.slow
def test_launch_matches_sim_with_an_ideal_radio(tmp_path):
    """The three-vehicle scenario through launch at speed-up 1 (same plant, ideal radio) vs
    ``formation sim``: positions at every step of the first 8 s (the joining manoeuvre, until
    the first dead-lock-recovery decision) within JOIN_TOL_M; zero collisions in both.

    Measured 2026-12-13: 0.13 m over the first 8 s, 0.81 m over the 20 s (later, a solve that
    meets its time limit under load can take another discrete decision; the whole-run figure
    is reported, not asserted).
    """
    from companion.team import run_team, summarize
    from tools.launch import launch

    res = launch(THREE, tmp_path, speedup=1.0, duration_s=20.0, base_port=free_port_range(3),
                 team_port=free_port_range(3))  # fmt: skip
    sim = run_team(load_scenario(THREE), duration_s=20.0)
    devs = []
    for k, vid in enumerate((1, 2, 3)):
        lines = (tmp_path / f"vehicle_{vid}.csv").read_text().splitlines()[1:]
        p = np.array([[float(x) for x in ln.split(",")[1:3]] for ln in lines])
        devs.append(np.linalg.norm(p - sim.pos_m[: len(p), k, :2], axis=1))
    join = max(float(d[:40].max()) for d in devs)
    whole = max(float(d.max()) for d in devs)
    assert res.summary["collisions"] == 0 and summarize(sim)["collisions"] == 0
    assert join <= JOIN_TOL_M, (join, whole)
    print(f"launch vs sim: first 8 s {join:.3f} m, 20 s {whole:.3f} m")


JOIN_TOL_M = 0.3  # measured 0.13 m (speed-up 1); 0.43-0.63 m at speed-up 2 under load
