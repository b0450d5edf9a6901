"""Real clients against the SITL emulator, each as its own process on 127.0.0.1.

- MAVSDK-Python 4.x flies the PX4 flavour: telemetry, health, arm, take-off, offboard with
  acceleration setpoints; the trajectory is checked against model (1) with the inner-loop lag.
- MAVProxy switches the ArduPilot flavour to GUIDED, arms and takes off, checked from the
  emulator's side through a second MAVLink link.
- pymavlink records a tlog of the stream and mavlogdump.py reads it.
- ``formation sitl`` stops cleanly on SIGINT.
"""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from companion.model import double_integrator_with_lag  # noqa: E402
from mavlink_bridge.testing import free_port_range  # noqa: E402
from sitl.world import DEFAULT_TAU_S  # noqa: E402

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[1]
CLIENTS = Path(__file__).resolve().parent / "sitl_clients"
LINE = re.compile(r"vehicle sysid=(\d+) .* port=(\d+) local_port=(\d+)")


class Emulator:
    """``python -m sitl ...`` as a child process; parses its endpoint lines."""

    def __init__(self, *args: str, cmd: list[str] | None = None):
        cmd = cmd or [sys.executable, "-m", "sitl"]
        self.proc = subprocess.Popen(
            [*cmd, *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.endpoints: dict[int, tuple[int, int]] = {}
        self.lines: list[str] = []
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line.rstrip())
            m = LINE.search(line)
            if m:
                self.endpoints[int(m.group(1))] = (int(m.group(2)), int(m.group(3)))
            if line.startswith("sitl: ready"):
                return
        self.stop()
        raise RuntimeError(f"emulator did not start: {self.lines} {self.proc.stderr.read()}")

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


class Monitor(threading.Thread):
    """A second pymavlink link on the emulator's own socket: records what the vehicle sends."""

    def __init__(self, local_port: int, types: tuple[str, ...]):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{local_port}", source_system=250, source_component=191
        )
        self.types = types
        self.records: list = []
        self.stop_flag = threading.Event()
        self.conn.mav.heartbeat_send(18, 8, 0, 0, 4)  # introduce ourselves

    def request(self, msgid: int, hz: float) -> None:
        self.conn.mav.command_long_send(1, 1, 511, 0, msgid, 1e6 / hz, 0, 0, 0, 0, 0)

    def run(self) -> None:
        last_hb = 0.0
        while not self.stop_flag.is_set():
            if time.monotonic() - last_hb > 1.0:
                self.conn.mav.heartbeat_send(18, 8, 0, 0, 4)
                last_hb = time.monotonic()
            m = self.conn.recv_match(type=list(self.types), blocking=True, timeout=0.1)
            if m is not None:
                self.records.append(m)

    def close(self) -> None:
        self.stop_flag.set()
        self.join(2)
        self.conn.close()


def test_mavsdk_flies_px4_flavour_offboard_acceleration_and_matches_the_lagged_model(tmp_path):
    base = free_port_range(1)
    # the legacy lag plant, which the physics check below models
    emu = Emulator(
        "--flavour", "px4", "--vehicles", "1", "--base-port", str(base), "--tau", str(DEFAULT_TAU_S)
    )
    mon = None
    try:
        port, local = emu.endpoints[1]
        assert port == base
        mon = Monitor(local, ("LOCAL_POSITION_NED", "POSITION_TARGET_LOCAL_NED", "HEARTBEAT"))
        mon.start()
        time.sleep(0.3)
        mon.request(85, 100.0)  # echo every physics tick
        mon.request(32, 100.0)
        out = tmp_path / "mavsdk.json"
        client = subprocess.run(
            [
                sys.executable,
                str(CLIENTS / "mavsdk_offboard.py"),
                f"udpin://127.0.0.1:{port}",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=90,
        )
        res = json.loads(out.read_text())
        assert res.get("ok"), (res, client.stderr[-2000:])
    finally:
        if mon is not None:
            mon.close()
        assert emu.stop() == 0
    # MAVSDK saw the vehicle as a real PX4: health, armed, in the air, OFFBOARD kept by its watchdog
    assert res["health"] == {"global": True, "home": True, "armable": True, "local": True}, res
    assert res["position"][0] == pytest.approx(47.397742, abs=1e-5)
    assert res["in_air"] and res["offboard_active"] and res["offboard_active_end"]
    assert res["flight_mode"] == "OFFBOARD" and res["flight_mode_after_stop"] == "HOLD", res
    assert res["after_takeoff_down_m"] == pytest.approx(-3.0, abs=0.15)

    # 1) the emulator's physics equals model (1) with the lag, driven by the commands it echoed
    echo = {m.time_boot_ms: m for m in mon.records if m.get_type() == "POSITION_TARGET_LOCAL_NED"}
    lpos = [m for m in mon.records if m.get_type() == "LOCAL_POSITION_NED"]
    acc_echo = sorted((t, m.afx) for t, m in echo.items() if m.type_mask == 3135)
    t_first = next(t for t, a in acc_echo if a != 0.0)
    before = [m for m in lpos if m.time_boot_ms <= t_first - 10]
    start = before[-1]
    t0 = start.time_boot_ms
    t_end = lpos[-1].time_boot_ms
    model = double_integrator_with_lag(0.01, DEFAULT_TAU_S, n_axes=1)
    x = np.array([start.x, start.vx, 0.0])  # the command was 0 for >= 1 s: no accel left
    u = 0.0
    predicted = {t0: x[0]}
    for t in range(t0 + 10, t_end + 1, 10):
        if t in echo:
            u = echo[t].afx if echo[t].type_mask == 3135 else u
        x = model.step(x, np.array([u]))
        predicted[t] = x[0]
    errs = [abs(predicted[m.time_boot_ms] - m.x) for m in lpos if m.time_boot_ms in predicted]
    assert len(errs) > 400
    missing = [t for t in predicted if t not in echo]
    # [m] float32 telemetry and the 10 ms tick are all that differ
    assert max(errs) < 0.005, (max(errs), len(missing))

    # 2) the echoed commands are MAVSDK's sequence: +1 then -1 m/s^2, about 2 s each (wall time)
    runs = []
    for _, a in acc_echo:
        if not runs or runs[-1][0] != a:
            runs.append([a, 0])
        runs[-1][1] += 1
    seq = [(a, n * 0.01) for a, n in runs if a != 0.0]
    assert [a for a, _ in seq] == [1.0, -1.0]
    for _, d in seq:
        assert d == pytest.approx(2.0, abs=0.15)

    # 3) MAVSDK's own position readings agree with the model's rollout of the nominal sequence
    steps = np.concatenate([np.full(200, 1.0), np.full(200, -1.0), np.full(100, 0.0)])
    xs = double_integrator_with_lag(0.01, DEFAULT_TAU_S, n_axes=1).rollout(
        np.zeros(3), steps[:, None]
    )
    moved = res["end_ned"][0] - res["start_ned"][0]
    assert moved == pytest.approx(xs[-1, 0], abs=0.3)  # wall-clock timing of the client: +-50 ms


def test_mavproxy_switches_ardupilot_flavour_to_guided_arms_and_takes_off(tmp_path):
    base = free_port_range(1, 10)
    emu = Emulator("--flavour", "ardupilot", "--vehicles", "1", "--base-port", str(base))
    mon = mp = None
    text = ""
    guided_armed = climbed = False
    try:
        port, local = emu.endpoints[1]
        mon = Monitor(local, ("HEARTBEAT", "GLOBAL_POSITION_INT"))
        mon.start()
        mp = subprocess.Popen(
            [
                "mavproxy.py",
                f"--master=udp:127.0.0.1:{port}",
                "--daemon",
                "--no-state",
                "--cmd=repeat add 1 mode guided; repeat add 2 arm throttle; repeat add 3 takeoff 4",
            ],
            cwd=tmp_path,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (guided_armed and climbed):
            time.sleep(0.25)
            for m in list(mon.records):
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    if m.custom_mode == 4 and m.base_mode & 128 and m.autopilot == 3:
                        guided_armed = True
                elif m.get_type() == "GLOBAL_POSITION_INT" and m.relative_alt > 3000:
                    climbed = True
    finally:
        if mp is not None:
            mp.terminate()
            try:
                text = mp.communicate(timeout=10)[0]
            except subprocess.TimeoutExpired:
                mp.kill()
                text = mp.communicate()[0]
        if mon is not None:
            mon.close()
        assert emu.stop() == 0
    assert guided_armed, f"emulator never reported GUIDED + armed; MAVProxy said: {text[-3000:]}"
    assert climbed, f"MAVProxy's takeoff did not climb: {text[-3000:]}"
    assert "Detected vehicle 1:1" in text
    assert "COMPONENT_ARM_DISARM: ACCEPTED" in text


def test_pymavlink_tlog_of_the_stream_reads_back_with_mavlogdump(tmp_path):
    base = free_port_range(2)
    emu = Emulator("--vehicles", "2", "--base-port", str(base), cmd=["formation", "sitl"])
    tlog = tmp_path / "sitl.tlog"
    try:
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base + 1}")
        end = time.monotonic() + 2.5
        with open(tlog, "wb") as f:  # tlog record: >Q microseconds + the raw frame (NOTES 6)
            while time.monotonic() < end:
                m = conn.recv_match(blocking=True, timeout=0.2)
                if m is not None:
                    f.write(struct.pack(">Q", int(time.time() * 1e6) & ~3) + m.get_msgbuf())
        conn.close()
    finally:
        rc = emu.stop(signal.SIGINT)
    assert rc == 0 and "sitl: stopped" in emu.proc.stdout.read()
    types = (
        "HEARTBEAT,LOCAL_POSITION_NED,GLOBAL_POSITION_INT,ATTITUDE,SYS_STATUS,EXTENDED_SYS_STATE"
    )
    dump = subprocess.run(
        ["mavlogdump.py", "--types", types, "--format", "json", "--show-source", str(tlog)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert dump.returncode == 0, dump.stderr
    counts: dict[str, int] = {}
    for line in dump.stdout.splitlines():
        if not line.startswith("{"):
            continue
        rec = json.loads(line)
        t = rec["meta"]["type"]
        counts[t] = counts.get(t, 0) + 1
        assert rec["meta"]["srcSystem"] == 2 and rec["meta"]["srcComponent"] == 1
    assert set(counts) == set(types.split(","))
    assert counts["ATTITUDE"] > 5 * counts["HEARTBEAT"]  # 100 Hz vs 1 Hz
