"""``formation report`` library: load a run, draw its figures and its animation, write report.md.

A run reaches the figures through one seam, :class:`RunData`, built by :func:`load_run` from
whichever loader recognises the path. Today there is one loader, for the run directory written
by ``formation sim`` (:func:`tools.sim_cmd.write_run`):

    DIR/summary.json     summary of DESIGN §1 (optional here: recomputed parts are marked)
    DIR/scenario.toml    the scenario as flown (obstacles, slots, reference; optional)
    DIR/design.json      protection_half_width_m, collision_distance_m, period_s
    DIR/vehicle_<id>.csv t_s,north_m,east_m,down_m,vn_m_s,ve_m_s,vd_m_s,an_m_s2,ae_m_s2[,ad_m_s2],
                         mode,reason,neighbours,solve_ms (one row per control step)

A second loader (a directory of ``*.tlog`` files) plugs in with :func:`register_loader`.

Operator tool: matplotlib (Agg) is imported here, never on the flight path.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from companion.config import ConfigError, Obstacle, Scenario, load_scenario  # noqa: E402

log = logging.getLogger(__name__)

__all__ = [
    "RunData",
    "RunDirError",
    "load_run",
    "load_run_dir",
    "register_loader",
    "pairwise_separation",
    "emergency_intervals",
    "collision_pairs",
    "plot_run_trajectories",
    "plot_separation",
    "separation_figure",
    "plot_mode_timeline",
    "plot_solve_times",
    "write_animation",
    "make_report",
    "report_run",
]

EMERGENCY = 1  # logic state x_L = 1 of Section IV (companion.scheme.Mode.EMERGENCY)
NOT_SOLVED_REASONS = ("bad_state",)  # steps where no solve was attempted


class RunDirError(ValueError):
    """A path that cannot be read as a run. The message names the file and what was wrong."""


@dataclass(frozen=True, eq=False)
class RunData:
    """One flown run, whatever it was recorded by. Arrays are indexed [step, vehicle, ...].

    Attributes
    ----------
    name : str
        Scenario name.
    source : Path
        Where the run was loaded from.
    t_s : ndarray, shape (T,)
        Control-step times [s].
    ids : tuple of int, length Nv
        Vehicle system ids, in column order.
    pos_m, vel_m_s : ndarray, shape (T, Nv, 3)
        Team-frame NED position [m] and velocity [m/s] at the start of each step.
    accel_m_s2 : ndarray, shape (T, Nv, n_axes)
        Commanded acceleration [m/s^2].
    mode : ndarray of int, shape (T, Nv)
        Logic state x_L (0 nominal, 1 emergency).
    reason : ndarray of str, shape (T, Nv)
        Step outcome (companion.scheme.StepReason values: feasible, infeasible, timeout, ...).
    solve_ms : ndarray, shape (T, Nv)
        Solver wall time per step [ms].
    neighbours : list of list of tuple of int, (T, Nv)
        Neighbour ids of each vehicle at each step, graph (12).
    obstacles : tuple of Obstacle
    slots_m : ndarray, shape (Nv, 3), or None
        Formation slot offsets from the reference [m]; None when the scenario is unknown.
    reference_start_m, reference_velocity_m_s : ndarray, shape (3,), or None
        Formation reference r(t) = start + velocity t.
    half_width_m : float
        Protection-zone half-width (box, infinity norm) used in (16a)(16b) [m].
    collision_distance_m : float
        Two vehicles closer than this (Euclidean) have collided [m].
    n_axes : int
        2 for planar scenarios (north, east), 3 otherwise.
    period_s : float
        Control period Ts [s].
    time_limit_ms : float or None
        Solver deadline per step [ms], if known.
    summary : dict
        The recorded summary (DESIGN §1), empty if none was recorded.
    scenario : Scenario or None
    """

    name: str
    source: Path
    t_s: np.ndarray
    ids: tuple[int, ...]
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    accel_m_s2: np.ndarray
    mode: np.ndarray
    reason: np.ndarray
    solve_ms: np.ndarray
    neighbours: list[list[tuple[int, ...]]]
    obstacles: tuple[Obstacle, ...]
    slots_m: np.ndarray | None
    reference_start_m: np.ndarray | None
    reference_velocity_m_s: np.ndarray | None
    half_width_m: float
    collision_distance_m: float
    n_axes: int
    period_s: float
    time_limit_ms: float | None = None
    summary: dict = field(default_factory=dict)
    scenario: Scenario | None = None

    @property
    def n_vehicles(self) -> int:
        return len(self.ids)

    @property
    def n_steps(self) -> int:
        return len(self.t_s)

    def reference_at(self, t_s: np.ndarray) -> np.ndarray | None:
        """Reference r(t), shape (len(t_s), 3), or None if unknown."""
        if self.reference_start_m is None or self.reference_velocity_m_s is None:
            return None
        return self.reference_start_m[None, :] + np.outer(t_s, self.reference_velocity_m_s)


# ------------------------------------------------------------------------------------- loaders

RunLoader = Callable[[Path], RunData]
_LOADERS: list[tuple[str, Callable[[Path], bool], RunLoader]] = []


def register_loader(
    name: str, can_load: Callable[[Path], bool], loader: RunLoader, *, first: bool = False
) -> None:
    """Add a loader: ``can_load(path)`` says whether ``loader(path)`` applies (e.g. tlog dirs)."""
    entry = (name, can_load, loader)
    if first:
        _LOADERS.insert(0, entry)
    else:
        _LOADERS.append(entry)


def load_run(path: str | Path) -> RunData:
    """Load a run from ``path`` with the first registered loader that recognises it.

    Raises
    ------
    RunDirError
        If the path does not exist, no loader recognises it, or its files are malformed.
    """
    p = Path(path)
    if not p.exists():
        raise RunDirError(f"{p}: no such file or directory")
    for _, can_load, loader in _LOADERS:
        if can_load(p):
            return loader(p)
    kinds = ", ".join(name for name, _, _ in _LOADERS)
    raise RunDirError(f"{p}: not a run (expected one of: {kinds})")


def _is_run_dir(p: Path) -> bool:
    return p.is_dir() and (any(p.glob("vehicle_*.csv")) or (p / "summary.json").is_file())


_REQUIRED_COLUMNS = (
    "t_s",
    "north_m",
    "east_m",
    "down_m",
    "vn_m_s",
    "ve_m_s",
    "vd_m_s",
    "an_m_s2",
    "ae_m_s2",
    "mode",
    "reason",
    "neighbours",
    "solve_ms",
)


def _read_vehicle_csv(path: Path) -> dict:
    try:
        fh = open(path, newline="")
    except OSError as e:
        raise RunDirError(f"{path}: cannot read ({e.strerror or e})") from None
    with fh:
        rd = csv.DictReader(fh)
        cols = rd.fieldnames or []
        missing = [c for c in _REQUIRED_COLUMNS if c not in cols]
        if missing:
            raise RunDirError(f"{path}: missing column(s) {', '.join(missing)} (header: {cols})")
        acc_cols = ["an_m_s2", "ae_m_s2"] + (["ad_m_s2"] if "ad_m_s2" in cols else [])
        num = ["t_s", "north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s", "solve_ms"]
        out: dict[str, list] = {c: [] for c in num + acc_cols + ["mode", "reason", "neighbours"]}
        for line, row in enumerate(rd, start=2):
            try:
                for c in num + acc_cols:
                    v = float(row[c])
                    if math.isnan(v) and c != "solve_ms":
                        raise ValueError(f"{c} is nan")
                    out[c].append(v)
                out["mode"].append(int(row["mode"]))
                nb = (row["neighbours"] or "").split()
                out["neighbours"].append(tuple(int(i) for i in nb))
            except (TypeError, ValueError) as e:
                raise RunDirError(f"{path}: line {line}: malformed row ({e})") from None
            out["reason"].append(row["reason"] or "")
    if not out["t_s"]:
        raise RunDirError(f"{path}: no data rows")
    out["_acc_cols"] = acc_cols
    return out


def _read_json(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise RunDirError(f"{path}: cannot read ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise RunDirError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(d, dict):
        raise RunDirError(f"{path}: expected a JSON object")
    return d


def load_run_dir(run_dir: str | Path) -> RunData:
    """Load a ``formation sim`` run directory (format in the module docstring).

    Raises
    ------
    RunDirError
        Missing vehicle CSVs, malformed rows, vehicles of different lengths or times, an unreadable
        scenario.toml or design.json, or no way to know the protection-zone size.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise RunDirError(f"{d}: not a directory")
    csvs = []
    for f in d.glob("vehicle_*.csv"):
        try:
            csvs.append((int(f.stem.split("_", 1)[1]), f))
        except ValueError:
            raise RunDirError(f"{f}: expected a file name vehicle_<id>.csv") from None
    if not csvs:
        raise RunDirError(f"{d}: no vehicle_<id>.csv files (is this a formation sim run dir?)")
    csvs.sort()
    summary = _read_json(d / "summary.json") if (d / "summary.json").exists() else {}

    scenario = None
    if (d / "scenario.toml").exists():
        try:
            scenario = load_scenario(d / "scenario.toml")
        except ConfigError as e:
            raise RunDirError(f"{d / 'scenario.toml'}: {e}") from None
    else:
        log.warning("%s: no scenario.toml: obstacles and slots unknown", d)
    design = _read_json(d / "design.json") if (d / "design.json").exists() else {}

    data = [_read_vehicle_csv(f) for _, f in csvs]
    ids = tuple(i for i, _ in csvs)
    t0 = np.array(data[0]["t_s"])
    for (_, f), dv in zip(csvs, data, strict=True):
        if len(dv["t_s"]) != len(t0):
            raise RunDirError(f"{f}: {len(dv['t_s'])} rows, but vehicle_{ids[0]}.csv has {len(t0)}")
        if not np.allclose(dv["t_s"], t0, atol=1e-6):
            raise RunDirError(f"{f}: times differ from vehicle_{ids[0]}.csv")
    if np.any(np.diff(t0) <= 0):
        raise RunDirError(f"{csvs[0][1]}: t_s is not strictly increasing")

    def stack(cols: list[str]) -> np.ndarray:
        return np.stack([np.column_stack([dv[c] for c in cols]) for dv in data], axis=1)

    pos = stack(["north_m", "east_m", "down_m"])
    vel = stack(["vn_m_s", "ve_m_s", "vd_m_s"])
    acc = stack(data[0]["_acc_cols"])
    mode = np.column_stack([dv["mode"] for dv in data]).astype(int)
    reason = np.column_stack([np.array(dv["reason"], dtype=object) for dv in data])
    solve = np.column_stack([dv["solve_ms"] for dv in data])
    T = len(t0)
    neighbours = [[data[k]["neighbours"][s] for k in range(len(ids))] for s in range(T)]

    def num(key: str, *sources: dict) -> float | None:
        for src in sources:
            v = src.get(key)
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                return float(v)
        return None

    if scenario is not None:
        if sorted(v.id for v in scenario.vehicles) != sorted(ids):
            raise RunDirError(
                f"{d}: scenario.toml vehicles {[v.id for v in scenario.vehicles]} do not match "
                f"the CSVs {list(ids)}"
            )
    coll = num("collision_distance_m", design, summary)
    if coll is None and scenario is not None:
        coll = scenario.protection.collision_distance_m
    if coll is None or coll <= 0:
        raise RunDirError(f"{d}: collision distance unknown (no design.json or scenario.toml)")
    hw = num("protection_half_width_m", design)
    if hw is None and scenario is not None:
        try:  # the same off-line design the run used
            from companion.sets import design_sets

            hw = float(design_sets(scenario).zone.half_width_m)
        except Exception as e:  # noqa: BLE001 - sets not available: say so
            raise RunDirError(
                f"{d}: design.json missing and the protection zone cannot be recomputed ({e})"
            ) from None
    if hw is None:
        raise RunDirError(f"{d}: design.json: protection_half_width_m missing")
    period = num("period_s", design, summary)
    if period is None:
        period = float(np.median(np.diff(t0))) if T > 1 else 1.0
    n_axes = scenario.model.dimensions if scenario is not None else (3 if acc.shape[2] == 3 else 2)

    slots = ref0 = refv = None
    obstacles: tuple[Obstacle, ...] = ()
    time_limit_ms = None
    name = str(summary.get("scenario", d.name))
    if scenario is not None:
        order = {v.id: k for k, v in enumerate(scenario.vehicles)}
        slots = scenario.formation.slots_m[[order[i] for i in ids]]
        ref0 = scenario.formation.reference_start_m
        refv = scenario.formation.reference_velocity_m_s
        obstacles = scenario.obstacles
        time_limit_ms = 1e3 * scenario.rhc.time_limit_s
        name = scenario.name
    return RunData(
        name=name,
        source=d,
        t_s=t0,
        ids=ids,
        pos_m=pos,
        vel_m_s=vel,
        accel_m_s2=acc,
        mode=mode,
        reason=reason,
        solve_ms=solve,
        neighbours=neighbours,
        obstacles=obstacles,
        slots_m=slots,
        reference_start_m=ref0,
        reference_velocity_m_s=refv,
        half_width_m=float(hw),
        collision_distance_m=float(coll),
        n_axes=n_axes,
        period_s=float(period),
        time_limit_ms=time_limit_ms,
        summary=summary,
        scenario=scenario,
    )


register_loader("a formation sim run directory (vehicle_<id>.csv)", _is_run_dir, load_run_dir)


# ------------------------------------------------------------------------------------ analysis


def pairwise_separation(run: RunData) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Euclidean distance of every pair at every step.

    Returns
    -------
    pairs : list of (a, b)
        Column indices a < b.
    dist_m : ndarray, shape (T, n_pairs)
        Distance over the scenario's axes (north/east for planar runs) [m].
    """
    P = run.pos_m[:, :, : run.n_axes]
    nv = run.n_vehicles
    pairs = [(a, b) for a in range(nv) for b in range(a + 1, nv)]
    if not pairs:
        return pairs, np.zeros((run.n_steps, 0))
    ia = np.array([a for a, _ in pairs])
    ib = np.array([b for _, b in pairs])
    return pairs, np.linalg.norm(P[:, ia] - P[:, ib], axis=2)


def emergency_intervals(
    mode_col: np.ndarray, t_s: np.ndarray, period_s: float, mask: np.ndarray | None = None
):
    """Intervals [(start_s, length_s)] where one vehicle's logic state is 1 (and ``mask``)."""
    out = []
    em = np.asarray(mode_col) == EMERGENCY
    if mask is not None:
        em &= np.asarray(mask, bool)
    k = 0
    while k < len(em):
        if em[k]:
            j = k
            while j < len(em) and em[j]:
                j += 1
            out.append((float(t_s[k]), float(t_s[j - 1] - t_s[k] + period_s)))
            k = j
        else:
            k += 1
    return out


def collision_pairs(run: RunData) -> list[tuple[int, int]]:
    """Pairs (by id) recorded as collided by the summary, or seen closer than the collision
    distance at the recorded control steps."""
    found = set()
    for pr in run.summary.get("collision_pairs", []) or []:
        try:
            found.add((int(pr[0]), int(pr[1])))
        except (TypeError, ValueError, IndexError):
            pass
    pairs, d = pairwise_separation(run)
    if pairs:
        hit = np.min(d, axis=0) < run.collision_distance_m
        for (a, b), h in zip(pairs, hit, strict=True):
            if h:
                found.add((run.ids[a], run.ids[b]))
    return sorted(found)


def _solve_samples(run: RunData) -> np.ndarray:
    ok = ~np.isin(run.reason, NOT_SOLVED_REASONS) & np.isfinite(run.solve_ms)
    return run.solve_ms[ok]


# ------------------------------------------------------------------------------------- figures


def _colors(n: int):
    return plt.cm.tab10(np.arange(n) % 10)


def _draw_obstacles(ax, obstacles) -> None:
    for ob in obstacles:
        ax.add_patch(
            Rectangle(
                (ob.min_m[1], ob.min_m[0]),
                ob.max_m[1] - ob.min_m[1],
                ob.max_m[0] - ob.min_m[0],
                color="0.35",
                alpha=0.6,
                zorder=1,
            )
        )
        ax.text(
            0.5 * (ob.min_m[1] + ob.max_m[1]),
            ob.max_m[0],
            ob.name,
            ha="center",
            va="bottom",
            fontsize=7,
            color="0.25",
            zorder=2,
        )


def _zone(ax, p, hw, color, **kw) -> Rectangle:
    r = Rectangle((p[1] - hw, p[0] - hw), 2 * hw, 2 * hw, fill=False, ec=color, **kw)
    ax.add_patch(r)
    return r


def _extent(run: RunData) -> tuple[float, float, float, float]:
    """(east_min, east_max, north_min, north_max) covering paths, zones and obstacles."""
    e = run.pos_m[:, :, 1].ravel()
    n = run.pos_m[:, :, 0].ravel()
    lo_e, hi_e = float(e.min()), float(e.max())
    lo_n, hi_n = float(n.min()), float(n.max())
    pad = 2 * run.half_width_m
    for ob in run.obstacles:
        lo_e, hi_e = min(lo_e, ob.min_m[1]), max(hi_e, ob.max_m[1])
        lo_n, hi_n = min(lo_n, ob.min_m[0]), max(hi_n, ob.max_m[0])
    return lo_e - pad, hi_e + pad, lo_n - pad, hi_n + pad


def _plan_axes(ax, run: RunData) -> None:
    """North-up plan view (east on x) covering the whole run, equal scales."""
    e0, e1, n0, n1 = _extent(run)
    ax.set_xlim(e0, e1)
    ax.set_ylim(n0, n1)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")


def plot_run_trajectories(run: RunData, path: Path, *, zone_every_s: float = 10.0) -> Path:
    """Top view (east right, north up): paths, starts (o), emergency positions (red x),
    protection zones (dotted boxes every ``zone_every_s`` and solid at the end), obstacles,
    the reference path and the slots at the end (+)."""
    fig, ax = plt.subplots(figsize=(8, 8))
    _draw_obstacles(ax, run.obstacles)
    colors = _colors(run.n_vehicles)
    hw = run.half_width_m
    every = max(1, int(round(zone_every_s / run.period_s)))
    for k, vid in enumerate(run.ids):
        p = run.pos_m[:, k]
        ax.plot(p[:, 1], p[:, 0], color=colors[k], lw=1.3, label=f"UAV {vid}", zorder=3)
        ax.plot(p[0, 1], p[0, 0], "o", color=colors[k], zorder=4)
        for s in range(0, run.n_steps, every):
            _zone(ax, p[s], hw, colors[k], ls=":", lw=0.6, alpha=0.7)
        _zone(ax, p[-1], hw, colors[k], lw=1.0)
        em = run.mode[:, k] == EMERGENCY
        if em.any():
            ax.plot(p[em, 1], p[em, 0], "x", color="red", ms=5, zorder=5)
    ref = run.reference_at(run.t_s)
    if ref is not None:
        ax.plot(ref[:, 1], ref[:, 0], "k--", lw=0.8, alpha=0.6, label="reference r(t)")
        if run.slots_m is not None:
            sl = ref[-1][None, :] + run.slots_m
            ax.plot(sl[:, 1], sl[:, 0], "k+", ms=11, mew=1.5, label="slots at end")
    if (run.mode == EMERGENCY).any():
        ax.plot([], [], "x", color="red", label="in emergency")
    _plan_axes(ax, run)
    ax.set_title(
        f"{run.name}: trajectories\nprotection zones (half-width {hw:.2f} m): dotted every "
        f"{every * run.period_s:g} s, solid at t = {run.t_s[-1]:.1f} s"
    )
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_separation(run: RunData, path: Path) -> Path:
    """Minimum pairwise separation against time, every pair faintly, the collision distance and
    twice the protection-zone half-width (see :func:`separation_figure`)."""
    fig = separation_figure(run)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def separation_figure(run: RunData):
    """The figure of :func:`plot_separation`; its line labelled "minimum over pairs" holds
    (t_s, min over pairs of the distance)."""
    pairs, d = pairwise_separation(run)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    if pairs:
        for j in range(len(pairs)):
            ax.plot(run.t_s, d[:, j], color="0.75", lw=0.6)
        dmin = d.min(axis=1)
        ax.plot(run.t_s, dmin, color="C0", lw=1.6, label="minimum over pairs")
        k = int(np.argmin(dmin))
        a, b = pairs[int(np.argmin(d[k]))]
        ax.plot(
            run.t_s[k],
            dmin[k],
            "v",
            color="C0",
            label=f"min {dmin[k]:.2f} m at t={run.t_s[k]:.1f} s (UAV {run.ids[a]}-{run.ids[b]})",
        )
        ax.plot([], [], color="0.75", lw=0.6, label="each pair")
        # the minimum curve fully visible; far-apart pairs are clipped
        ax.set_ylim(0, max(3.0 * run.half_width_m, 1.1 * float(dmin.max())))
    ax.axhline(run.collision_distance_m, color="red", lw=1.5, label="collision distance")
    ax.axhline(2 * run.half_width_m, color="orange", ls="--", lw=1.2, label="2 x zone half-width")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("separation [m]")
    coll = collision_pairs(run)
    verdict = f"COLLISION {coll}" if coll else "no collision"
    ax.set_title(f"{run.name}: pairwise separation (Euclidean, control steps), {verdict}")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


_REASON_STYLE = {
    "infeasible": ("|", "C1"),
    "timeout": ("|", "C4"),
    "solver_error": ("|", "k"),
    "bad_state": ("|", "C5"),
}


def plot_mode_timeline(run: RunData, path: Path) -> Path:
    """One row per vehicle: red bars while in emergency (logic state 1), ticks for the step
    outcomes that caused it (infeasible, time-out, solver error, bad state)."""
    nv = run.n_vehicles
    fig, ax = plt.subplots(figsize=(9, 1.0 + 0.45 * nv))
    t_end = float(run.t_s[-1] + run.period_s)
    seen = set()
    for k in range(nv):
        y = nv - 1 - k
        ax.broken_barh([(float(run.t_s[0]), t_end - run.t_s[0])], (y - 0.3, 0.6), color="#d8ecd8")
        # holds ordered by the dead-lock recovery are logic state 1 too, drawn apart
        hold = run.reason[:, k] == "recovery_hold"
        iv = emergency_intervals(run.mode[:, k], run.t_s, run.period_s, ~hold)
        if iv:
            ax.broken_barh(iv, (y - 0.3, 0.6), color="red", label=None)
        ivh = emergency_intervals(run.mode[:, k], run.t_s, run.period_s, hold)
        if ivh:
            ax.broken_barh(ivh, (y - 0.3, 0.6), color="#f0a0d0", label=None)
        for rsn, (mk, c) in _REASON_STYLE.items():
            hit = run.reason[:, k] == rsn
            if hit.any():
                ax.plot(run.t_s[hit], np.full(hit.sum(), y + 0.38), mk, color=c, ms=5)
                seen.add(rsn)
    ax.set_yticks(range(nv))
    labels = []
    for k, vid in enumerate(run.ids):
        hold = run.reason[:, k] == "recovery_hold"
        n_ev = len(emergency_intervals(run.mode[:, k], run.t_s, run.period_s, ~hold))
        labels.append(f"UAV {vid} ({n_ev} ev)")
    ax.set_yticklabels(labels[::-1])
    ax.set_xlim(run.t_s[0], t_end)
    ax.set_ylim(-0.7, nv - 0.2)
    ax.set_xlabel("t [s]")
    handles = [
        Rectangle((0, 0), 1, 1, color="#d8ecd8", label="nominal"),
        Rectangle((0, 0), 1, 1, color="red", label="emergency"),
        Rectangle((0, 0), 1, 1, color="#f0a0d0", label="recovery hold"),
    ]
    for rsn in sorted(seen):
        mk, c = _REASON_STYLE[rsn]
        handles.append(plt.Line2D([], [], ls="", marker=mk, color=c, label=rsn))
    ax.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.35 / (nv**0.3)),
        ncol=len(handles),
        fontsize=8,
        frameon=False,
    )
    total = sum(
        len(
            emergency_intervals(
                run.mode[:, k], run.t_s, run.period_s, run.reason[:, k] != "recovery_hold"
            )
        )
        for k in range(nv)
    )
    ax.set_title(f"{run.name}: logic state per vehicle ({total} emergency events)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_solve_times(run: RunData, path: Path) -> Path:
    """Histogram of the local-problem solve times, pooled over vehicles, with p50 and p95 and the
    deadline when known."""
    x = _solve_samples(run)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if x.size:
        p50, p95 = np.percentile(x, [50, 95])
        ax.hist(x, bins=min(60, max(10, int(np.sqrt(x.size)))), color="C0", alpha=0.8)
        ax.axvline(p50, color="k", lw=1.5, label=f"p50 {p50:.2f} ms")
        ax.axvline(p95, color="C1", lw=1.5, ls="--", label=f"p95 {p95:.2f} ms")
        ax.axvline(x.max(), color="0.5", lw=1.0, ls=":", label=f"max {x.max():.2f} ms")
        if run.time_limit_ms is not None and run.time_limit_ms <= 3 * x.max():
            ax.axvline(
                run.time_limit_ms, color="red", lw=1.5, label=f"deadline {run.time_limit_ms:g} ms"
            )
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no solves recorded", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("solve time [ms]")
    ax.set_ylabel("steps")
    dl = "" if run.time_limit_ms is None else f", deadline {run.time_limit_ms:g} ms"
    ax.set_title(f"{run.name}: local problem solve time ({x.size} solves, all vehicles{dl})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_animation(
    run: RunData,
    path: Path,
    *,
    max_frames: int = 80,
    fps: int = 10,
    trail_s: float = 8.0,
    dpi: int = 72,
) -> Path:
    """Animate the flight (top view): vehicles, their protection zones (red while in emergency),
    short trails, slots at the current time, obstacles.

    Sub-samples the steps to at most ``max_frames`` frames to keep rendering short. Writes a GIF
    (PillowWriter) for a ``.gif`` path, an MP4 for ``.mp4`` (needs ffmpeg on PATH).
    """
    path = Path(path)
    stride = max(1, math.ceil(run.n_steps / max_frames))
    frames = list(range(0, run.n_steps, stride))
    if frames[-1] != run.n_steps - 1:
        frames.append(run.n_steps - 1)
    trail = max(1, int(round(trail_s / run.period_s)))
    colors = _colors(run.n_vehicles)
    hw = run.half_width_m
    ref = run.reference_at(run.t_s)

    fig, ax = plt.subplots(figsize=(6, 6))
    _draw_obstacles(ax, run.obstacles)
    _plan_axes(ax, run)
    ax.grid(alpha=0.3)
    dots, trails, zones = [], [], []
    for k, vid in enumerate(run.ids):
        (tr,) = ax.plot([], [], color=colors[k], lw=1.0, alpha=0.7)
        (dt,) = ax.plot([], [], "o", color=colors[k], ms=4, label=f"UAV {vid}")
        zones.append(_zone(ax, run.pos_m[0, k], hw, colors[k], lw=1.0))
        dots.append(dt)
        trails.append(tr)
    (slot_art,) = ax.plot([], [], "k+", ms=9, label="slots")
    title = ax.set_title(f"{run.name}  t = 000.0 s   in emergency: 0")  # sized for the layout
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()

    def update(s: int):
        lo = max(0, s - trail)
        n_em = 0
        for k in range(run.n_vehicles):
            p = run.pos_m[s, k]
            dots[k].set_data([p[1]], [p[0]])
            trails[k].set_data(run.pos_m[lo : s + 1, k, 1], run.pos_m[lo : s + 1, k, 0])
            zones[k].set_xy((p[1] - hw, p[0] - hw))
            em = run.mode[s, k] == EMERGENCY
            n_em += int(em)
            zones[k].set_edgecolor("red" if em else colors[k])
            zones[k].set_linewidth(2.0 if em else 1.0)
        if ref is not None and run.slots_m is not None:
            sl = ref[s][None, :] + run.slots_m
            slot_art.set_data(sl[:, 1], sl[:, 0])
        title.set_text(f"{run.name}  t = {run.t_s[s]:5.1f} s   in emergency: {n_em}")
        return [*dots, *trails, *zones, slot_art, title]

    if path.suffix == ".mp4":
        writer = animation.FFMpegWriter(fps=fps)
    else:
        writer = animation.PillowWriter(fps=fps)
    # one draw per frame (FuncAnimation.save draws twice: draw_idle, then grab_frame)
    with writer.saving(fig, str(path), dpi):
        for s in frames:
            update(s)
            writer.grab_frame()
    plt.close(fig)
    return path


# -------------------------------------------------------------------------------------- report


def _fmt(v, unit: str = "", spec: str = ".2f") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:{spec}}{unit}"
    return f"{v}{unit}"


def _write_markdown(run: RunData, out_dir: Path, figures: list[Path]) -> Path:
    s = run.summary
    pairs, d = pairwise_separation(run)
    step_min = float(d.min()) if d.size else None
    coll = collision_pairs(run)
    ev = sum(
        len(emergency_intervals(run.mode[:, k], run.t_s, run.period_s))
        for k in range(run.n_vehicles)
    )
    x = _solve_samples(run)
    lines = [
        f"# Run report: {run.name}",
        "",
        f"Source: `{run.source}`; {run.n_vehicles} vehicles, {run.n_steps} steps of "
        f"{run.period_s:g} s ({run.n_steps * run.period_s:g} s).",
        "",
        "**" + (f"COLLISION between {coll}" if coll else "No collision") + "**",
        "",
        "| figure | value |",
        "|---|---|",
        f"| collisions (summary) | {_fmt(s.get('collisions'))} |",
        f"| collision pairs | {coll if coll else 'none'} |",
        f"| min separation, sub-steps (summary) | {_fmt(s.get('min_separation_m'), ' m')} |",
        f"| min separation, control steps | {_fmt(step_min, ' m')} |",
        f"| collision distance | {run.collision_distance_m:.3f} m |",
        f"| protection-zone half-width | {run.half_width_m:.3f} m |",
        f"| emergency events | {ev} ({int((run.mode == EMERGENCY).sum())} vehicle-steps) |",
        f"| time to formation | {_fmt(s.get('time_to_formation_s'), ' s', '.1f')} |",
        f"| obstacle intrusions | {_fmt(s.get('obstacle_intrusions'))} |",
    ]
    if x.size:
        p50, p95 = np.percentile(x, [50, 95])
        lines.append(f"| solve time p50 / p95 / max | {p50:.2f} / {p95:.2f} / {x.max():.2f} ms |")
    lines += [
        f"| deadline misses | {_fmt(s.get('deadline_misses'))} |",
        f"| deadlock recoveries | {_fmt(s.get('deadlock_recoveries'))} |",
        "",
        "## Figures",
        "",
    ]
    for f in figures:
        rel = f.name
        if f.suffix == ".png":
            lines += [f"![{f.stem}]({rel})", ""]
        else:
            lines += [f"- [{f.stem}]({rel})", ""]
    p = out_dir / "report.md"
    p.write_text("\n".join(lines) + "\n")
    return p


def make_report(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    animation: bool = True,
    *,
    max_frames: int = 80,
) -> list[Path]:
    """Load the run at ``run_dir`` and write its figures, animation and report.md to ``out_dir``
    (default: ``run_dir``).

    Returns
    -------
    list of Path
        trajectories.png, separation.png, modes.png, solve_times.png, the animation
        (flight.gif, and flight.mp4 when ffmpeg is available) and report.md, in that order.

    Raises
    ------
    RunDirError
        If the run cannot be loaded.
    """
    run = load_run(run_dir)
    return report_run(
        run, Path(out_dir) if out_dir is not None else Path(run_dir), animation, max_frames
    )


def report_run(run: RunData, out: Path, animation: bool = True, max_frames: int = 80) -> list[Path]:
    """:func:`make_report` for an already loaded run."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    figs = [
        plot_run_trajectories(run, out / "trajectories.png"),
        plot_separation(run, out / "separation.png"),
        plot_mode_timeline(run, out / "modes.png"),
        plot_solve_times(run, out / "solve_times.png"),
    ]
    log.info("figures in %.2f s", time.perf_counter() - t0)
    if animation:
        t0 = time.perf_counter()
        figs.append(write_animation(run, out / "flight.gif", max_frames=max_frames))
        if shutil.which("ffmpeg"):
            figs.append(write_animation(run, out / "flight.mp4", max_frames=2 * max_frames))
        log.info("animation in %.2f s", time.perf_counter() - t0)
    figs.append(_write_markdown(run, out, figs))
    return figs
