"""``formation launch`` library: SITL + radio hub + one companion process per vehicle.

:func:`launch` starts the SITL world (``formation sitl``; with ``fleet``, no emulator: the
companions fly the fleet file's autopilots, after the pre-flight check of
:mod:`tools.fleet_preflight` passed for every one of them), the team-link radio
(:mod:`tools.radio`) and one ``formation companion`` per vehicle, all on 127.0.0.1, waits until
every companion is ready (in OFFBOARD/GUIDED at its run-up hold point), writes the common start
time t0 (``DIR/start.json``), waits for the flight, stops everything (no orphans: children die
with the launcher through PR_SET_PDEATHSIG, and are terminated on every exit path), and turns
the tlogs into a run directory (:func:`run_from_tlogs`, :func:`write_launch_dir`):

    DIR/vehicle_<id>.tlog   everything each companion sent and received + its step records
    DIR/vehicle_<id>.csv    one row per control step, like ``formation sim``
    DIR/summary.json        the keys of ``formation sim`` (companion.team.summarize), computed
                            from the tlogs: positions from the autopilots' LOCAL_POSITION_NED
                            converted to the team frame through their GPS_GLOBAL_ORIGIN
    DIR/scenario.toml, DIR/design.json, DIR/status_<id>.json, DIR/*.log
    DIR/preflight.json      (``fleet`` only) what the pre-flight check found per vehicle

With ``gcs`` every companion forwards its autopilot's stream to that ground-station address
(mavlink_bridge/forward.py), so QGroundControl or MAVProxy there shows the whole team.
"""

from __future__ import annotations

import ctypes
import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.config import Scenario, load_scenario

log = logging.getLogger(__name__)

__all__ = [
    "LaunchError",
    "LaunchResult",
    "PreflightRefused",
    "launch",
    "run_from_tlogs",
    "write_launch_dir",
]

FINE_DT_S = 0.02  # separation check grid [s]


class LaunchError(RuntimeError):
    """A launch that could not start or finish (the message names the vehicle)."""


class PreflightRefused(LaunchError):
    """The fleet's pre-flight check failed: nothing was armed (the message names the vehicles,
    the distances and the limits)."""


@dataclass
class LaunchResult:
    out: Path
    summary: dict
    exit_codes: dict[int, int]
    statuses: dict[int, dict] = field(default_factory=dict)


def _pdeathsig() -> None:  # runs in the child before exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _spawn(cmd: list[str], log_path: Path) -> subprocess.Popen:
    fh = open(log_path, "w")  # noqa: SIM115 - owned by the child
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        cmd, stdout=fh, stderr=subprocess.STDOUT, preexec_fn=_pdeathsig, env=env
    )


def _wait_line(p: subprocess.Popen, log_path: Path, text: str, timeout_s: float, who: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if text in log_path.read_text(errors="replace"):
            return
        if p.poll() is not None:
            raise LaunchError(f"{who} exited with {p.returncode} before '{text}': see {log_path}")
        time.sleep(0.05)
    raise LaunchError(f"{who} did not print '{text}' within {timeout_s:.0f} s: see {log_path}")


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _stop_all(procs: list[subprocess.Popen], sig: int = signal.SIGTERM, grace_s: float = 5.0):
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(sig)
            except OSError:
                pass
    end = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(2.0)


def launch(
    config: str | os.PathLike,
    out: str | os.PathLike,
    *,
    speedup: float = 1.0,
    duration_s: float | None = None,
    flavour: str = "px4",
    base_port: int | None = None,
    team_port: int | None = None,
    radio_loss: float = 0.0,
    radio_delay_s: float = 0.0,
    key_file: str | None = None,
    ready_timeout_s: float = 90.0,
    run_up_s: float = 5.0,
    settle_s: float = 1.0,
    setpoint_mode: str | None = None,
    extra_companion_args: dict[int, list[str]] | None = None,
    control_port: int | None = None,
    on_ready=None,
    tau_s: float | None = None,
    airborne: bool = False,
    fleet=None,
    gcs: str | None = None,
    preflight_timeout_s: float = 60.0,
) -> LaunchResult:
    """Fly ``config`` with one OS process per companion; returns the summary.

    Parameters
    ----------
    config : path
        Scenario TOML.
    out : path
        Run directory (created).
    speedup : float
        SITL and companion clock speed-up (the companions' loop and the solver run in wall
        time: on 2 cores six companions keep up to about 2x at 0.2 s periods).
    duration_s : float, optional
        Scheme seconds to fly (default: the config's sim duration).
    flavour : {"px4", "ardupilot"}
    base_port, team_port : int, optional
        SITL base port (default 14540 PX4 / 5760 ArduPilot) and radio hub base (14640).
    radio_loss, radio_delay_s : float
        Team-link radio model (0 = ideal).
    key_file : str, optional
        Team signing key for every companion.
    ready_timeout_s : float
        Wall seconds for every companion to become ready.
    tau_s : float, optional
        SITL inner-loop lag (the legacy plant). Default: the config's ``[plant]`` when it has
        one (an older file's ``inner_loop_tau_s`` lag), else the flavour's identified stack.
    airborne : bool
        Start the SITL vehicles in the air at their configured state (no arm/take-off).
    on_ready : callable(dict), optional
        Called once flying with ``{"procs": {id: Popen}, "t0_s", "clock_ref", ...}`` (tests).
    setpoint_mode : str, optional
        Companions' ``--setpoint``: default on the emulator what ``formation sim`` flies (the
        ``[plant]`` preset's mode, else "accel"), "auto" (the stack's default,
        docs/DEPLOYMENT.md) with a fleet.
    fleet : path or tools.fleet.Fleet, optional
        Fly these autopilots instead of starting the emulator (``flavour``, ``base_port``,
        ``tau_s`` and ``airborne`` are then unused; ``speedup`` must be 1). Each is checked
        first (:func:`tools.fleet_preflight.check_fleet`), and a failure refuses the launch.
    gcs : str, optional
        Ground-station URL (``udpout:127.0.0.1:14550``) every companion forwards to.
    preflight_timeout_s : float
        How long the pre-flight waits for a fleet's heartbeats and origins [s].

    Raises
    ------
    LaunchError
        A child failed to start, a companion did not become ready (named), or a run timed out.
    PreflightRefused
        The fleet's pre-flight check failed (before anything started or armed).
    ConfigError
        A bad scenario or fleet file.
    ValueError
        ``fleet`` with ``speedup`` != 1 or ``airborne``.
    """
    from tools.companion_cmd import AP_BASE, TEAM_BASE_PORT

    cfg = str(config)
    scenario = load_scenario(cfg)
    fl = None
    if fleet is not None:
        from tools.fleet import Fleet, load_fleet

        fl = fleet if isinstance(fleet, Fleet) else load_fleet(fleet, scenario)
        if speedup != 1.0 or airborne:
            raise ValueError(
                "a fleet flies real autopilots in real time, from the ground: "
                "speedup must be 1 and airborne off"
            )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for f in out.glob("*.tlog"):
        f.unlink()
    for f in ("start.json", "preflight.json"):
        (out / f).unlink(missing_ok=True)
    checks = None
    if fl is not None:
        checks = _preflight(scenario, fl, out, preflight_timeout_s)
    duration = float(duration_s if duration_s is not None else scenario.sim.duration_s)
    base = AP_BASE[flavour][0] if base_port is None else int(base_port)
    stride = AP_BASE[flavour][1]
    tport = TEAM_BASE_PORT if team_port is None else int(team_port)
    ids = [v.id for v in scenario.vehicles]
    py = sys.executable
    procs: list[subprocess.Popen] = []
    comps: dict[int, subprocess.Popen] = {}
    ref_mono, ref_utc = time.monotonic(), time.time()
    interrupted = False
    try:
        if fl is None:
            procs.append(_spawn_sitl(cfg, scenario, out, flavour, speedup, base, tau_s, airborne))
        radio_cmd = [
            py,
            "-m",
            "tools.radio",
            "--vehicles",
            str(len(ids)),
            "--base-port",
            str(tport),
            "--loss",
            str(radio_loss),
            "--delay",
            str(radio_delay_s),
            "--speedup",
            str(speedup),
            "--seed",
            str(scenario.sim.seed),
        ]
        if control_port is not None:
            radio_cmd += ["--control-port", str(control_port)]
        radio = _spawn(radio_cmd, out / "radio.log")
        procs.append(radio)
        if fl is None:
            _wait_line(procs[0], out / "sitl.log", "sitl: ready", 30.0, "the SITL")
        _wait_line(radio, out / "radio.log", "radio: ready", 10.0, "the radio hub")
        for k, vid in enumerate(ids):
            fv = fl.vehicle(vid) if fl is not None else None
            cmd = [
                py,
                "-m",
                "tools.cli",
                "companion",
                cfg,
                "--vehicle",
                str(vid),
                "--flavour",
                fv.flavour if fv else flavour,
                "--autopilot",
                fv.url if fv else f"udpin:127.0.0.1:{base + stride * k}",
                "--peers",
                f"udpout:127.0.0.1:{tport + k}",
                "--speedup",
                str(speedup),
                "--clock-ref",
                f"{ref_mono!r}:{ref_utc!r}",
                "--duration",
                str(duration),
                "--start-file",
                str(out / "start.json"),
                "--status",
                str(out / f"status_{vid}.json"),
                "--tlog",
                str(out / f"vehicle_{vid}.tlog"),
                "--run-up",
                str(run_up_s),
                "--setpoint",
                setpoint_mode or _default_setpoint(scenario, fleet is not None),
                "--log-level",
                "INFO",
            ]
            if key_file:
                cmd += ["--key", str(key_file)]
            if gcs:
                cmd += ["--gcs", gcs]
            cmd += (extra_companion_args or {}).get(vid, [])
            (out / f"status_{vid}.json").unlink(missing_ok=True)
            comps[vid] = _spawn(cmd, out / f"companion_{vid}.log")
            procs.append(comps[vid])
        # -- wait for everybody ready -----------------------------------------------------
        end = time.monotonic() + ready_timeout_s
        while True:
            st = {vid: _read_json(out / f"status_{vid}.json") for vid in ids}
            for vid, p in comps.items():
                if p.poll() is not None:
                    raise LaunchError(
                        f"companion {vid} exited with {p.returncode} before it was ready "
                        f"(phase {(st[vid] or {}).get('phase')}): see companion_{vid}.log"
                    )
            if all(s is not None and s.get("ready") for s in st.values()):
                break
            if time.monotonic() > end:
                late = {
                    vid: (s or {}).get("phase", "not started")
                    for vid, s in st.items()
                    if not (s and s.get("ready"))
                }
                names = ", ".join(f"{v} ({ph})" for v, ph in late.items())
                raise LaunchError(f"vehicle(s) not ready after {ready_timeout_s:.0f} s: {names}")
            time.sleep(0.05)
        now_team = ref_utc + (time.monotonic() - ref_mono) * speedup
        t0 = now_team + settle_s + run_up_s
        tmp = out / "start.json.tmp"
        tmp.write_text(json.dumps({"t0_s": t0}))
        os.replace(tmp, out / "start.json")
        log.info("all %d companions ready; t0 in %.1f s", len(ids), settle_s + run_up_s)
        if on_ready is not None:
            on_ready(
                {
                    "procs": dict(comps),
                    "t0_s": t0,
                    "clock_ref": (ref_mono, ref_utc),
                    "speedup": speedup,
                    "out": out,
                }
            )
        # -- fly ----------------------------------------------------------------------------
        wall_budget = (settle_s + run_up_s + duration + 5.0) / speedup + 60.0
        end = time.monotonic() + wall_budget
        for vid, p in comps.items():
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired as exc:
                raise LaunchError(
                    f"companion {vid} still running after {wall_budget:.0f} s"
                ) from exc
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted: stopping the companions (they brake), then the SITL")
        _stop_all(list(comps.values()), signal.SIGINT)
    finally:
        _stop_all(list(comps.values()), signal.SIGTERM)
        _stop_all([p for p in procs if p not in comps.values()], signal.SIGTERM)
    codes = {vid: p.returncode for vid, p in comps.items()}
    statuses = {vid: _read_json(out / f"status_{vid}.json") or {} for vid in ids}
    start = _read_json(out / "start.json")
    if start is None:
        raise LaunchError("interrupted before the start" if interrupted else "no start time")
    sysids = {v.id: v.sysid for v in fl.vehicles} if fl is not None else None
    run = run_from_tlogs(scenario, out, float(start["t0_s"]), sysids=sysids)
    summary = write_launch_dir(
        run,
        out,
        statuses=statuses,
        codes=codes,
        speedup=speedup,
        flavour=flavour if fl is None else _fleet_flavour(fl),
        interrupted=interrupted,
        fleet=_fleet_summary(fl, checks) if fl is not None else None,
        gcs=gcs,
    )
    return LaunchResult(out, summary, codes, statuses)


def _default_setpoint(scenario: Scenario, fleet: bool) -> str:
    """The companions' ``--setpoint`` when the caller gives none: with a fleet each stack's
    default ("auto": PX4 velaccel); on the emulator what ``formation sim`` flies for the
    scenario's ``[plant]``, so sim, emulator and fleet fly the same setpoints: its preset's mode
    (px4-sih-velff: velocity + feed-forward), else acceleration setpoints (the paper launch)."""
    if fleet:
        return "auto"
    from companion.plant import PRESETS

    pp = PRESETS.get(scenario.plant.preset)
    return "velaccel" if pp is not None and pp.setpoint_mode == "velocity_ff" else "accel"


def _spawn_sitl(cfg, scenario, out, flavour, speedup, base, tau_s, airborne) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "tools.cli",
        "sitl",
        cfg,
        "--flavour",
        flavour,
        "--speedup",
        str(speedup),
        "--base-port",
        str(base),
        "--status",
        str(out / "sitl_status.json"),
    ]
    # the truth the emulator flies: an explicit lag, else the config's [plant] when it names
    # one (the companions then believe the same plant), else the flavour's identified stack
    raw_plant = scenario.raw.get("plant") if isinstance(scenario.raw, dict) else None
    if tau_s is not None:
        cmd += ["--tau", str(tau_s)]
    elif isinstance(raw_plant, dict) and scenario.plant.preset != "ideal":
        cmd += ["--plant", scenario.plant.preset]
    elif isinstance(raw_plant, dict) or scenario.plant.tau_s > 0:
        # the ideal plant (or an older file's lag) as the emulator's first-order-lag model:
        # its run-up and take-off are what the paper launch was measured on (--plant ideal
        # has an unlimited lean cap there, and the paper launch then missed its formation)
        cmd += ["--tau", str(scenario.plant.tau_s)]
    return _spawn(cmd + (["--airborne"] if airborne else []), out / "sitl.log")


def _preflight(scenario: Scenario, fleet, out: Path, timeout_s: float) -> dict:
    """Check every autopilot of ``fleet`` (tools/fleet_preflight.py), write preflight.json and
    raise :class:`PreflightRefused` naming every failure."""
    from companion.sets import design_sets
    from tools.fleet_preflight import check_fleet

    log.info("pre-flight: checking %d autopilots of %s", len(fleet.vehicles), fleet.source)
    checks = check_fleet(scenario, fleet, design_sets(scenario), timeout_s=timeout_s)
    (out / "preflight.json").write_text(
        json.dumps({str(k): c.as_dict() for k, c in checks.items()}, indent=1)
    )
    for c in checks.values():
        for line in c.lines:
            log.info("pre-flight: %s", line)
    bad = [f for c in checks.values() if not c.ok for f in c.failures or [f"vehicle {c.vehicle}"]]
    if bad:
        raise PreflightRefused("pre-flight refused the launch (nothing armed): " + "; ".join(bad))
    return checks


def _fleet_flavour(fleet) -> str:
    fl = fleet.flavours
    return fl.pop() if len(fl) == 1 else "mixed"


def _fleet_summary(fleet, checks: dict | None) -> dict:
    return {
        "source": fleet.source,
        "name": fleet.name,
        "vehicles": {
            str(v.id): {
                "url": v.url,
                "flavour": v.flavour,
                "sysid": v.sysid,
                "start_offset_m": getattr((checks or {}).get(v.id), "offset_m", None),
                "start_offset_limit_m": getattr((checks or {}).get(v.id), "limit_m", None),
            }
            for v in fleet.vehicles
        },
    }


# ---------------------------------------------------------------------------------------------
# tlogs -> run
# ---------------------------------------------------------------------------------------------
def read_vehicle_tlog(path: Path, scenario: Scenario, vid: int, sysid: int | None = None) -> dict:
    """Autopilot positions (team frame) and step records of one companion tlog.

    ``sysid`` is the autopilot's MAVLink system id (default ``vid``: the fleet file may say
    otherwise); the step records are the companion's own (sysid ``vid``).

    Returns a dict with ``lpn_t`` (M,) sample times [team s], ``lpn_pos`` (M, 3) and ``lpn_vel``
    (M, 3) team-frame, and ``steps``: list of :class:`companion.runtime.StepRecord`.

    A sample is dated by the autopilot's ``time_boot_ms`` (:func:`sample_times`), not by when
    the companion read it: the loop does not read while a step waits for its send time, so
    samples queue for up to ``lead_s`` and, dated by the read, put every vehicle about 0.1 s
    (9 cm at the paper's speed) behind where it was.
    """
    from companion.runtime import STEP_NAME, decode_step_record, team_origin_of
    from mavlink_bridge.geo import GeoOrigin
    from mavlink_bridge.tlog import read_tlog

    team = team_origin_of(scenario)
    n = scenario.model.dimensions
    ap_sysid = vid if sysid is None else sysid
    offset = None
    t, boot, pos, vel, steps = [], [], [], [], []
    types = ["LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "DEBUG_FLOAT_ARRAY"]
    home_offset = None
    for rec in read_tlog(path, types=types):
        m = rec.msg
        typ = m.get_type()
        if typ == "DEBUG_FLOAT_ARRAY":
            name = m.name if isinstance(m.name, str) else m.name.decode()
            if name.rstrip("\x00") == STEP_NAME.decode() and m.get_srcSystem() == vid:
                steps.append(decode_step_record(m, n))
            continue
        if m.get_srcSystem() != ap_sysid or m.get_srcComponent() != 1:
            continue
        if typ == "GPS_GLOBAL_ORIGIN":
            offset = team.offset_of(
                GeoOrigin(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            )
        elif typ == "HOME_POSITION":
            h = team.offset_of(GeoOrigin(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3))
            home_offset = h - np.array([m.x, m.y, m.z])
        elif typ == "LOCAL_POSITION_NED":
            off = offset if offset is not None else home_offset
            vals = np.array([m.x, m.y, m.z, m.vx, m.vy, m.vz], dtype=float)
            if off is None or not np.all(np.isfinite(vals)):
                continue
            t.append(rec.timestamp_s)
            boot.append(m.time_boot_ms * 1e-3)
            pos.append(vals[:3] + off)
            vel.append(vals[3:])
    return {
        "lpn_t": sample_times(np.array(t), np.array(boot)),
        "lpn_pos": np.array(pos).reshape(-1, 3),
        "lpn_vel": np.array(vel).reshape(-1, 3),
        "steps": steps,
    }


def sample_times(read_s: np.ndarray, boot_s: np.ndarray, window: int = 101) -> np.ndarray:
    """Team time at which each autopilot sample was taken, from its read time ``read_s`` (M,)
    and its ``time_boot_ms`` ``boot_s`` (M,) [s].

    The offset read - boot is the sample's delay plus the clocks' offset, which drifts when the
    autopilot's clock runs slow or fast (PX4 SIH: 1-3 % on a busy host). Per segment: a line
    through the minimum of each ``window`` samples (2 s at 50 Hz, the freshest reads) follows
    the rate, and the running minimum of what is left over the same window follows the rest.
    A reboot (boot time going back) starts a new segment. Returns (M,).
    """
    from scipy.ndimage import minimum_filter1d

    if read_s.size == 0:
        return read_s
    d = read_s - boot_s
    out = np.empty_like(read_s)
    cuts = np.flatnonzero(np.diff(boot_s) < 0) + 1
    for seg in np.split(np.arange(read_s.size), cuts):
        b, dd = boot_s[seg], d[seg]
        w = min(window, seg.size)
        picks = [c[np.argmin(dd[c])] for c in np.array_split(np.arange(seg.size), seg.size // w)]
        slope = np.polyfit(b[picks], dd[picks], 1)[0] if len(picks) >= 2 else 0.0
        rest = minimum_filter1d(dd - slope * b, size=w, mode="nearest")
        out[seg] = b + slope * b + rest
    # never after the read, and in order for the interpolation
    return np.maximum.accumulate(np.minimum(out, read_s))


def _interp(t_q: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    if t.size == 0:
        return np.full((t_q.size, y.shape[1]), np.nan)
    return np.stack([np.interp(t_q, t, y[:, j]) for j in range(y.shape[1])], axis=1)


def run_from_tlogs(
    scenario: Scenario, out: Path, t0_s: float, sysids: dict[int, int] | None = None
):
    """A :class:`companion.team.TeamRun` rebuilt from ``out/vehicle_<id>.tlog``; ``sysids``
    maps vehicle id -> autopilot sysid where they differ (a fleet file's ``sysid``).

    Step k of every vehicle is at scheme time k Ts (team time t0 + k Ts). Positions and
    velocities at the steps and on the ``FINE_DT_S`` separation grid are interpolated from the
    autopilot's LOCAL_POSITION_NED stream (team frame); mode, reason, neighbours, u and solve
    time come from the step records. A step a companion did not record (an overrun) repeats its
    previous mode with reason ``missed``.
    """
    from companion.sets import design_sets
    from companion.team import TeamRun

    n = scenario.model.dimensions
    ts = scenario.model.period_s
    ids = [v.id for v in scenario.vehicles]
    data = {
        vid: read_vehicle_tlog(out / f"vehicle_{vid}.tlog", scenario, vid, (sysids or {}).get(vid))
        for vid in ids
    }
    T = max((max((s.k for s in d["steps"]), default=-1) + 1 for d in data.values()), default=0)
    nv = len(ids)
    t_s = np.arange(T) * ts
    pos = np.zeros((T, nv, 3))
    vel = np.zeros((T, nv, 3))
    u = np.zeros((T, nv, n))
    mode = np.zeros((T, nv), dtype=int)
    solve = np.zeros((T, nv))
    r_e = np.full((T, nv, n), np.nan)
    reason = [["missed"] * nv for _ in range(T)]
    nbrs: list[list[tuple[int, ...]]] = [[()] * nv for _ in range(T)]
    fine_t = np.arange(0.0, T * ts + 1e-9, FINE_DT_S)
    fine = np.zeros((fine_t.size, nv, 3))
    for j, vid in enumerate(ids):
        d = data[vid]
        tt = d["lpn_t"] - t0_s
        pos[:, j] = _interp(t_s, tt, d["lpn_pos"])
        vel[:, j] = _interp(t_s, tt, d["lpn_vel"])
        fine[:, j] = _interp(fine_t, tt, d["lpn_pos"])
        last_mode = 0
        by_k = {s.k: s for s in d["steps"]}
        for k in range(T):
            s = by_k.get(k)
            if s is None:
                mode[k, j] = last_mode
                continue
            u[k, j] = np.nan_to_num(s.u)
            mode[k, j] = last_mode = s.mode
            solve[k, j] = s.solve_ms
            r_e[k, j] = s.r_e_m
            reason[k][j] = s.reason
            nbrs[k][j] = s.neighbours
    run = TeamRun(
        scenario=scenario,
        t_s=t_s,
        pos_m=pos,
        vel_m_s=vel,
        u_m_s2=u,
        mode=mode,
        reason=reason,
        neighbours=nbrs,
        solve_ms=solve,
        fine_t_s=fine_t,
        fine_pos_m=fine,
        design=design_sets(scenario),
        r_e_m=r_e,
    )
    run.extras["tlog_data"] = data
    return run


def write_launch_dir(
    run,
    out: Path,
    *,
    statuses: dict | None = None,
    codes: dict | None = None,
    speedup: float = 1.0,
    flavour: str = "px4",
    interrupted: bool = False,
    fleet: dict | None = None,
    gcs: str | None = None,
) -> dict:
    """summary.json (sim's keys + a ``launch`` section), vehicle_<id>.csv, scenario.toml,
    design.json. Returns the summary."""
    from companion.team import summarize
    from tools.sim_cmd import write_run

    summary = summarize(run)
    late = [
        v
        for s in (statuses or {}).values()
        for v in [s.get("late_ms", {}).get("p99")]
        if v is not None
    ]
    summary["launch"] = {
        "flavour": flavour,
        "speedup": speedup,
        "interrupted": interrupted,
        "exit_codes": {str(k): v for k, v in (codes or {}).items()},
        "missed_steps": sum(row.count("missed") for row in run.reason),
        "late_ms_p99_max": max(late) if late else None,
        "companions": {str(k): v for k, v in (statuses or {}).items()},
        "fleet": fleet,
        "gcs": gcs,
    }
    write_run(run, summary, out)
    return summary


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
