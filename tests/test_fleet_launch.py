"""``formation launch --fleet`` against autopilots it did not start: our emulator started on its
own (``python -m sitl``, PX4 ports 14540+i style) stands in for a real fleet. The launch must
skip its own emulator, pass the pre-flight, reach formation on launch_three and write the same
run directory as today; with ``--gcs`` a pymavlink ground station sees every vehicle, at the
positions of the run directory."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from mavlink_bridge.connection import open_connection
from mavlink_bridge.testing import free_port_range, free_udp_port
from tests.fleet_helpers import THREE, fleet_file, gcs_position_errors, start_emulator, stop

pytestmark = pytest.mark.sitl


class GroundStation(threading.Thread):
    """A pymavlink ground station listening on 127.0.0.1:port; records (wall time, msg)."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.link = open_connection(
            f"udpin:127.0.0.1:{port}", source_system=255, source_component=190
        )
        self.msgs: list = []
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            m = self.link.recv(None, 0.1)
            if m is not None:
                self.msgs.append((time.time(), m))

    def stop(self) -> None:
        self.halt.set()
        self.join(5.0)
        self.link.close()


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory):
    from tools.launch import launch

    tmp = tmp_path_factory.mktemp("fleet")
    base = free_port_range(3)
    # the config's own plant (what `formation launch` gives its emulator): this test is about
    # the launcher, not about how a stack's drag slows the formation (issue 12 item 4)
    emu = start_emulator(
        THREE, tmp / "emulator.log", "--base-port", str(base), "--status", str(tmp / "emu.json"),
        "--tau", "0",
    )  # fmt: skip
    fleet = fleet_file(tmp / "fleet.toml", [f"udpin:127.0.0.1:{base + i}" for i in range(3)])
    gcs_port = free_udp_port()
    gcs = GroundStation(gcs_port)
    gcs.start()
    try:
        res = launch(
            THREE,
            tmp / "run",
            duration_s=22.0,
            team_port=free_port_range(3),
            fleet=fleet,
            gcs=f"udpout:127.0.0.1:{gcs_port}",
            ready_timeout_s=120.0,
        )
    finally:
        gcs.stop()
        stop(emu)
    return res, gcs.msgs, tmp


def test_fleet_launch_flies_the_given_autopilots_to_formation_and_writes_the_run_dir(fleet_run):
    res, _, tmp = fleet_run
    out = res.out
    assert res.exit_codes == {1: 0, 2: 0, 3: 0}
    assert not (out / "sitl.log").exists()  # the launcher started no emulator of its own
    s = json.loads((out / "summary.json").read_text())
    assert s["collisions"] == 0 and s["steps"] == 110
    assert s["time_to_formation_s"] is not None
    fl = s["launch"]["fleet"]
    assert fl["source"] == str(tmp / "fleet.toml")
    assert fl["vehicles"]["2"]["url"].startswith("udpin:127.0.0.1:")
    assert fl["vehicles"]["2"]["start_offset_m"] < 0.01
    assert fl["vehicles"]["2"]["start_offset_limit_m"] == pytest.approx(2.298, abs=1e-3)
    pre = json.loads((out / "preflight.json").read_text())
    assert all(pre[str(v)]["ok"] for v in (1, 2, 3))
    for vid in (1, 2, 3):
        assert (out / f"vehicle_{vid}.tlog").stat().st_size > 10_000
        assert len((out / f"vehicle_{vid}.csv").read_text().splitlines()) == 111
    # the autopilots the fleet file named are the ones that flew: north ~20 m in 22 s
    emu = json.loads((tmp / "emu.json").read_text())
    assert [v["sysid"] for v in emu["vehicles"]] == [1, 2, 3]
    assert all(v["p"][0] > 10.0 for v in emu["vehicles"]), emu["vehicles"]


def test_gcs_sees_every_vehicle_at_the_run_dirs_positions(fleet_run):
    res, msgs, _ = fleet_run
    out = res.out
    hb = {(m.get_srcSystem(), m.get_srcComponent()) for _, m in msgs if m.get_type() == "HEARTBEAT"}
    assert {(1, 1), (2, 1), (3, 1)} <= hb
    assert not any(m.get_srcComponent() == 191 for _, m in msgs)  # only the autopilots' streams
    for vid in (1, 2, 3):
        gpi = [m for _, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
        gpi = [m for m in gpi if m.get_srcSystem() == vid]
        errs, n_recorded = gcs_position_errors(out, vid, gpi)
        # everything the companion read reached the ground station (idle loopback)
        assert len(gpi) >= 0.9 * n_recorded and n_recorded > 50
        assert len(errs) > 50, vid
        # 1e-7 deg and the 0.2 s step interpolation at 0.9 m/s: centimetres
        assert np.max(errs) < 0.15, (vid, np.max(errs))


@pytest.mark.slow
def test_fleet_launch_over_tcp_to_ardupilot_style_autopilots(tmp_path):
    """ArduPilot SITL's convention (TCP 5760+10i, the autopilot a TCP server): the pre-flight
    connects and closes, then each companion connects again."""
    from tools.launch import launch

    base = free_port_range(3, stride=10)
    emu = start_emulator(
        THREE, tmp_path / "emu.log", "--flavour", "ardupilot", "--link", "tcp",
        "--base-port", str(base),
    )  # fmt: skip
    fleet = fleet_file(
        tmp_path / "ap.toml", [f"tcp:127.0.0.1:{base + 10 * i}" for i in range(3)], "ardupilot"
    )
    try:
        res = launch(
            THREE, tmp_path / "run", duration_s=6.0, team_port=free_port_range(3), fleet=fleet,
            ready_timeout_s=120.0,
        )  # fmt: skip
    finally:
        stop(emu)
    assert res.exit_codes == {1: 0, 2: 0, 3: 0}
    assert res.summary["collisions"] == 0 and res.summary["steps"] == 30
    assert res.summary["launch"]["flavour"] == "ardupilot"
    for vid in (1, 2, 3):
        assert len((res.out / f"vehicle_{vid}.csv").read_text().splitlines()) == 31


@pytest.mark.slow
def test_fleet_sysids_that_differ_from_the_vehicle_ids(tmp_path):
    """Autopilots with sysids 7, 8, 9 fly vehicles 1, 2, 3 (the fleet file says so): the run
    directory reads each vehicle's positions from its own autopilot's sysid."""
    from tests.fleet_helpers import shifted_config
    from tools.launch import launch

    base = free_port_range(3)
    ids = {f"[[vehicles]]\nid = {i}\n": f"[[vehicles]]\nid = {i + 6}\n" for i in (1, 2, 3)}
    emu_cfg = shifted_config(tmp_path / "emu.toml", replace=ids)
    emu = start_emulator(emu_cfg, tmp_path / "emu.log", "--base-port", str(base))
    urls = [f"udpin:127.0.0.1:{base + i}" for i in range(3)]
    fleet = fleet_file(tmp_path / "f.toml", urls, sysids=[7, 8, 9])
    try:
        res = launch(
            THREE, tmp_path / "run", duration_s=4.0, team_port=free_port_range(3), fleet=fleet,
            ready_timeout_s=120.0,
        )  # fmt: skip
    finally:
        stop(emu)
    assert res.exit_codes == {1: 0, 2: 0, 3: 0}
    rows = {
        vid: np.loadtxt(res.out / f"vehicle_{vid}.csv", delimiter=",", skiprows=1, usecols=(2,))
        for vid in (1, 2, 3)
    }
    # each vehicle's east position is its own start's (-9.14, 0, 9.14 m), not another's
    for vid, east in ((1, -9.144), (2, 0.0), (3, 9.144)):
        assert np.all(np.isfinite(rows[vid])) and abs(rows[vid][0] - east) < 0.5, vid
