"""Reliability of the companion process (DESIGN section 7) with real processes and sockets on
127.0.0.1: the SITL world and the radio hub run in threads of the test process (so that faults
can be injected), every companion is its own ``formation companion`` OS process.

Faults: a peer that goes silent; 20 % loss and 100 ms latency on the team link; garbled, forged
and unsigned packets; the autopilot leaving OFFBOARD/GUIDED; the autopilot going silent and
coming back; SIGINT and SIGTERM mid-flight (tlog readable by mavlogdump to the last byte).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_scenario
from mavlink_bridge.connection import mavlink, open_connection
from mavlink_bridge.peers import encode_utm_global_position
from mavlink_bridge.signing import generate_key_file
from mavlink_bridge.testing import free_port_range
from mavlink_bridge.tlog import read_tlog
from tests.tlog_checks import link_latencies, peer_state_ages

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "configs" / "launch_three.toml")
SPEEDUP = 2.0

pytestmark = pytest.mark.sitl


def walk_tlog(path: Path) -> tuple[int, int]:
    """(records, bytes consumed) parsing the tlog layout independently of pymavlink:
    8-byte stamp + a MAVLink 1/2 frame whose length follows from its header."""
    data = path.read_bytes()
    i = n = 0
    while i + 8 < len(data):
        magic = data[i + 8]
        if magic == 0xFD:
            plen, incompat = data[i + 9], data[i + 10]
            size = 12 + plen + (13 if incompat & 1 else 0)
        elif magic == 0xFE:
            size = 8 + data[i + 9]
        else:
            break
        if i + 8 + size > len(data):
            break
        i += 8 + size
        n += 1
    return n, i


def _raised(target):
    """Run ``target`` in a thread at the companions' raised priority (nice -5) where permitted:
    the emulated autopilot and radio stand for hardware with processors of their own, so on a
    loaded test machine they must not fall behind the companions they serve."""

    def run(*args, **kwargs):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -5)
        except (OSError, AttributeError):
            pass
        return target(*args, **kwargs)

    return run


class Team:
    """SITL world + radio hub (threads) + companion processes."""

    def __init__(
        self,
        tmp: Path,
        ids: list[int],
        *,
        flavour: str = "px4",
        key: Path | None = None,
        duration_s: float | None = None,
        loss: float = 0.0,
        delay_s: float = 0.0,
        run_up_s: float = 2.0,
        startup_timeout_s: float | None = None,
    ) -> None:
        from sitl.world import World
        from tools.radio import RadioHub

        self.tmp = tmp
        self.scenario = load_scenario(CONFIG)
        self.ids = ids
        stride = 1 if flavour == "px4" else 10
        base = free_port_range(len(ids), stride)
        tbase = free_port_range(len(ids) + 1)
        self.world = World(
            self.scenario,
            flavour,
            base_port=base,
            airborne=True,
            n_vehicles=len(ids),
            tau_s=0.0,
        )
        self.hub = RadioHub(len(ids), tbase, loss=loss, delay_s=delay_s, speedup=SPEEDUP, seed=3)
        self.stop = threading.Event()
        self.threads = [
            threading.Thread(
                target=_raised(self.world.run),
                kwargs={"speedup": SPEEDUP, "stop": self.stop},
                daemon=True,
            ),
            threading.Thread(target=_raised(self.hub.run), daemon=True),
        ]
        for t in self.threads:
            t.start()
        self.ref = (time.monotonic(), time.time())
        self.procs: dict[int, subprocess.Popen] = {}
        self.start_file = tmp / "start.json"
        for k, vid in enumerate(ids):
            cmd = [
                sys.executable, "-m", "tools.cli", "companion", CONFIG, "--vehicle", str(vid),
                "--flavour", flavour, "--autopilot", self.world.endpoints[k].pymavlink_url,
                "--peers", f"udpout:127.0.0.1:{tbase + k}", "--speedup", str(SPEEDUP),
                "--clock-ref", f"{self.ref[0]!r}:{self.ref[1]!r}",
                "--start-file", str(self.start_file), "--status", str(self.status_path(vid)),
                "--tlog", str(self.tlog(vid)), "--run-up", str(run_up_s), "--log-level", "INFO",
            ]  # fmt: skip
            if duration_s is not None:
                cmd += ["--duration", str(duration_s)]
            if startup_timeout_s is not None:
                cmd += ["--startup-timeout", str(startup_timeout_s)]
            if key is not None:
                cmd += ["--key", str(key)]
            self.procs[vid] = subprocess.Popen(
                cmd,
                cwd=REPO,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )
        self.run_up_s = run_up_s
        self.tbase = tbase
        self.outputs: dict[int, tuple[str, str]] = {}

    def status_path(self, vid: int) -> Path:
        return self.tmp / f"status_{vid}.json"

    def tlog(self, vid: int) -> Path:
        return self.tmp / f"vehicle_{vid}.tlog"

    def status(self, vid: int) -> dict:
        try:
            return json.loads(self.status_path(vid).read_text())
        except (OSError, ValueError):
            return {}

    def now_team(self) -> float:
        return self.ref[1] + (time.monotonic() - self.ref[0]) * SPEEDUP

    def wait(self, pred, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not pred():
            for vid, p in self.procs.items():
                if p.poll() is not None and vid not in self.outputs:
                    self.outputs[vid] = p.communicate()
            if time.monotonic() > end:
                raise AssertionError(
                    f"timeout waiting for {what}: "
                    + str({v: self.status(v).get("phase") for v in self.ids})
                    + str(self.outputs)
                )
            time.sleep(0.05)

    def start(self, timeout_s: float = 40.0) -> float:
        self.wait(lambda: all(self.status(v).get("ready") for v in self.ids), timeout_s, "ready")
        t0 = self.now_team() + 0.5 + self.run_up_s
        self.start_file.write_text(json.dumps({"t0_s": t0}))
        self.wait(
            lambda: all(self.status(v).get("phase") == "flying" for v in self.ids),
            (self.run_up_s + 3) / SPEEDUP + 10,
            "flying",
        )
        return t0

    def steps(self, vid: int) -> int:
        return sum(1 for _ in read_tlog(self.tlog(vid), types=["DEBUG_FLOAT_ARRAY"]))

    def join(self, timeout_s: float) -> dict[int, int]:
        for vid, p in self.procs.items():
            try:
                out = p.communicate(timeout=timeout_s)
                self.outputs.setdefault(vid, out)
            except subprocess.TimeoutExpired:
                p.kill()
                self.outputs.setdefault(vid, p.communicate())
        return {vid: p.returncode for vid, p in self.procs.items()}

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5)
        self.stop.set()
        self.hub.stop()
        for t in self.threads:
            t.join(5)
        self.world.close()
        self.hub.close()


@pytest.fixture
def team_factory(tmp_path):
    teams: list[Team] = []

    def make(*args, **kwargs) -> Team:
        t = Team(tmp_path, *args, **kwargs)
        teams.append(t)
        return t

    yield make
    for t in teams:
        t.close()


def _setpoints(tlog: Path, vid: int) -> list:
    return [
        r
        for r in read_tlog(tlog, types=["SET_POSITION_TARGET_LOCAL_NED"])
        if r.msg.get_srcSystem() == vid
    ]


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_flight_brakes_and_leaves_a_whole_tlog(team_factory, sig):
    team = team_factory([1])
    team.start()
    time.sleep(1.5)  # fly a few periods (the status file is rewritten on phase changes only)
    assert team.steps(1) >= 3
    team.procs[1].send_signal(sig)
    codes = team.join(10)
    assert codes[1] == 0, team.outputs
    # whole records only, and pymavlink's own mavlogdump reads every one of them
    records, consumed = walk_tlog(team.tlog(1))
    assert consumed == team.tlog(1).stat().st_size
    dump = subprocess.run(
        ["mavlogdump.py", "--format", "json", str(team.tlog(1))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert dump.returncode == 0
    lines = [ln for ln in dump.stdout.splitlines() if ln.startswith("{")]
    assert len(lines) == records
    # the stop was commanded: velocity-zero setpoints (mask 3527) at the end, none after
    sps = _setpoints(team.tlog(1), 1)
    assert sps[-1].msg.type_mask == 3527
    assert any(r.msg.type_mask == 3079 for r in sps)  # PX4's default: velocity + feed-forward
    # and the emulated vehicle brakes to a stop under the stack's hold mode
    time.sleep(2.0)
    _, v = team.world.state(1)
    assert np.linalg.norm(v[:2]) < 0.3
    assert team.world.autopilot(1).mode in ("hold", "brake", "loiter")


@pytest.mark.parametrize(("flavour", "mode"), [("px4", (3, 0)), ("ardupilot", (5, 0))])
def test_leaving_control_mode_stops_commanding(team_factory, flavour, mode):
    team = team_factory([1], flavour=flavour)
    team.start()
    time.sleep(1.0)
    ep = team.world.endpoints[0]
    gcs = open_connection(ep.monitor_url, source_system=255, source_component=190)
    try:
        # a pilot/GCS switches the vehicle to POSCTL (PX4) / LOITER (Copter)
        for _ in range(3):
            gcs.mav.command_long_send(
                1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1 | 128, mode[0], mode[1], 0, 0, 0, 0
            )
            time.sleep(0.1)
        codes = team.join(15)
    finally:
        gcs.close()
    assert codes[1] == 4, team.outputs
    assert "left" in team.outputs[1][1] and (
        "OFFBOARD" in team.outputs[1][1] or "GUIDED" in team.outputs[1][1]
    )
    # no setpoint after the first autopilot heartbeat that showed the other mode
    recs = list(read_tlog(team.tlog(1), types=["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"]))
    ctrl = (6 << 16) if flavour == "px4" else 4
    hbs = [
        i
        for i, r in enumerate(recs)
        if r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcComponent() == 1
    ]
    i_ctrl = next(i for i in hbs if recs[i].msg.custom_mode == ctrl)
    i_left = next(i for i in hbs if i > i_ctrl and recs[i].msg.custom_mode != ctrl)
    assert any(r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for r in recs[i_ctrl:i_left])
    assert not any(r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for r in recs[i_left:])
    # the companion did not switch the mode back
    time.sleep(1.0)
    assert team.world.autopilot(1).mode not in ("offboard", "guided")


def test_autopilot_silent_then_back_holds_and_never_reuses_a_plan(team_factory):
    team = team_factory([1], flavour="ardupilot", duration_s=14.0)
    team.start()
    time.sleep(1.5)
    team.world.freeze(1, True)  # no heartbeat, no state, no command handling
    team.wait(lambda: team.status(1).get("phase") == "link_lost", 10, "link_lost")
    time.sleep(1.0)
    team.world.freeze(1, False)
    team.wait(lambda: team.status(1).get("phase") == "flying", 10, "flying again")
    codes = team.join(30)
    assert codes[1] == 0, team.outputs
    recs = list(read_tlog(team.tlog(1)))
    own = [r for r in recs if r.msg.get_srcSystem() == 1]
    hb_t = [
        r.timestamp_s
        for r in own
        if r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcComponent() == 1
    ]
    gaps = np.diff(hb_t)
    g = int(np.argmax(gaps))
    assert gaps[g] > 2.5
    t_lost, t_back = hb_t[g], hb_t[g + 1]
    sps = [r for r in own if r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    during = [r for r in sps if t_lost + 2.5 < r.timestamp_s < t_back]
    assert during and all(r.msg.type_mask == 3527 for r in during)  # braking, no plan
    # after the return, the first plan setpoint follows a state received after the return
    first_accel = next(r for r in sps if r.timestamp_s > t_back and r.msg.type_mask == 3135)
    lpn_after = [
        r
        for r in own
        if r.msg.get_type() == "LOCAL_POSITION_NED"
        and t_back <= r.timestamp_s < first_accel.timestamp_s
    ]
    assert lpn_after


def test_autopilot_that_never_comes_back_ends_the_run_at_its_duration(team_factory):
    """A dead autopilot mid-flight: the companion brakes while it waits and gives up when the
    flight's duration is over (exit AUTOPILOT_LOST, the reason in its status), not never."""
    from companion.runtime_options import ExitCode

    duration = 6.0
    team = team_factory([1], duration_s=duration)
    t0 = team.start()
    time.sleep(1.0)
    team.world.freeze(1, True)  # never back
    team.wait(lambda: team.status(1).get("phase") == "link_lost", 10, "link_lost")
    codes = team.join(40)
    assert codes[1] == ExitCode.AUTOPILOT_LOST, team.outputs
    reason = team.status(1).get("exit_reason", "")
    assert "link lost" in reason and f"{duration:g} s flight ended" in reason, reason
    assert team.now_team() >= t0 + duration  # it waited the flight out first


def test_autopilot_lost_before_the_flight_gives_up_after_the_startup_timeout(team_factory):
    """Silent during staging (no t0 yet): the companion brakes and waits --startup-timeout for
    the autopilot, then exits AUTOPILOT_LOST with the reason in its status."""
    from companion.runtime_options import ExitCode

    team = team_factory([1], startup_timeout_s=6.0)
    team.wait(lambda: team.status(1).get("ready"), 40, "ready")  # staging: no start file
    team.world.freeze(1, True)
    team.wait(lambda: team.status(1).get("phase") == "link_lost", 10, "link_lost")
    codes = team.join(40)
    assert codes[1] == ExitCode.AUTOPILOT_LOST, team.outputs
    reason = team.status(1).get("exit_reason", "")
    assert "before the flight" in reason and "waited 6 s" in reason, reason


def test_startup_timeout_must_be_positive_seconds():
    for bad in ("0", "-1", "nan", "soon"):
        r = subprocess.run(
            [sys.executable, "-m", "tools.cli", "companion", CONFIG, "--vehicle", "1",
             "--startup-timeout", bad],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 2 and "--startup-timeout" in r.stderr, (bad, r.stderr)
        assert "expected seconds > 0" in r.stderr


def _inject_datagrams(port: int, key_bad: bytes, origin, count: int = 20) -> dict[str, int]:
    """Garbled, truncated, unsigned and wrongly signed packets 'from vehicle 1' to the hub."""
    from pymavlink.dialects.v20 import all as dialect

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = {"garbled": 0, "truncated": 0, "unsigned": 0, "forged": 0}
    unsigned = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    forged = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    forged.signing.secret_key = key_bad
    forged.signing.sign_outgoing = True
    forged.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    forged.signing.link_id = 7
    try:
        for k in range(count):
            far = np.array([400.0 + k, 400.0, -10.0])  # a peer far away: visible if accepted
            msg = encode_utm_global_position(
                unsigned, time_utc_us=int(time.time() * 1e6), sysid=1, origin=origin,
                pos_ned_m=far, vel_ned_m_s=np.zeros(3), emergency=True, next_pos_ned_m=far,
                period_s=0.2,
            )  # fmt: skip
            good = msg.pack(unsigned)
            s.sendto(bytes(good), ("127.0.0.1", port))
            sent["unsigned"] += 1
            s.sendto(bytes(msg.pack(forged)), ("127.0.0.1", port))
            sent["forged"] += 1
            bad = bytearray(good)
            bad[14] ^= 0xFF  # payload byte: CRC no longer matches
            s.sendto(bytes(bad), ("127.0.0.1", port))
            sent["garbled"] += 1
            s.sendto(bytes(good[: len(good) // 2]), ("127.0.0.1", port))
            sent["truncated"] += 1
            s.sendto(os.urandom(40), ("127.0.0.1", port))
            time.sleep(0.05)
    finally:
        s.close()
    return sent


def test_garbled_forged_unsigned_packets_are_dropped_and_counted(team_factory, tmp_path):
    key = tmp_path / "team.key"
    generate_key_file(key)
    # long enough that the injection (1 s and more of the test process's time) falls inside the
    # flight on a loaded machine too (6 s at speed-up 2 were over before it on one)
    duration = 12.0
    team = team_factory([1, 2], key=key, duration_s=duration)
    team.start()
    from companion.runtime import team_origin_of

    sent = _inject_datagrams(team.tbase + 0, os.urandom(32), team_origin_of(team.scenario))
    codes = team.join(30)
    assert codes == {1: 0, 2: 0}, team.outputs
    st = team.status(2)
    tl = st["team_link"]
    assert tl["rx_rejected_signature"] >= sent["unsigned"] + sent["forged"]
    assert tl["rx_bad"] >= sent["garbled"]
    # the real, signed peer kept arriving and no forged state got in
    assert st["peers"].get("accepted", 0) > 20
    assert "jump" not in st["peers"]
    origin = team_origin_of(team.scenario)
    far = [
        r
        for r in read_tlog(team.tlog(2), types=["UTM_GLOBAL_POSITION"])
        if r.msg.get_srcSystem() == 1
        and origin.to_ned(r.msg.lat * 1e-7, r.msg.lon * 1e-7, r.msg.alt * 1e-3)[0] > 300.0
    ]
    assert not far  # the injected states (400 m north) never got past the link
    # the loop kept its period through it all
    assert team.steps(2) >= int(duration / 0.2) - 2


def _separations(team: Team, t0: float) -> float:
    from tools.launch import run_from_tlogs

    s = team.scenario
    import dataclasses

    sub = dataclasses.replace(s, vehicles=s.vehicles[: len(team.ids)])
    run = run_from_tlogs(sub, team.tmp, t0)
    from companion.team import separation_stats

    d, pairs = separation_stats(run.fine_pos_m, s.protection.collision_distance_m, 2)
    assert not pairs
    return d


def test_silent_peer_is_stale_and_nobody_collides(team_factory):
    team = team_factory([1, 2, 3], duration_s=7.0)
    t0 = team.start()
    time.sleep(1.5)
    team.hub._control(json.dumps({"silence": [1]}).encode())  # row 1 = vehicle 2 goes silent
    codes = team.join(40)
    assert all(c == 0 for c in codes.values()), team.outputs
    for vid in (1, 3):
        st = team.status(vid)
        assert st["stale_transitions"] >= 1
        stale_steps = [
            r
            for r in read_tlog(team.tlog(vid), types=["DEBUG_FLOAT_ARRAY"])
            if int(r.msg.data[28]) > 0 and 2 in [int(x) for x in r.msg.data[29:37] if x == x]
        ]
        assert stale_steps, f"vehicle {vid} never treated 2 as stale"
    assert _separations(team, t0) > team.scenario.protection.collision_distance_m


def test_lossy_late_radio(team_factory):
    team = team_factory([1, 2, 3], duration_s=7.0, loss=0.2, delay_s=0.1)
    t0 = team.start()
    codes = team.join(40)
    assert all(c == 0 for c in codes.values()), team.outputs
    # the radio holds every state 100 ms (team time): none is read sooner after it was sent
    lat = link_latencies({vid: team.tlog(vid) for vid in team.ids})
    assert lat.size > 100
    assert lat.min() > 0.09, np.percentile(lat, [0, 50])
    # so a step's wait for its peers' states (sent `lead_s` before its state time) ends before
    # they arrive: it plans from the previous step's, dead-reckoned, one period old or more
    # (a prompt radio gives under 10 ms, tests/test_launch_paper.py)
    for vid in team.ids:
        ages = peer_state_ages(team.tlog(vid), vid)
        assert np.median(ages) > 0.09, np.percentile(ages, [5, 50, 95])
    lost = team.hub.counts["lost"] / max(1, team.hub.counts["lost"] + team.hub.counts["tx"])
    assert 0.15 < lost < 0.25
    assert _separations(team, t0) > team.scenario.protection.collision_distance_m


def test_walk_tlog_counts_records(tmp_path):
    from mavlink_bridge.tlog import TlogWriter

    enc = mavlink.MAVLink(None, srcSystem=3, srcComponent=191)
    with TlogWriter(tmp_path / "x.tlog") as w:
        for _ in range(5):
            m = enc.heartbeat_encode(18, 8, 0, 0, 4)
            m.pack(enc)
            w.write_msg(m)
    assert walk_tlog(tmp_path / "x.tlog") == (5, (tmp_path / "x.tlog").stat().st_size)
    assert struct.calcsize(">Q") == 8


def test_nan_and_absurd_autopilot_state_is_ignored_and_counted(team_factory):
    team = team_factory([1], duration_s=6.0)
    team.start()
    ep = team.world.endpoints[0]
    fake = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # "the autopilot", forged
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in range(30):
            bad = (math.nan, 1e9)[k % 2]
            m = fake.local_position_ned_encode(10_000 + k, bad, 0.0, -10.0, 0.0, 0.0, 0.0)
            s.sendto(bytes(m.pack(fake)), ("127.0.0.1", ep.port))
            time.sleep(0.03)
    finally:
        s.close()
    codes = team.join(30)
    assert codes[1] == 0, team.outputs
    st = team.status(1)
    assert st["autopilot"]["state_invalid"] >= 25
    assert st["bad_state_steps"] == 0  # the real stream kept the state fresh
    assert team.steps(1) >= int(6.0 / 0.2) - 2


def test_check_mode_reports_without_arming(team_factory, tmp_path):
    from sitl.world import World

    scenario = load_scenario(CONFIG)
    base = free_port_range(1)
    world = World(scenario, "px4", base_port=base, n_vehicles=1)
    stop = threading.Event()
    th = threading.Thread(target=world.run, kwargs={"speedup": 1.0, "stop": stop}, daemon=True)
    th.start()
    try:
        r = subprocess.run(
            [sys.executable, "-m", "tools.cli", "companion", CONFIG, "--vehicle", "1", "--check",
             "--autopilot", world.endpoints[0].pymavlink_url],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        assert "ok   heartbeat sysid=1" in r.stdout and "check: OK" in r.stdout
        assert "LOCAL_POSITION_NED (frame LOCAL_NED) at" in r.stdout
        assert not world.autopilot(1).armed
        assert world.autopilot(1).counters.setpoints_ok == 0
    finally:
        stop.set()
        th.join(5)
        world.close()
    dead = free_port_range(1)
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "companion", CONFIG, "--vehicle", "1", "--check",
         "--check-timeout", "1", "--autopilot", f"udpin:127.0.0.1:{dead}"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 3 and "FAIL heartbeat" in r.stdout
