"""``formation replay TLOG [--speed X] [--to URL] | --rerun``: re-emit or re-run a companion tlog.

Re-emit (default): every record is sent, as recorded (signatures included), to ``--to``
(default ``udpout:127.0.0.1:14550``, where a ground station or ``mavproxy.py
--master=udp:127.0.0.1:14550`` listens) with its original timing divided by ``--speed``.

``--rerun``: the recorded inputs (autopilot state, peer messages) are read back through a
tlog-backed :class:`mavlink_bridge.connection.Link` and fed to the same
:class:`companion.runtime.StepCore` that flew; each step record's time and index drive a scheme
step, and the acceleration produced is compared with the setpoint that was sent. Prints the
maximum difference; exit 1 if it exceeds ``--tolerance`` on the comparable steps (a step whose
live solve stopped at the time limit is not comparable: a faster re-run finds a better point; nor
is the step after it, which starts from another warm start). Most steps agree to 1e-7 m/s^2;
where P_i(t) has several optimal vertices, a HiGHS model that solved other (time-limited)
steps before may return another one: up to 0.01 m/s^2 was seen, hence the default tolerance
0.02 m/s^2, with the logic state compared exactly.
The config defaults to ``scenario.toml`` next to the tlog, the vehicle to the tlog's step records.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["RerunResult", "rerun_tlog", "emit_tlog", "main"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RerunResult:
    """Outcome of :func:`rerun_tlog`.

    Attributes
    ----------
    steps : int
        Step records re-run.
    compared : int
        Steps compared (the live solve finished before its time limit).
    max_diff_m_s2 : float
        Largest |u_rerun - u_sent| (inf-norm over the plan's axes) over the compared steps.
    diffs_m_s2 : ndarray, shape (steps,)
        Per step (NaN where not compared).
    mode_mismatches : int
        Compared steps where the re-run logic state differs.
    """

    steps: int
    compared: int
    max_diff_m_s2: float
    diffs_m_s2: np.ndarray
    mode_mismatches: int


def _vehicle_of(tlog: str) -> int | None:
    from mavlink_bridge.tlog import read_tlog

    for rec in read_tlog(tlog, types=["DEBUG_FLOAT_ARRAY"]):
        return int(rec.msg.get_srcSystem())
    return None


def rerun_tlog(
    tlog: str,
    scenario,
    vehicle_id: int,
    *,
    flavour: str = "px4",
    time_limit_s: float | None = None,
) -> RerunResult:
    """Feed a companion tlog's inputs through :class:`StepCore` again (see module docstring).

    Parameters
    ----------
    tlog : str
    scenario : Scenario
        The scenario the companion flew (with the time limit it used, see ``time_limit_s``).
    vehicle_id : int
    flavour : {"px4", "ardupilot"}
    time_limit_s : float, optional
        The live solver time limit (launch scales it by 1/speedup); steps whose recorded solve
        took at least 90 % of it are not compared.
    """
    import dataclasses

    from companion.runtime import (
        STEP_NAME,
        ManualClock,
        StepCore,
        decode_step_record,
        quantize_time,
        team_origin_of,
    )
    from mavlink_bridge.autopilot import MASK_ACCEL, MASK_VEL_ACCEL, make_adapter
    from mavlink_bridge.connection import open_connection
    from mavlink_bridge.peers import COMPANION_COMPID

    limit = scenario.rhc.time_limit_s if time_limit_s is None else time_limit_s
    # re-run without a binding limit: the comparable steps finished well inside it live
    rhc = dataclasses.replace(scenario.rhc, time_limit_s=max(scenario.rhc.time_limit_s, 1.0))
    scen = dataclasses.replace(scenario, rhc=rhc)
    ids = [v.id for v in scen.vehicles]
    index = ids.index(vehicle_id)
    link = open_connection(tlog, source_system=vehicle_id)
    clock = ManualClock()
    ap = make_adapter(flavour, link, team_origin_of(scen), clock=clock.now)
    core = StepCore(scen, index, ap)
    n = core.n
    sent: np.ndarray | None = None
    diffs: list[float] = []
    compared = 0
    mism = 0
    prev_ok = True
    try:
        while True:
            m = link.recv(None, 0.0)
            if m is None:
                if link.eof:
                    break
                continue
            clock.t = quantize_time(float(getattr(m, "_timestamp", clock.t)))
            ours = m.get_srcSystem() == vehicle_id and m.get_srcComponent() == COMPANION_COMPID
            if not ours:
                core.feed(m, clock.t)
                continue
            typ = m.get_type()
            if typ == "SET_POSITION_TARGET_LOCAL_NED":
                # the plan's u: acceleration only, or the feed-forward of velocity + acceleration
                planned = m.type_mask in (MASK_ACCEL, MASK_VEL_ACCEL)
                sent = np.array([m.afx, m.afy, m.afz])[:n] if planned else None
            elif typ == "STATUSTEXT" and "plan reset" in str(m.text):
                core.reset_plan()
            elif typ == "STATUSTEXT" and str(m.text).startswith("warmup "):
                core.warm_up(int(str(m.text).split()[1]) * 1e-6)  # the live warm-up solve
            elif typ == "DEBUG_FLOAT_ARRAY":
                name = m.name if isinstance(m.name, str) else m.name.decode()
                if name.rstrip("\x00") != STEP_NAME.decode():
                    continue
                rec = decode_step_record(m, n)
                clock.t = rec.now_s
                res, _, _ = core.step(rec.k, rec.now_s)
                # the own-state prediction uses the acceleration that was commanded (an input
                # recorded in the tlog), not the re-run's: one non-comparable step must not
                # leak into the next steps' states
                if np.all(np.isfinite(rec.u)):
                    core.set_last_command(rec.u)
                live_ok = rec.reason != "timeout" and rec.solve_ms < 900 * limit
                # a step right after a time-limited one starts from another warm start, and
                # the MIP gap (mip_rel_gap) lets HiGHS stop at another near-optimal point
                ok = sent is not None and live_ok and prev_ok
                prev_ok = live_ok
                if ok:
                    d = float(np.max(np.abs(res.u - sent)))
                    diffs.append(d)
                    compared += 1
                    mism += int(int(res.mode) != rec.mode)
                else:
                    diffs.append(math.nan)
                sent = None
    finally:
        link.close()
    arr = np.array(diffs)
    finite = arr[np.isfinite(arr)]
    return RerunResult(
        steps=len(diffs),
        compared=compared,
        max_diff_m_s2=float(finite.max()) if finite.size else 0.0,
        diffs_m_s2=arr,
        mode_mismatches=mism,
    )


def emit_tlog(tlog: str, url: str, speed: float = 1.0, types: list[str] | None = None) -> int:
    """Send every record of ``tlog`` to ``url`` with its recorded timing / ``speed``.

    Returns the number of frames sent.
    """
    from mavlink_bridge.connection import mavutil
    from mavlink_bridge.tlog import read_tlog

    out = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    sent = 0
    t_first = None
    w0 = time.monotonic()
    try:
        for rec in read_tlog(tlog, types=types):
            if t_first is None:
                t_first = rec.timestamp_s
            due = w0 + (rec.timestamp_s - t_first) / speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            out.write(bytes(rec.msg.get_msgbuf()))
            sent += 1
    finally:
        out.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="formation replay", description=__doc__.split("\n\n")[0])
    p.add_argument("tlog")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor")
    p.add_argument("--to", default="udpout:127.0.0.1:14550", help="pymavlink URL to send to")
    p.add_argument("--types", default=None, help="comma-separated message names to re-emit")
    p.add_argument("--rerun", action="store_true", help="re-run the scheme on the inputs")
    p.add_argument("--config", default=None, help="scenario (default: scenario.toml beside)")
    p.add_argument("--vehicle", type=int, default=None)
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default=None)
    p.add_argument("--speedup", type=float, default=None, help="the live run's clock speed-up")
    p.add_argument("--tolerance", type=float, default=0.02, help="max |du| [m/s^2]")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    tlog = Path(a.tlog)
    if not tlog.is_file():
        print(f"formation replay: {tlog}: no such file", file=sys.stderr)
        return 2
    if not a.rerun:
        if not a.speed > 0:
            print("formation replay: --speed must be > 0", file=sys.stderr)
            return 2
        types = a.types.split(",") if a.types else None
        n = emit_tlog(str(tlog), a.to, a.speed, types)
        print(f"replay: sent {n} frames to {a.to}")
        return 0
    from companion.config import ConfigError, load_scenario

    cfg = a.config or str(tlog.parent / "scenario.toml")
    try:
        scenario = load_scenario(cfg)
    except ConfigError as e:
        print(f"formation replay: {e}", file=sys.stderr)
        return 2
    summary = {}
    if (tlog.parent / "summary.json").is_file():
        summary = json.loads((tlog.parent / "summary.json").read_text()).get("launch", {})
    vid = a.vehicle if a.vehicle is not None else _vehicle_of(str(tlog))
    if vid is None:
        print(f"formation replay: {tlog} has no step records", file=sys.stderr)
        return 2
    speedup = a.speedup or float(summary.get("speedup", 1.0))
    flavour = a.flavour or summary.get("flavour", "px4")
    res = rerun_tlog(
        str(tlog),
        scenario,
        vid,
        flavour=flavour,
        time_limit_s=scenario.rhc.time_limit_s / speedup,
    )
    print(
        f"rerun vehicle {vid}: {res.steps} steps, {res.compared} compared, max |du| "
        f"{res.max_diff_m_s2:.3g} m/s^2 (tolerance {a.tolerance:g}), "
        f"mode mismatches {res.mode_mismatches}"
    )
    return 0 if res.max_diff_m_s2 <= a.tolerance and res.mode_mismatches == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
