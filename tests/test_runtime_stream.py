"""The companion's setpoint stream, clock and take-off against our SITL, with real processes and
sockets on 127.0.0.1: one ``formation companion`` process, the SITL world in a thread of the test
(so that what the autopilot receives can be recorded), CPU load from busy-loop processes pinned
to every core, a solver made slow by the config, an autopilot clock 5 % slow or fast, and a
take-off ground above the team origin.

What is asserted is what the product guarantees: no gap between the setpoints the autopilot
receives beyond half the stack's timeout (PX4 COM_OF_LOSS_T 1 s -> 0.5 s), no failsafe, no
"bad state" step, the take-off target and the hold altitude in one frame.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_scenario
from mavlink_bridge.testing import free_port_range
from mavlink_bridge.tlog import read_tlog

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "launch_three.toml"

pytestmark = pytest.mark.sitl


def _busy_loops(n: int) -> list[subprocess.Popen]:
    """``n`` processes spinning, pinned to the cores in turn (the machine loaded)."""
    cpus = sorted(os.sched_getaffinity(0))
    procs = []
    for k in range(n):
        cpu = cpus[k % len(cpus)]
        code = f"import os; os.sched_setaffinity(0, {{{cpu}}})\nwhile True: pass"
        procs.append(subprocess.Popen([sys.executable, "-c", code]))
    return procs


class Flight:
    """One vehicle: SITL world (thread) + one companion process, the setpoints' arrival times."""

    def __init__(
        self,
        tmp: Path,
        *,
        config: Path = CONFIG,
        flavour: str = "px4",
        airborne: bool = True,
        sitl_rate: float = 1.0,
        home_alt_offset_m: float = 0.0,
        extra: list[str] | None = None,
        duration_s: float = 6.0,
    ) -> None:
        from sitl.world import World

        self.tmp = tmp
        self.scenario = load_scenario(config)
        stride = 1 if flavour == "px4" else 10
        base = free_port_range(1, stride)
        team = free_port_range(1)  # nobody listens: a team of one
        self.world = World(
            self.scenario,
            flavour,
            base_port=base,
            airborne=airborne,
            n_vehicles=1,
            tau_s=0.0,
            home_alt_offset_m=home_alt_offset_m,
        )
        self.ap = self.world.autopilot(1)
        self.arrivals: list[tuple[float, float, int]] = []  # (wall, autopilot time, mask)
        orig = self.ap._setpoint  # noqa: SLF001

        def record(m, orig=orig):
            self.arrivals.append((time.monotonic(), self.ap.now, int(m.type_mask)))
            orig(m)

        self.ap._setpoint = record  # noqa: SLF001 - instrument what the autopilot receives
        self.stop = threading.Event()
        # the autopilot's clock (and physics) at sitl_rate x real time, the companion at 1:
        # a lockstep simulator running slow or fast (PX4 SIH on a busy host ran 2-3 % slow)
        self.thread = threading.Thread(
            target=self.world.run, kwargs={"speedup": sitl_rate, "stop": self.stop}, daemon=True
        )
        self.thread.start()
        self.status_path = tmp / "status.json"
        self.tlog = tmp / "vehicle_1.tlog"
        cmd = [
            sys.executable, "-m", "tools.cli", "companion", str(config), "--vehicle", "1",
            "--flavour", flavour, "--autopilot", self.world.endpoints[0].pymavlink_url,
            "--peers", f"udpout:127.0.0.1:{team}", "--status", str(self.status_path),
            "--tlog", str(self.tlog), "--run-up", "1", "--duration", str(duration_s),
            "--log-level", "INFO",
        ] + (extra or [])  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )

    def join(self, timeout_s: float) -> tuple[int, str]:
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        return self.proc.returncode, out + err

    def status(self) -> dict:
        return json.loads(self.status_path.read_text())

    def gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Gaps between consecutive setpoints the autopilot received, from the first one to
        the stop: (autopilot seconds, wall seconds)."""
        a = np.array(self.arrivals)
        if a.shape[0] < 2:
            return np.zeros(0), np.zeros(0)
        return np.diff(a[:, 1]), np.diff(a[:, 0])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.stop.set()
        self.thread.join(5)
        self.world.close()


@pytest.fixture
def flight(tmp_path):
    made: list[Flight] = []

    def make(**kwargs) -> Flight:
        f = Flight(tmp_path / f"f{len(made)}", **kwargs)
        made.append(f)
        return f

    for k in range(4):
        (tmp_path / f"f{k}").mkdir()
    yield make
    for f in made:
        f.close()


def _report(name: str, gaps: np.ndarray, f: Flight | None = None) -> str:
    txt = f"{name}: {gaps.size} gaps, p99 {np.percentile(gaps, 99):.3f} s, max {gaps.max():.3f} s"
    if f is not None:  # what arrived around the longest gap: (autopilot time, mask)
        i = int(np.argmax(gaps))
        txt += f" around {[(round(t, 3), m) for _, t, m in f.arrivals[max(0, i - 3) : i + 4]]}"
    return txt


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("load", [0, 6])
def test_setpoint_stream_holds_with_the_machine_loaded(flight, load):
    busy = _busy_loops(load)
    try:
        f = flight(duration_s=8.0)
        code, out = f.join(120)
    finally:
        for p in busy:
            p.kill()
    assert code == 0, out
    g_ap, _ = f.gaps()
    print(_report(f"load {load}", g_ap))
    assert g_ap.size > 40
    assert g_ap.max() < 0.5, _report("autopilot", g_ap, f)  # half of PX4's COM_OF_LOSS_T
    assert f.ap.counters.failsafes == 0
    assert f.ap.mode == "hold"  # the companion's own stop, not a failsafe
    st = f.status()
    assert st["bad_state_steps"] == 0


_OBSTACLES = """
[[obstacles]]
name = "west"
min = [15.0, -48.0]
max = [25.0, -40.0]

[[obstacles]]
name = "east"
min = [15.0, -22.0]
max = [25.0, -16.0]

"""


def _slow_config(tmp: Path) -> Path:
    """launch_three with a solver slower than the period: two obstacles beside vehicle 1's way
    (binaries even for a team of one), horizon 60, limit 0.6 s: each solve takes 3-4 periods."""
    text = CONFIG.read_text()
    text = re.sub(r"(?m)^horizon = \d+", "horizon = 60", text)
    text = re.sub(r"(?m)^time_limit_s = [0-9.]+.*$", "time_limit_s = 0.6", text)
    text = text.replace("[team_frame]", _OBSTACLES + "[team_frame]")
    p = tmp / "slow.toml"
    p.write_text(text)
    return p


def test_setpoint_stream_holds_while_the_solver_is_slow(flight, tmp_path):
    f = flight(config=_slow_config(tmp_path), duration_s=6.0)
    code, out = f.join(180)
    assert code == 0, out
    st = f.status()
    g_ap, _ = f.gaps()
    print(_report("slow solver", g_ap), st["keepalive"], st["late_ms"])
    assert st["keepalive"]["sends"] > 0  # the loop alone would have left gaps
    assert g_ap.max() < 0.5, _report("autopilot", g_ap, f)
    assert f.ap.counters.failsafes == 0
    # what the keeper sent is a row of a plan in force, or a brake past its end
    masks = {m for _, _, m in f.arrivals}
    assert masks <= {3079, 3135, 3527}, masks


@pytest.mark.parametrize("rate", [0.95, 1.05])
@pytest.mark.parametrize("timesync", [True, False])
def test_autopilot_clock_5_percent_off_gives_no_bad_state(flight, rate, timesync):
    extra = [] if timesync else ["--timesync-hz", "0"]
    f = flight(sitl_rate=rate, duration_s=20.0, extra=extra)
    code, out = f.join(120)
    assert code == 0, out
    st = f.status()
    assert st["bad_state_steps"] == 0, st
    assert st["scheme"].get("bad_state", 0) == 0
    assert st["boot_clock"]["timesync"] is timesync
    assert st["boot_clock"]["rate"] == pytest.approx(1.0 / rate - 1.0, abs=0.01)
    # every step used a state at most a few periods old
    ages = [
        r.msg.data[38]
        for r in read_tlog(f.tlog, types=["DEBUG_FLOAT_ARRAY"])
        if r.msg.data[38] >= 0
    ]
    # the product's bound (max_state_age_s), and typically one lead (0.16 s) plus a sample
    assert len(ages) > 80 and max(ages) < 0.5 and np.median(ages) < 0.2, np.percentile(
        ages, [50, 100]
    )


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_takeoff_target_and_hold_altitude_in_the_team_frame(flight, flavour):
    """The ground under home is 0.9 m above the team origin: take off to the team-frame
    altitude (not 'home + h'), wait for it in that frame, fly at it."""
    off = 0.9
    f = flight(flavour=flavour, airborne=False, home_alt_offset_m=off, duration_s=3.0)
    code, out = f.join(150)
    assert code == 0, out
    h = -f.scenario.vehicles[0].position_m[2]  # team-frame altitude of the config
    team_alt = f.scenario.team_frame.alt_m
    cmds = [
        r.msg
        for r in read_tlog(f.tlog, types=["COMMAND_LONG"])
        if r.msg.get_srcSystem() == 1 and r.msg.command == 22
    ]
    assert cmds
    want = team_alt + h if flavour == "px4" else h - off  # PX4: AMSL, ArduPilot: above home
    assert cmds[0].param7 == pytest.approx(want, abs=0.01)
    # flown at the config's altitude in the team frame: the world's z is above home
    p, _ = f.world.state(1)
    assert abs((-p[2] + off) - h) < 0.3
    assert not math.isnan(p[2])
