"""Identify the controller's belief from a flight's companion tlogs (real stacks or the emulator).

``python -m tools.fit_flight RUN_DIR [RUN_DIR ...] [--config FILE] [--json]``

:mod:`companion.identify` fits the belief of a plant *preset*; this tool fits it to what a
team flight really did, so that a stack's belief (``[model]`` delay_s, tau_s, drag_per_s,
model_error) can come from the real vehicle (docs/ROBUST.md). Per ``vehicle_<id>.tlog``:

* **commands**: each ``fstep`` record (DEBUG_FLOAT_ARRAY, :mod:`companion.step`) holds the
  step's command u (n planned axes). The companion writes it right after the setpoint went out,
  so its tlog stamp is when u took effect on the companion's side.
* **measured state**: LOCAL_POSITION_NED. A message's tlog stamp is when the loop *read* it,
  up to a read batch after it arrived, so the samples are timed by the autopilot's
  ``time_boot_ms`` mapped onto the tlog clock: a line through the lower envelope of
  ``stamp - boot time`` (the least-delayed reads, per 5-s window), which follows a boot clock
  that runs slow or fast. p and v are interpolated at each command's stamp.
* **fit**: :func:`companion.identify.fit_segments` over every axis of every vehicle (segments
  split where a record is missing or more than 1.5 periods apart), then the residual's RMS
  (the belief's ``model_error``), its largest value and its lag-1 autocorrelation (the tube
  takes the model error as white; a large correlation says it is not). With ``--config``, the
  residual of that scenario's own belief on the same data too.

The fitted delay includes the link's latency from the autopilot to the companion (the samples'
age when read): it is the delay the companion sees. Pure apart from reading the files.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.identify import belief_residuals, fit_segments
from companion.robust import InnerLoop
from companion.step import STEP_FIELDS, STEP_NAME
from mavlink_bridge.tlog import read_tlog

__all__ = ["FlightFit", "boot_to_stamp", "flight_segments", "fit_flight"]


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


def boot_to_stamp(boot_s: np.ndarray, stamp_s: np.ndarray, window_s: float = 5.0):
    """Map of the autopilot's boot time onto the tlog clock: ``stamp = a + b boot`` through
    the lower envelope of ``stamp - boot`` (the minimum per ``window_s`` of boot time).
    Returns a callable boot_s -> stamp_s."""
    d = stamp_s - boot_s
    edges = np.arange(boot_s.min(), boot_s.max() + window_s, window_s)
    xs, ys = [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (boot_s >= lo) & (boot_s < hi)
        if sel.any():
            j = np.flatnonzero(sel)[np.argmin(d[sel])]
            xs.append(boot_s[j])
            ys.append(d[j])
    if len(xs) >= 2:
        slope, offset = np.polyfit(np.array(xs), np.array(ys), 1)
    else:
        slope, offset = 0.0, float(np.min(d))
    return lambda b: np.asarray(b, dtype=float) * (1.0 + slope) + offset


def flight_segments(
    tlog: str | Path, n_axes: int = 2, period_s: float = 0.2
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(cmd, P, V)`` segments of one companion tlog, one per axis and unbroken stretch."""
    lpn, steps = [], []
    for rec in read_tlog(tlog, ["LOCAL_POSITION_NED", "DEBUG_FLOAT_ARRAY"]):
        m = rec.msg
        if m.get_type() == "LOCAL_POSITION_NED":
            lpn.append((m.time_boot_ms * 1e-3, rec.timestamp_s, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        else:
            name = bytes(m.name).rstrip(b"\0") if not isinstance(m.name, str) else m.name.encode()
            if name.rstrip(b"\0") == STEP_NAME:
                # only the command is needed: a record torn in other fields still counts
                data = np.asarray(m.data, dtype=float)
                u = data[STEP_FIELDS["u"] : STEP_FIELDS["u"] + n_axes]
                if u.size == n_axes and np.all(np.isfinite(u)):
                    steps.append((rec.timestamp_s, *u))
    if len(lpn) < 10 or len(steps) < 10:
        return []
    L = np.array(lpn)
    t_meas = boot_to_stamp(L[:, 0], L[:, 1])(L[:, 0])
    order = np.argsort(t_meas)
    t_meas, L = t_meas[order], L[order]
    S = np.array(steps)
    t_cmd = S[:, 0]
    inside = (t_cmd >= t_meas[0]) & (t_cmd <= t_meas[-1])
    S, t_cmd = S[inside], t_cmd[inside]
    # unbroken stretches of consecutive steps
    breaks = np.flatnonzero(np.diff(t_cmd) > 1.5 * period_s) + 1
    out = []
    for idx in np.split(np.arange(len(t_cmd)), breaks):
        if len(idx) < 12:
            continue
        tt = t_cmd[idx]
        for a in range(n_axes):
            P = np.interp(tt, t_meas, L[:, 2 + a])
            V = np.interp(tt, t_meas, L[:, 5 + a])
            out.append((S[idx[:-1], 1 + a], P, V))
    return out


def fit_flight(
    run_dirs: list[str | Path],
    n_axes: int = 2,
    period_s: float = 0.2,
    config_inner: InnerLoop | None = None,
    warm: int = 5,
) -> FlightFit:
    """Fit the belief to every ``vehicle_*.tlog`` of ``run_dirs`` (module docstring)."""
    segs, vehicles = [], 0
    for d in run_dirs:
        for f in sorted(Path(d).glob("vehicle_*.tlog")):
            s = flight_segments(f, n_axes, period_s)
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
    ap.add_argument("--config", help="scenario TOML: its period, axes and belief to compare")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    n, ts, inner = 2, 0.2, None
    if a.config:
        from companion.config import ConfigError, load_scenario

        try:
            s = load_scenario(a.config)
        except (ConfigError, OSError) as e:
            print(f"fit_flight: {e}", file=sys.stderr)
            return 2
        n, ts = s.model.dimensions, s.model.period_s
        b = s.belief
        inner = InnerLoop(b.delay_s, b.tau_s, b.drag_per_s)
    try:
        fit = fit_flight(a.run_dirs, n, ts, inner)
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
    if fit.config_rms_m_s2 is not None and not math.isnan(fit.config_rms_m_s2):
        print(f"the config's belief on the same data: residual RMS {d['config_belief_rms_m_s2']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
