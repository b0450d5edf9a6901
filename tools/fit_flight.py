"""Identify the controller's belief from a flight's companion tlogs (real stacks or the emulator).

``python -m tools.fit_flight RUN_DIR [RUN_DIR ...] [--config FILE] [--json]``

:mod:`companion.identify` fits the belief of a plant *preset*; this tool fits it to what a
team flight really did, so that a stack's belief (``[model]`` delay_s, tau_s, drag_per_s,
model_error) can come from the real vehicle (docs/ROBUST.md). Per ``vehicle_<id>.tlog``:

* **commands and samples**: read as ``formation launch`` reads a run
  (:func:`tools.launch.read_vehicle_tlog`): the ``fstep`` records (:mod:`companion.step`), whose
  ``now_s`` is when the step's command u took effect, and LOCAL_POSITION_NED in the team frame,
  dated by the autopilot's ``time_boot_ms`` (:func:`tools.launch.sample_times`: a tlog stamp is
  when the loop *read* a sample, up to a read batch after it arrived). p and v are interpolated
  at each command's time.
* **fit**: :func:`companion.identify.fit_segments` over every axis of every vehicle (segments
  split where a record is missing or more than 1.5 periods apart), then the residual's RMS
  (the belief's ``model_error``), its largest value and its lag-1 autocorrelation (the tube
  takes the model error as white; a large correlation says it is not), and the residual of
  the scenario's own belief on the same data.

The samples are dated by their freshest read, so the fitted delay includes the link's smallest
latency from the autopilot to the companion: the delay the companion sees. Pure apart from
reading the files.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.config import Scenario
from companion.identify import belief_residuals, fit_segments
from companion.robust import InnerLoop
from tools.launch import read_vehicle_tlog

__all__ = ["FlightFit", "flight_segments", "fit_flight"]


@dataclass(frozen=True)
class FlightFit:
    """The fitted belief and its residual [m/s^2] over ``periods`` periods of ``vehicles``."""

    inner: InnerLoop
    rms_m_s2: float
    max_m_s2: float
    autocorr_lag1: float
    periods: int
    vehicles: int
    config_rms_m_s2: float | None = None

    def as_dict(self) -> dict:
        return {
            "delay_s": round(self.inner.delay_s, 4),
            "tau_s": round(self.inner.tau_s, 4),
            "drag_per_s": round(self.inner.drag_per_s, 4),
            "model_error_rms_m_s2": round(self.rms_m_s2, 4),
            "residual_max_m_s2": round(self.max_m_s2, 4),
            "residual_autocorr_lag1": round(self.autocorr_lag1, 3),
            "periods": self.periods,
            "vehicles": self.vehicles,
            "config_belief_rms_m_s2": (
                None if self.config_rms_m_s2 is None else round(self.config_rms_m_s2, 4)
            ),
        }


def flight_segments(
    tlog: str | Path, scenario: Scenario, vid: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(cmd, P, V)`` segments of vehicle ``vid``'s companion tlog, one per axis and unbroken
    stretch of steps. The tlog is read as ``formation launch`` reads it
    (:func:`tools.launch.read_vehicle_tlog`: samples dated by the autopilot's boot clock);
    step k's command takes effect at its record's ``now_s``."""
    n, ts = scenario.model.dimensions, scenario.model.period_s
    d = read_vehicle_tlog(Path(tlog), scenario, vid)
    t_meas = d["lpn_t"]
    steps = [r for r in d["steps"] if np.all(np.isfinite(r.u))]
    if t_meas.size < 10 or len(steps) < 10:
        return []
    t_cmd = np.array([r.now_s for r in steps])
    U = np.array([r.u for r in steps])
    inside = (t_cmd >= t_meas[0]) & (t_cmd <= t_meas[-1])
    t_cmd, U = t_cmd[inside], U[inside]
    breaks = np.flatnonzero(np.diff(t_cmd) > 1.5 * ts) + 1
    out = []
    for idx in np.split(np.arange(t_cmd.size), breaks):
        if idx.size < 12:
            continue
        tt = t_cmd[idx]
        for a in range(n):
            P = np.interp(tt, t_meas, d["lpn_pos"][:, a])
            V = np.interp(tt, t_meas, d["lpn_vel"][:, a])
            out.append((U[idx[:-1], a], P, V))
    return out


def fit_flight(
    run_dirs: list[str | Path],
    scenario: Scenario,
    config_inner: InnerLoop | None = None,
    warm: int = 5,
) -> FlightFit:
    """Fit the belief to every ``vehicle_<id>.tlog`` of ``run_dirs`` (module docstring), read
    with ``scenario``'s team frame, axes and period."""
    period_s = scenario.model.period_s
    segs, vehicles = [], 0
    for d in run_dirs:
        for f in sorted(Path(d).glob("vehicle_*.tlog")):
            m = re.fullmatch(r"vehicle_(\d+)\.tlog", f.name)
            if m is None:
                continue
            s = flight_segments(f, scenario, int(m.group(1)))
            vehicles += bool(s)
            segs += s
    if not segs:
        raise ValueError(
            f"no flight in {', '.join(map(str, run_dirs))}: no vehicle_*.tlog with steps"
        )
    theta = fit_segments(segs, period_s, warm=warm)
    inner = InnerLoop(*[float(t) for t in theta])

    def resid(bel: InnerLoop) -> np.ndarray:
        return np.concatenate([belief_residuals(bel, period_s, *seg)[warm:] for seg in segs])

    r = resid(inner)
    rr = r - r.mean()
    ac = float(np.dot(rr[:-1], rr[1:]) / np.dot(rr, rr)) if np.dot(rr, rr) > 0 else 0.0
    cfg = None
    if config_inner is not None:
        cfg = float(np.sqrt(np.mean(resid(config_inner) ** 2)))
    return FlightFit(
        inner,
        float(np.sqrt(np.mean(r**2))),
        float(np.max(np.abs(r))),
        ac,
        len(r),
        vehicles,
        cfg,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.fit_flight", description=__doc__.split("\n")[0]
    )
    ap.add_argument("run_dirs", nargs="+", help="run directories with vehicle_<id>.tlog")
    ap.add_argument(
        "--config",
        help="scenario TOML (its team frame, period, axes and belief to compare); default: the "
        "first run directory's scenario.toml, else the paper preset",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    from companion.config import DEFAULT_CONFIG, ConfigError, load_scenario

    cfg = a.config
    if cfg is None:
        own = Path(a.run_dirs[0]) / "scenario.toml"
        cfg = own if own.is_file() else DEFAULT_CONFIG
    try:
        s = load_scenario(cfg)
    except (ConfigError, OSError) as e:
        print(f"fit_flight: {e}", file=sys.stderr)
        return 2
    b = s.belief
    inner = InnerLoop(b.delay_s, b.tau_s, b.drag_per_s)
    try:
        fit = fit_flight(a.run_dirs, s, inner)
    except (ValueError, OSError) as e:
        print(f"fit_flight: {e}", file=sys.stderr)
        return 2
    d = fit.as_dict()
    if a.json:
        print(json.dumps(d))
        return 0
    print(f"vehicles {fit.vehicles}, periods {fit.periods} (axes x steps)")
    print(
        f"belief   delay_s = {d['delay_s']}  tau_s = {d['tau_s']}  drag_per_s = {d['drag_per_s']}"
    )
    print(
        f"residual RMS {d['model_error_rms_m_s2']} m/s^2 (model_error), max "
        f"{d['residual_max_m_s2']}, lag-1 autocorrelation {d['residual_autocorr_lag1']}"
    )
    if fit.config_rms_m_s2 is not None:
        print(f"the config's belief on the same data: residual RMS {d['config_belief_rms_m_s2']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
