"""Pre-flight checks against autopilots whose positions are wrong for the config (our emulator,
started on its own with other homes): ``formation launch --fleet`` refuses before anything is
armed, naming the vehicle, the distance and the limit; ``formation companion --check`` fails
(exit 3) on a team position 6,300 km away and on an origin 456 m underground."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mavlink_bridge.testing import free_port_range
from tests.fleet_helpers import THREE, fleet_file, shifted_config, start_emulator, stop
from tools import launch_cmd

pytestmark = pytest.mark.sitl

# vehicle 2 of launch_three starts at [0, 0] ft; 164 ft = 49.99 m north of it
V2_NORTH = {"id = 2\nposition = [0.0, 0.0]": "id = 2\nposition = [164.0, 0.0]"}
# SIH's default ground altitude (32.34 m) under a team frame at 488 m: 455.66 m underground
LOW = {"alt_m = 488.0": "alt_m = 32.34"}
# the team frame's latitude 56.66 deg south: 6,300 km
FAR = {"lat_deg = 47.397742": "lat_deg = -9.26"}


@pytest.fixture
def emulator(tmp_path):
    procs = []

    def start(replace: dict[str, str]) -> int:
        base = free_port_range(3)
        cfg = shifted_config(tmp_path / f"emu_{len(procs)}.toml", replace=replace)
        status = tmp_path / f"emu_{len(procs)}.json"
        procs.append(
            start_emulator(
                cfg, tmp_path / "emu.log", "--base-port", str(base), "--status", str(status)
            )
        )
        return base

    yield start
    for p in procs:
        stop(p)


def test_launch_refuses_a_fleet_whose_vehicle_stands_far_from_its_start(emulator, tmp_path, capsys):
    base = emulator(V2_NORTH)
    fleet = fleet_file(tmp_path / "f.toml", [f"udpin:127.0.0.1:{base + i}" for i in range(3)])
    out = tmp_path / "run"
    rc = launch_cmd.main(
        [str(THREE), "--fleet", str(fleet), "--out", str(out), "--team-port",
         str(free_port_range(3)), "--duration", "5"]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1
    assert "pre-flight refused the launch (nothing armed)" in err
    assert "vehicle 2 is 49.99 m from its configured start" in err
    assert "more than the limit 2.30 m (the protection-zone half-width)" in err
    assert "vehicle 1 is" not in err and "vehicle 3 is" not in err  # only the one off
    pre = json.loads((out / "preflight.json").read_text())
    assert [pre[v]["ok"] for v in ("1", "2", "3")] == [True, False, True]
    assert pre["2"]["offset_m"] == pytest.approx(49.99, abs=0.01)
    # nothing started, nothing armed, no setpoint ever reached an autopilot
    assert not list(out.glob("companion_*.log")) and not (out / "radio.log").exists()
    emu = json.loads((tmp_path / "emu_0.json").read_text())
    assert not any(v["armed"] for v in emu["vehicles"])
    sp = ("setpoints_ok", "setpoints_rejected", "setpoints_ignored")
    assert all(sum(v["counters"][k] for k in sp) == 0 for v in emu["vehicles"])


def test_launch_refuses_a_wrong_sysid_and_a_wrong_flavour(emulator, tmp_path, capsys):
    base = emulator({})
    urls = [f"udpin:127.0.0.1:{base + i}" for i in range(3)]
    fleet = fleet_file(tmp_path / "f.toml", urls, sysids=[1, 2, 7])
    args = [str(THREE), "--out", str(tmp_path / "run"), "--preflight-timeout", "10"]
    assert launch_cmd.main([*args, "--fleet", str(fleet)]) == 1
    err = capsys.readouterr().err
    assert "vehicle 3: the autopilot at " + urls[2] + " has sysid 3" in err
    assert "vehicles[2].sysid expects 7" in err
    fleet = fleet_file(tmp_path / "g.toml", urls, flavour="ardupilot")
    assert launch_cmd.main([*args, "--fleet", str(fleet)]) == 1
    err = capsys.readouterr().err
    assert "vehicles[0].flavour is 'ardupilot', but the autopilot at" in err
    assert "reports MAV_AUTOPILOT 12 (PX4)" in err


def test_launch_fleet_arguments_the_emulator_would_take_are_refused(tmp_path, capsys):
    fleet = THREE.parent / "fleets" / "px4_sitl_three.toml"
    assert fleet.exists()
    for extra in (["--speedup", "2"], ["--airborne"], ["--flavour", "px4"], ["--base-port", "1"]):
        rc = launch_cmd.main([str(THREE), "--fleet", str(fleet), "--out", str(tmp_path), *extra])
        assert rc == 2
        assert f"{extra[0]} set the emulator, which --fleet does not start" in (
            capsys.readouterr().err
        )
    bad = fleet_file(tmp_path / "bad.toml", ["udpin:127.0.0.1:1", "udpin:127.0.0.1:2"])
    assert launch_cmd.main([str(THREE), "--fleet", str(bad), "--out", str(tmp_path)]) == 2
    assert "bad.toml: vehicles: expected an autopilot for every vehicle" in capsys.readouterr().err
    rc = launch_cmd.main([str(THREE), "--gcs", "udpin:127.0.0.1:14550", "--out", str(tmp_path)])
    assert rc == 2 and "--gcs: ground-station URL" in capsys.readouterr().err


def _check(base: int, vehicle: int = 2) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", "companion", str(THREE), "--vehicle", str(vehicle),
         "--autopilot", f"udpin:127.0.0.1:{base + vehicle - 1}", "--check"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_check_fails_on_a_team_position_6300_km_away(emulator):
    r = _check(emulator(FAR))
    assert r.returncode == 3, r.stdout + r.stderr
    assert "FAIL vehicle 2 is 6299.6 km from its configured start" in r.stdout
    assert "limit 2.30 m (the protection-zone half-width)" in r.stdout
    assert r.stdout.rstrip().endswith("check: FAILED")


def test_check_fails_on_an_origin_456_m_underground(emulator):
    r = _check(emulator(LOW))
    assert r.returncode == 3, r.stdout + r.stderr
    assert "FAIL vehicle 2 on the ground reads team-frame altitude -455.66 m" in r.stdout
    assert "(455.7 m underground), more than +-5.00 m" in r.stdout


def test_check_passes_at_the_configured_start(emulator):
    r = _check(emulator({}), vehicle=3)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ok   vehicle 3 is 0.00 m from its configured start" in r.stdout
    assert "check: OK" in r.stdout
