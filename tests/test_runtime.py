"""Unit tests of companion/runtime.py without the SITL: clocks, the step record in real MAVLink
encoding, the Xi_v measurement tolerance, and StepCore fed through a tlog-backed link."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_scenario
from companion.runtime import (
    REASONS,
    STEP_NAME,
    ManualClock,
    ScaledClock,
    StepCore,
    decode_step_record,
    team_origin_of,
)
from mavlink_bridge.autopilot import make_adapter
from mavlink_bridge.connection import mavlink, open_connection
from mavlink_bridge.peers import encode_companion_heartbeat, encode_utm_global_position
from mavlink_bridge.tlog import TlogWriter, read_tlog

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "launch_three.toml"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(CONFIG)


def test_scaled_clock_runs_at_its_speedup_from_a_shared_reference():
    t = [100.0]
    slept = []

    def mono():
        return t[0]

    def sleep(dt):
        slept.append(dt)
        t[0] += dt

    a = ScaledClock(4.0, ref_mono=100.0, ref_utc=1.7e9, monotonic=mono, sleep=sleep)
    b = ScaledClock(4.0, ref_mono=100.0, ref_utc=1.7e9, monotonic=mono, sleep=sleep)
    t[0] = 102.5
    assert a.now() == pytest.approx(1.7e9 + 10.0)
    assert b.now() == a.now()  # same reference -> same team time in every process
    a.sleep_until(a.now() + 2.0)
    assert sum(slept) == pytest.approx(0.5)  # 2 clock seconds at 4x take 0.5 s
    assert a.wall_s(1.0) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        ScaledClock(0.0)
    with pytest.raises(ValueError):
        ScaledClock(math.inf)


def test_manual_clock_never_goes_back():
    c = ManualClock(5.0)
    c.sleep_until(7.0)
    c.sleep_until(6.0)
    assert c.now() == 7.0 and c.wall_s(3.0) == 0.0


def _adapter(scenario, link):
    return make_adapter("px4", link, team_origin_of(scenario), clock=lambda: 0.0)


def test_step_record_roundtrip_through_pymavlink(tmp_path, scenario):
    """A StepCore step recorded as DEBUG_FLOAT_ARRAY, written to a tlog, read back."""
    from companion.scheme import Mode, StepReason, StepResult

    w = TlogWriter(tmp_path / "r.tlog")
    enc = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    hb = enc.heartbeat_encode(18, 8, 0, 0, 4)
    hb.pack(enc)
    w.write_msg(hb)
    w.close()
    link = open_connection(str(tmp_path / "r.tlog"), source_system=2)
    core = StepCore(scenario, 1, _adapter(scenario, link))
    res = StepResult(
        t_s=3.4,
        u=np.array([0.25, -0.5]),
        mode=Mode.EMERGENCY,
        reason=StepReason.INFEASIBLE,
        neighbours=(3, 1),
        r_e_pos_m=np.array([4.0, 5.0]),
        plan=None,
        solve_time_s=0.0123,
        next_pos_m=np.array([1.0, 2.0]),
        stale_peers=(3,),
    )
    x = np.array([1.5, -2.5, 0.75, 0.0])
    msg = core.record(17, 1_700_000_000_123_456, res, x, 0.02, 3.5)
    with TlogWriter(tmp_path / "s.tlog") as w2:
        w2.write_msg(msg)
    (rec,) = list(read_tlog(tmp_path / "s.tlog", types=["DEBUG_FLOAT_ARRAY"]))
    assert rec.msg.name.rstrip("\x00") == STEP_NAME.decode()
    r = decode_step_record(rec.msg, 2)
    assert r.k == 17 and r.mode == 1 and r.reason == "infeasible"
    assert r.now_s == pytest.approx(1_700_000_000.123456, abs=1e-6)
    assert r.t_s == pytest.approx(3.4, rel=1e-6)
    np.testing.assert_allclose(r.u, [0.25, -0.5], rtol=1e-6)
    np.testing.assert_allclose(r.pos_m, [1.5, -2.5], rtol=1e-6)
    np.testing.assert_allclose(r.vel_m_s, [0.75, 0.0], atol=1e-7)
    np.testing.assert_allclose(r.r_e_m, [4.0, 5.0])
    assert r.neighbours == (3, 1) and r.stale == (3,)
    assert r.solve_ms == pytest.approx(12.3, rel=1e-5)
    assert set(REASONS) == set(StepReason)
    link.close()


def test_xi_v_tolerance_projects_only_slight_overshoots(tmp_path, scenario):
    with TlogWriter(tmp_path / "e.tlog"):
        pass
    link = open_connection(str(tmp_path / "e.tlog"), source_system=1)
    core = StepCore(scenario, 0, _adapter(scenario, link), xi_v_tolerance=0.02)
    H, h = core.design.xi_v.H, core.design.xi_v.h
    bound = float(np.min(h / np.abs(H[:, 0]).clip(1e-12)))  # north-axis Xi_v bound
    inside = np.array([0.99 * bound, 0.0])
    assert np.array_equal(core.scheme.project_velocity(inside), inside)
    slightly = np.array([1.01 * bound, 0.0])
    p = core.scheme.project_velocity(slightly)
    assert np.all(H @ p <= h + 1e-12) and p[0] == pytest.approx(bound, rel=1e-6)
    far = np.array([1.05 * bound, 0.0])
    assert np.array_equal(core.scheme.project_velocity(far), far)
    assert core.velocity_projections == 1
    off = StepCore(scenario, 0, _adapter(scenario, link), xi_v_tolerance=0.0)
    assert np.array_equal(off.scheme.project_velocity(slightly), slightly)
    link.close()


def test_companion_right_of_way_allows_for_the_peer_link_rounding(tmp_path, scenario):
    """Over MAVLink the peers' velocities come in 1 cm/s steps: the right-of-way rule of the
    companion's P_i(t) ignores closing speeds below 2 cm/s, also after a plan reset; the
    in-process sim, with exact states, keeps the rule as written."""
    from companion.scheme import VehicleScheme

    with TlogWriter(tmp_path / "e.tlog"):
        pass
    link = open_connection(str(tmp_path / "e.tlog"), source_system=1)
    core = StepCore(scenario, 0, _adapter(scenario, link))
    for _ in range(2):
        assert core.scheme.cache.params.right_of_way_min_closing_m_s == pytest.approx(0.02)
        core.reset_plan()
    assert VehicleScheme(scenario, 0).cache.params.right_of_way_min_closing_m_s == 0.0
    link.close()


def test_stepcore_from_a_tlog_sees_own_state_and_peers(tmp_path, scenario):
    """Autopilot and peer messages in a tlog -> team-frame own state and dead-reckoned peers."""
    team = team_origin_of(scenario)
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    peer = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    v1, v2 = scenario.vehicles[0], scenario.vehicles[1]
    # vehicle 1's autopilot origin sits at its take-off point (north 0, east v1.east)
    lat, lon, alt = team.to_geodetic(np.array([0.0, v1.position_m[1], 0.0]))
    t_utc = 1_800_000_000.0
    with TlogWriter(tmp_path / "in.tlog", wall_clock=lambda: t_utc) as w:
        for enc, m in (
            (ap, ap.heartbeat_encode(2, 12, 1 | 128, 6 << 16, 4)),
            (
                ap,
                ap.gps_global_origin_encode(
                    round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0
                ),
            ),
            (ap, ap.local_position_ned_encode(1000, 1.0, 2.0, -10.0, 0.5, 0.0, 0.0)),
            (
                peer,
                encode_utm_global_position(
                    peer,
                    time_utc_us=int((t_utc - 0.5) * 1e6),
                    sysid=2,
                    origin=team,
                    pos_ned_m=np.array([5.0, v2.position_m[1], -10.0]),
                    vel_ned_m_s=np.array([1.0, 0.0, 0.0]),
                    emergency=False,
                    next_pos_ned_m=np.array([5.2, v2.position_m[1], -10.0]),
                    period_s=0.2,
                ),
            ),  # fmt: skip
            (peer, encode_companion_heartbeat(peer, emergency=False)),
        ):
            m.pack(enc)
            w.write_msg(m)
    link = open_connection(str(tmp_path / "in.tlog"), source_system=1)
    clock = ManualClock(t_utc)
    core = StepCore(
        scenario,
        0,
        make_adapter("px4", link, team, clock=clock.now),
        max_state_age_s=0.5,
    )
    while (m := link.recv(None, 0.0)) is not None:
        core.feed(m, clock.now())
    pos, vel, age = core.own_state()
    np.testing.assert_allclose(pos, [1.0, v1.position_m[1] + 2.0, -10.0], atol=0.02)
    np.testing.assert_allclose(vel, [0.5, 0.0, 0.0])
    peers = core.peer_infos(t_utc)
    assert [p.id for p in peers] == [2]
    # dead-reckoned by its 0.5 s age at 1 m/s (UTM position resolution ~1 cm)
    np.testing.assert_allclose(peers[0].x[:2], [5.5, v2.position_m[1]], atol=0.02)
    assert not peers[0].stale and peers[0].age_s == pytest.approx(0.5, abs=1e-6)
    # one step: a real HiGHS solve from these states
    res, x, a = core.step(0, t_utc)
    assert np.all(np.isfinite(x)) and res.reason.value in ("feasible", "infeasible", "timeout")
    assert res.u.shape == (2,)
    # after the state ages past max_state_age_s the step is a BAD_STATE one (emergency)
    clock.t = t_utc + 1.0
    res2, x2, _ = core.step(1, t_utc + 1.0)
    assert np.all(np.isnan(x2)) and res2.reason.value == "bad_state"
    link.close()


def test_flight_path_imports_neither_cvxpy_nor_matplotlib():
    import subprocess

    code = (
        "import sys, tools.companion_cmd, companion.runtime;"
        "bad=[m for m in ('cvxpy','matplotlib','tqdm','hypothesis') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
