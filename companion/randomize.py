"""Seeded scenario randomization for Monte-Carlo campaigns (issue 4, "Campaigns and reports").

:func:`randomize` draws, from one ``numpy.random.Generator``, a new scenario around a base one:

- starts: positions in a region around the base starts, every pair at least
  ``2 * half_width + start_margin`` apart in the infinity norm (the protection zones of
  (16a)(16b) are boxes, so two starts that far apart have disjoint zones);
- headings: initial velocities within ``heading_spread_deg`` of the route direction, speeds a
  fraction of the largest speed that is both nominal (2) and inside Xi_v (7);
- formation: the route (reference velocity) turned and sped up or slowed down, and a slot
  layout (the base one, triangle, line, wedge, column or echelon) scaled, turned with the route and
  jittered, every pair of slots at least ``2 * half_width + slot_margin`` apart (infinity norm);
- obstacles: axis-aligned boxes near the route, clear of every start, of the slots during the
  first ``obstacle_clear_time_s`` and of each other;
- disturbances: wind gusts, an inner-loop lag the controller does not model, sensor noise, peer
  delay and loss (:class:`companion.config.SimConfig`, ``ModelConfig.inner_loop_tau_s``).

The scenario is assembled as a TOML document in the base file's units (``Scenario.raw``) and
validated by :func:`companion.config.parse_scenario`, so the returned scenario is exactly what
:func:`scenario_toml` writes out: a campaign's run can be flown again with ``formation sim``.

Pure: no I/O, no clock; the same generator state gives the same scenario.
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from companion.config import Scenario, parse_scenario
from companion.preflight import (  # noqa: F401 (re-exported: the geometry rules)
    _inf_dists,
    slot_separation_violations,
    start_separation_violations,
)

log = logging.getLogger(__name__)

__all__ = [
    "RandomizeOptions",
    "RandomizeError",
    "randomize",
    "zone_design",
    "start_separation_violations",
    "slot_separation_violations",
    "scenario_toml",
    "SHAPES",
]

SHAPES = ("base", "triangle", "line", "wedge", "column", "echelon")


class RandomizeError(ValueError):
    """The options cannot produce a valid scenario from this base (e.g. no room for starts)."""


@dataclass(frozen=True)
class RandomizeOptions:
    """Ranges of "the default randomization". A range ``(lo, hi)`` is drawn uniformly; give
    ``(x, x)`` to fix a value. Lengths in metres, SI throughout.

    Attributes
    ----------
    half_width_m : float or None
        Protection-zone half-width; None: from :func:`companion.sets.design_sets` of the base.
    start_margin_m : float
        Start separation beyond twice the half-width (infinity norm).
    start_pad_m : float or None
        Start region = bounding box of the base starts grown by this on every side (planar
        axes); None: ``2 * half_width``. Grown further when the vehicles do not fit.
    heading_spread_deg : float
        Initial velocity direction within this of the route direction.
    speed_fraction : (float, float)
        Initial speed as a fraction of min(nominal speed (2), Xi_v box bound (7)).
    route_turn_deg : (float, float)
        Turn of the route (reference velocity and slot layout) about the down axis.
    route_speed_scale : (float, float)
        Scale of the reference speed, capped at ``route_speed_cap`` of the speed bound.
    route_speed_cap : float
    route_duration_s : float or None
        Flight time over which obstacles are spread along the route; None: the base duration.
    shapes : tuple of str
        Slot layouts drawn from (see ``SHAPES``).
    slot_spacing_scale : (float, float)
        Slot spacing as a multiple of max(base slot spacing, 2 half-width + slot_margin).
    slot_jitter : float
        Slot perturbation, uniform within +-this fraction of the spacing per axis.
    slot_margin_m : float
    slot_assignment : str
        "nearest": the assignment of least total squared start-to-slot distance (at t = 0;
        such an assignment has no crossing paths); "random": a random permutation.
    n_obstacles : (int, int)
        Inclusive range of the obstacle count.
    obstacle_size_frac : (float, float)
        Box side as a fraction of the slot spacing.
    obstacle_along_frac : (float, float)
        Box centre along the route, as a fraction of the route length.
    obstacle_cross_frac : float
        Box centre across the route within +-this times (formation half-breadth + spacing).
    obstacle_clearance_m : float or None
        Boxes keep this far (infinity norm) from starts and early slots; None: 2 half-width +
        start_margin.
    obstacle_clear_time_s : float
    wind_gust_m_s2, inner_loop_tau_s, position_noise_m, velocity_noise_m_s, peer_loss : (float,
        float)
    peer_delay_steps : (int, int)
        Inclusive.
    """

    half_width_m: float | None = None
    start_margin_m: float = 0.5
    start_pad_m: float | None = None
    heading_spread_deg: float = 30.0
    speed_fraction: tuple[float, float] = (0.3, 0.9)
    route_turn_deg: tuple[float, float] = (-30.0, 30.0)
    route_speed_scale: tuple[float, float] = (0.7, 1.3)
    route_speed_cap: float = 0.8
    route_duration_s: float | None = None
    shapes: tuple[str, ...] = SHAPES
    slot_spacing_scale: tuple[float, float] = (1.0, 1.4)
    slot_jitter: float = 0.15
    slot_margin_m: float = 0.5
    slot_assignment: str = "nearest"
    n_obstacles: tuple[int, int] = (0, 3)
    obstacle_size_frac: tuple[float, float] = (0.3, 0.8)
    obstacle_along_frac: tuple[float, float] = (0.2, 0.8)
    obstacle_cross_frac: float = 1.0
    obstacle_clearance_m: float | None = None
    obstacle_clear_time_s: float = 5.0
    wind_gust_m_s2: tuple[float, float] = (0.0, 0.05)
    inner_loop_tau_s: tuple[float, float] = (0.0, 0.1)
    position_noise_m: tuple[float, float] = (0.0, 0.05)
    velocity_noise_m_s: tuple[float, float] = (0.0, 0.02)
    peer_delay_steps: tuple[int, int] = (0, 1)
    peer_loss: tuple[float, float] = (0.0, 0.1)

    def __post_init__(self) -> None:
        bad = [s for s in self.shapes if s not in SHAPES]
        if bad or not self.shapes:
            raise ValueError(f"RandomizeOptions.shapes: expected some of {SHAPES}, got {bad}")
        if self.slot_assignment not in ("nearest", "random"):
            raise ValueError(
                f"RandomizeOptions.slot_assignment: expected 'nearest' or 'random', "
                f"got {self.slot_assignment!r}"
            )
        for name in (
            "speed_fraction",
            "route_turn_deg",
            "route_speed_scale",
            "slot_spacing_scale",
            "n_obstacles",
            "obstacle_size_frac",
            "obstacle_along_frac",
            "wind_gust_m_s2",
            "inner_loop_tau_s",
            "position_noise_m",
            "velocity_noise_m_s",
            "peer_delay_steps",
            "peer_loss",
        ):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"RandomizeOptions.{name}: expected lo <= hi, got {(lo, hi)}")


# ------------------------------------------------------------------------------ geometry rules


def zone_design(base: Scenario) -> tuple[float, float]:
    """(protection half-width [m], speed bound [m/s]) for ``base``.

    The speed bound is min(nominal speed v_er / beta (2), Xi_v box bound (7)). Both come from
    :func:`companion.sets.design_sets`; if that cannot run, a conservative bound from the config:
    ``r_er + v_er Ts + a_er Ts^2 / 2 + d_coll / 2 + d_min_sep / 2`` and the nominal speed.
    """
    try:
        from companion.sets import design_sets

        d = design_sets(base)
        hw = float(d.zone.half_width_m)
        vb = float(min(base.limits.v_nominal_m_s, float(np.min(d.xi_v.box_bound_m_s))))
        return hw, vb
    except Exception as e:  # noqa: BLE001 - fall back to the conservative closed form
        log.warning("design_sets unavailable (%s): conservative protection zone", e)
    lim, ts = base.limits, base.model.period_s
    hw = (
        lim.emergency_box_m
        + lim.v_emergency_m_s * ts
        + 0.5 * lim.a_emergency_m_s2 * ts**2
        + 0.5 * base.protection.collision_distance_m
        + 0.5 * base.protection.min_separation_m
    )
    return float(hw), float(lim.v_nominal_m_s)


# ------------------------------------------------------------------------------------ drawing


def _u(rng: np.random.Generator, r: tuple[float, float]) -> float:
    lo, hi = float(r[0]), float(r[1])
    return lo if lo == hi else float(rng.uniform(lo, hi))


def _i(rng: np.random.Generator, r: tuple[int, int]) -> int:
    return int(rng.integers(int(r[0]), int(r[1]) + 1))


def _rot(theta: float) -> np.ndarray:
    """Rotation about down in the (north, east) plane: positive turns north towards east."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _template(shape: str, n: int) -> np.ndarray:
    """Unit-spacing layout (n, 2) in route coordinates (along, right), before centring."""
    k = np.arange(n, dtype=float)
    if shape == "line":
        return np.column_stack([np.zeros(n), k])
    if shape == "column":
        return np.column_stack([-k, np.zeros(n)])
    if shape == "echelon":
        return np.column_stack([-k, k])
    if shape == "wedge":
        pts = [(0.0, 0.0)]
        j = 1
        while len(pts) < n:
            pts.append((-j, -j))
            if len(pts) < n:
                pts.append((-j, j))
            j += 1
        return np.array(pts)
    if shape == "triangle":  # filled, apex ahead: rows of 1, 2, 3, ...
        pts = []
        r = 0
        while len(pts) < n:
            for i in range(r + 1):
                pts.append((-r, i - r / 2))
            r += 1
        return np.array(pts[:n])
    raise ValueError(shape)


def _sample_starts(
    rng: np.random.Generator,
    centre: np.ndarray,
    half_ext: np.ndarray,
    n_vehicles: int,
    min_sep: float,
) -> np.ndarray:
    """Sequential rejection sampling in a box; grows the box until the vehicles fit."""
    half = half_ext.copy()
    for _grow in range(30):
        for _restart in range(10):
            pts: list[np.ndarray] = []
            for _ in range(n_vehicles):
                for _try in range(200):
                    p = centre + rng.uniform(-half, half)
                    if all(np.max(np.abs(p - q)) >= min_sep for q in pts):
                        pts.append(p)
                        break
                else:
                    break
            if len(pts) == n_vehicles:
                return np.array(pts)
        half = half * 1.25
    raise RandomizeError(f"no room for {n_vehicles} starts {min_sep:.2f} m apart")


def _box_hits_points(lo: np.ndarray, hi: np.ndarray, pts: np.ndarray, clear: float) -> bool:
    return bool(np.any(np.all((pts > lo - clear) & (pts < hi + clear), axis=1)))


# ------------------------------------------------------------------------------------ the draw


def randomize(
    base: Scenario, rng: np.random.Generator, opts: RandomizeOptions | None = None
) -> Scenario:
    """A randomized scenario around ``base`` (see the module docstring for what is drawn).

    Parameters
    ----------
    base : Scenario
        Must come from :func:`companion.config.load_scenario` / ``parse_scenario`` (its
        ``raw`` document is the template of the new one).
    rng : numpy.random.Generator
        The only source of randomness; the same state gives the same scenario.
    opts : RandomizeOptions, optional
        Defaults to ``RandomizeOptions()``, "the default randomization".

    Returns
    -------
    Scenario
        Validated by ``parse_scenario``; ``raw`` is its TOML document in the base's units,
        ``source`` is ``"<base source>#randomized"``.

    Raises
    ------
    RandomizeError
        If the starts cannot be placed.
    """
    o = opts if opts is not None else RandomizeOptions()
    if not base.raw:
        raise RandomizeError(f"{base.source}: base scenario has no raw document to build on")
    n = base.model.dimensions
    nv = base.n_vehicles
    L = base.unit_scale
    hw, v_bound = zone_design(base)
    if o.half_width_m is not None:
        hw = float(o.half_width_m)
    start_sep = 2.0 * hw + o.start_margin_m
    slot_sep = 2.0 * hw + o.slot_margin_m

    # -- route: reference velocity turned and scaled; unit vectors along and right of it
    ref0 = np.asarray(base.formation.reference_start_m, float)
    refv = np.asarray(base.formation.reference_velocity_m_s, float).copy()
    turn = math.radians(_u(rng, o.route_turn_deg))
    speed_scale = _u(rng, o.route_speed_scale)
    R = _rot(turn)
    refv[:2] = R @ refv[:2] * speed_scale
    sp = float(np.linalg.norm(refv[:n]))
    cap = o.route_speed_cap * v_bound
    if sp > cap:
        refv[:n] *= cap / sp
        sp = cap
    base_dir = np.asarray(base.formation.reference_velocity_m_s[:2], float)
    if np.linalg.norm(base_dir) > 1e-9:
        along = R @ (base_dir / np.linalg.norm(base_dir))
    else:
        along = R @ np.array([1.0, 0.0])
    right = np.array([-along[1], along[0]])  # along north -> right is east
    to_ne = np.column_stack([along, right])  # (along, right) -> (north, east)

    # -- formation shape
    shape = o.shapes[int(rng.integers(len(o.shapes)))]
    base_slots = np.asarray(base.formation.slots_m, float)
    base_min = float(np.min(_inf_dists(base_slots[:, :n]))) if nv > 1 else slot_sep
    spacing = max(base_min, slot_sep) * _u(rng, o.slot_spacing_scale)
    centroid = base_slots.mean(axis=0)
    if shape == "base":
        rel = base_slots[:, :2] - centroid[:2]
        rel = (R @ rel.T).T * (spacing / max(base_min, 1e-9))
    else:
        t = _template(shape, nv)
        t = t - t.mean(axis=0)
        rel = (to_ne @ t.T).T * spacing
    rel = rel + rng.uniform(-o.slot_jitter, o.slot_jitter, rel.shape) * spacing
    dmin = float(np.min(_inf_dists(rel))) if nv > 1 else np.inf
    if dmin < slot_sep:  # the turn or the jitter brought two slots too close: spread out
        rel = rel * (slot_sep / dmin) * (1.0 + 1e-6)
    slots = np.zeros((nv, 3))
    slots[:, :2] = centroid[:2] + rel
    if n == 3:
        slots[:, 2] = base_slots[:, 2]

    # -- starts
    p0 = np.array([v.position_m for v in base.vehicles], float)
    pad = o.start_pad_m if o.start_pad_m is not None else 2.0 * hw
    lo_b, hi_b = p0[:, :n].min(axis=0), p0[:, :n].max(axis=0)
    centre = 0.5 * (lo_b + hi_b)
    half_ext = 0.5 * (hi_b - lo_b) + pad
    if n == 3:
        half_ext[2] = max(half_ext[2], 0.0)
    need = math.sqrt(3.0 * nv) * start_sep  # leave room: area >= 3 N sep^2
    area = float(np.prod(2 * half_ext[:2]))
    if area < need**2:
        half_ext[:2] *= need / math.sqrt(max(area, 1e-12))
    starts_n = _sample_starts(rng, centre, half_ext, nv, start_sep)
    starts = p0.copy()
    starts[:, :n] = starts_n
    # -- headings
    vels = np.zeros((nv, 3))
    head0 = math.atan2(along[1], along[0])
    for k in range(nv):
        h = head0 + math.radians(rng.uniform(-o.heading_spread_deg, o.heading_spread_deg))
        s = _u(rng, o.speed_fraction) * v_bound
        vels[k, :2] = s * np.array([math.cos(h), math.sin(h)])
    # -- slot assignment
    if o.slot_assignment == "random":
        perm = rng.permutation(nv)
    else:  # least total squared distance from the starts to the slots at t = 0: no crossings
        goal0 = ref0[None, :2] + slots[:, :2]
        cost = np.sum((starts[:, None, :2] - goal0[None, :, :]) ** 2, axis=2)
        _, perm = linear_sum_assignment(cost)
    slots = slots[perm]

    # -- obstacles
    clear = o.obstacle_clearance_m if o.obstacle_clearance_m is not None else start_sep
    dur = o.route_duration_s if o.route_duration_s is not None else base.sim.duration_s
    route_len = max(sp * dur, 4.0 * spacing)
    breadth = float(np.max(np.abs(rel @ right))) + spacing
    ts = base.model.period_s
    t_clear = np.arange(0.0, o.obstacle_clear_time_s + 1e-9, ts)
    early = ref0[None, None, :2] + np.outer(t_clear, refv[:2])[:, None, :] + slots[None, :, :2]
    early = early.reshape(-1, 2)
    keep_clear = np.vstack([starts[:, :2], early])
    form_centre = ref0[:2] + centroid[:2]
    boxes: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(_i(rng, o.n_obstacles)):
        for _try in range(100):
            a = _u(rng, o.obstacle_along_frac) * route_len
            c = rng.uniform(-1.0, 1.0) * o.obstacle_cross_frac * breadth
            ctr = form_centre + a * along + c * right
            size = np.array([_u(rng, o.obstacle_size_frac), _u(rng, o.obstacle_size_frac)])
            lo, hi = ctr - 0.5 * size * spacing, ctr + 0.5 * size * spacing
            if _box_hits_points(lo, hi, keep_clear, clear):
                continue
            gap = start_sep
            if any(np.all((lo < bh + gap) & (hi > bl - gap)) for bl, bh in boxes):
                continue
            boxes.append((lo, hi))
            break

    # -- disturbances
    sim = {
        "seed": int(rng.integers(0, 2**31 - 1)),
        "wind_gust": _u(rng, o.wind_gust_m_s2) / L,
        "position_noise": _u(rng, o.position_noise_m) / L,
        "velocity_noise": _u(rng, o.velocity_noise_m_s) / L,
        "peer_delay_steps": _i(rng, o.peer_delay_steps),
        "peer_loss": _u(rng, o.peer_loss),
    }
    tau = _u(rng, o.inner_loop_tau_s)

    # -- the TOML document, in the base file's units
    def vec(p: np.ndarray) -> list[float]:
        return [float(x) / L for x in p[:n]]

    raw = copy.deepcopy(base.raw)
    raw["name"] = f"{base.name}_randomized"
    raw["description"] = (
        f"randomized from {base.name}: shape {shape}, route turn {math.degrees(turn):.1f} deg, "
        f"{len(boxes)} obstacles"
    )
    raw.setdefault("model", {})["inner_loop_tau_s"] = tau
    form = raw.setdefault("formation", {})
    form["reference_velocity"] = vec(refv)
    form["slots"] = [vec(s) for s in slots]
    old_v = raw.get("vehicles", [])
    raw["vehicles"] = []
    for k, v in enumerate(base.vehicles):
        tbl = dict(old_v[k]) if k < len(old_v) and isinstance(old_v[k], dict) else {}
        tbl.update({"id": v.id, "position": vec(starts[k]), "velocity": vec(vels[k])})
        raw["vehicles"].append(tbl)
    obs = []
    for k, (lo, hi) in enumerate(boxes):
        if n == 3:
            lo3 = np.array([lo[0], lo[1], -1e4])
            hi3 = np.array([hi[0], hi[1], 1e4])
        else:
            lo3, hi3 = np.array([lo[0], lo[1]]), np.array([hi[0], hi[1]])
        obs.append(
            {
                "name": f"box{k + 1}",
                "min": [float(x) / L for x in lo3],
                "max": [float(x) / L for x in hi3],
            }
        )
    raw["obstacles"] = obs
    raw.setdefault("sim", {}).update(sim)

    src = f"{base.source}#randomized"
    out = parse_scenario(raw, src)
    bad = start_separation_violations(out, start_sep - 1e-6)
    if bad:  # cannot happen by construction; a named failure rather than a silent bad start
        raise RandomizeError(f"{src}: starts too close after validation: {bad}")
    return replace(out, source=src)


# --------------------------------------------------------------------------------- TOML output


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write {v} to TOML")
        return repr(v)
    if isinstance(v, str):
        esc = v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return f'"{esc}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


def scenario_toml(scenario: Scenario) -> str:
    """The scenario's ``raw`` document as TOML text (``load_scenario`` reads it back to the same
    scenario). Supports the shapes configs use: scalars, arrays, tables, arrays of tables."""
    raw = scenario.raw
    lines = [f"# {scenario.name}: written by companion.randomize.scenario_toml"]
    tables, arrays = [], []
    for k, v in raw.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            arrays.append((k, v))
        elif isinstance(v, list) and not v and k in ("obstacles", "vehicles"):
            continue  # an empty array of tables is the same as none
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, tbl in tables:
        lines += ["", f"[{_toml_key(k)}]"]
        for kk, vv in tbl.items():
            if isinstance(vv, dict):
                raise TypeError(f"nested table {k}.{kk} not supported")
            lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
    for k, rows in arrays:
        for row in rows:
            lines += ["", f"[[{_toml_key(k)}]]"]
            for kk, vv in row.items():
                lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
    return "\n".join(lines) + "\n"
