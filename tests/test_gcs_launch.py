"""``formation launch --gcs`` with our emulator: MAVProxy as the ground station on
127.0.0.1 detects every vehicle of the team, and the positions in its own tlog agree with the
run directory. (tests/test_fleet_launch.py does the same with a pymavlink ground station on a
``--fleet`` launch.)"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from mavlink_bridge.testing import free_port_range, free_udp_port
from mavlink_bridge.tlog import read_tlog
from tests.fleet_helpers import THREE, gcs_position_errors

pytestmark = pytest.mark.sitl


def test_mavproxy_shows_the_whole_team_at_the_run_dirs_positions(tmp_path):
    from tools.launch import launch

    port = free_udp_port()
    mp = subprocess.Popen(
        ["mavproxy.py", f"--master=udp:127.0.0.1:{port}", "--daemon", "--default-modules=",
         f"--logfile={tmp_path / 'gcs.tlog'}"],
        cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        time.sleep(1.0)  # MAVProxy binds its port; what arrives before is simply not shown
        res = launch(
            THREE,
            tmp_path / "run",
            speedup=2.0,
            duration_s=6.0,
            base_port=free_port_range(3),
            team_port=free_port_range(3),
            run_up_s=2.0,
            gcs=f"udpout:127.0.0.1:{port}",
        )
    finally:
        mp.terminate()
        try:
            text = mp.communicate(timeout=10)[0]
        except subprocess.TimeoutExpired:
            mp.kill()
            text = mp.communicate()[0]
    assert res.exit_codes == {1: 0, 2: 0, 3: 0}
    assert res.summary["launch"]["gcs"] == f"udpout:127.0.0.1:{port}"
    for vid in (1, 2, 3):
        assert f"Detected vehicle {vid}:1" in text, text[-2000:]
    recs = list(read_tlog(tmp_path / "gcs.tlog"))
    # only the autopilots' streams (compid 1) come from the team; 255 is MAVProxy itself
    assert {r.msg.get_srcComponent() for r in recs if r.msg.get_srcSystem() != 255} == {1}
    gpi = [r.msg for r in recs if r.msg.get_type() == "GLOBAL_POSITION_INT"]
    for vid in (1, 2, 3):
        errs, n_recorded = gcs_position_errors(res.out, vid, gpi)
        assert len(errs) > 20, vid
        assert np.max(errs) < 0.15, (vid, np.max(errs))
