"""Pre-flight checks: a scenario that cannot start safely is refused before anything flies.

Refused, each with a message naming the vehicles or slots:

* a vehicle that starts inside an obstacle (the box enlarged by half the collision distance);
* formation slots closer than the protection-zone separation 2 hw (infinity norm, (16a)): the
  formation itself would violate the constraints of P_i(t) and could never be reached;
* a start speed outside Xi_v: the emergency stop is not guaranteed from it (16c).

Vehicles closer than the collision distance are refused when the config is loaded
(companion/config.py). Starts inside each other's protection zones are allowed: the scheme
handles them with emergency stops (Section V, Fig. 2b) and the tests fly such starts.
Pure: scenario and design in, an exception or nothing out.

Those checks are made on the *configured* starts. A real vehicle starts where it stands, so
:func:`start_position_report` compares an autopilot's measured team-frame position with its
configured start (``formation companion --check`` and ``formation launch --fleet``):

* horizontal distance from the start at most :func:`start_limits` ``max_offset_m`` = min(hw,
  (s_min - d_c) / 2), hw the protection-zone half-width, s_min the closest pair of configured
  starts, d_c the collision distance. The run-up from where a vehicle stands to its start is
  flown without collision avoidance (the scheme only starts at t0): two vehicles each off by
  less than (s_min - d_c) / 2 towards each other stay more than d_c apart where they take off
  and on their run-up (both run up at the same rate, so their relative position stays within
  2 x offset of the configured one). hw is the scale at which the scheme tolerates a vehicle
  not being where it is planned (an emergency stop stays inside its zone); farther than that,
  the configured start geometry that the checks above passed says nothing about this start.
* on the ground (disarmed), team-frame altitude within ``max_ground_alt_error_m`` = min(5 m,
  half the flight height) of 0: the team origin is on the ground of the field, so a vehicle on
  the ground reads about 0 there, give or take its GNSS/baro origin error (a few metres). The
  companion takes off to the config's altitude in the team frame: an error of half the flight
  height would halve the real height above ground (or put it underground).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.config import Scenario
from companion.sets import SetsDesign

__all__ = [
    "GNSS_ALT_TOLERANCE_M",
    "StartLimits",
    "StartReport",
    "UnsafeScenarioError",
    "preflight",
    "start_limits",
    "start_position_report",
    "start_separation_violations",
    "slot_separation_violations",
]


class UnsafeScenarioError(ValueError):
    """The scenario cannot start safely; the message names the vehicles or slots."""


def _inf_dists(p: np.ndarray) -> np.ndarray:
    """Pairwise infinity-norm distances of points (N, k) -> (N, N), inf on the diagonal."""
    d = np.max(np.abs(p[:, None, :] - p[None, :, :]), axis=2)
    np.fill_diagonal(d, np.inf)
    return d


def start_separation_violations(
    scenario: Scenario, min_distance_m: float
) -> list[tuple[int, int, float]]:
    """Pairs of vehicle ids whose starts are closer than ``min_distance_m`` (infinity norm over
    the scenario's axes), with their distance."""
    n = scenario.model.dimensions
    p = np.array([v.position_m[:n] for v in scenario.vehicles])
    d = _inf_dists(p)
    out = []
    for a in range(len(p)):
        for b in range(a + 1, len(p)):
            if d[a, b] < min_distance_m:
                out.append((scenario.vehicles[a].id, scenario.vehicles[b].id, float(d[a, b])))
    return out


def slot_separation_violations(
    scenario: Scenario, min_distance_m: float
) -> list[tuple[int, int, float]]:
    """Pairs of slot indices closer than ``min_distance_m`` (infinity norm)."""
    n = scenario.model.dimensions
    d = _inf_dists(np.asarray(scenario.formation.slots_m)[:, :n])
    return [
        (a, b, float(d[a, b]))
        for a in range(len(d))
        for b in range(a + 1, len(d))
        if d[a, b] < min_distance_m
    ]


def preflight(scenario: Scenario, design: SetsDesign) -> None:
    """Raise :class:`UnsafeScenarioError` if ``scenario`` cannot start safely (module doc)."""
    from companion.robust_design import design_robust_cached

    s = scenario
    n = s.model.dimensions
    problems = []
    half = 0.5 * s.protection.collision_distance_m
    robust = design_robust_cached(s, design)
    for v in s.vehicles:
        p = v.position_m[:n]
        for ob in s.obstacles:
            if np.all(p > ob.min_m[:n] - half) and np.all(p < ob.max_m[:n] + half):
                problems.append(f"vehicle {v.id} starts inside obstacle {ob.name!r}")
        if robust.active:  # the robust (16c) rows, the vehicle starting at rest in its loop
            rest = np.zeros(robust.xi_H_half.shape[1])
            rest[:n] = v.velocity_m_s[:n]
            ratio = float(np.max(np.abs(robust.xi_H_half @ rest)))
            bound = robust.nominal_speed_at_rest_m_s()
        else:
            ratio = float(np.max(design.xi_v.H @ v.velocity_m_s[:n] / design.xi_v.h))
            bound = float(design.xi_v.box_bound_m_s[0])
        if ratio > 1.0 + 1e-9:
            problems.append(
                f"vehicle {v.id} starts at {np.linalg.norm(v.velocity_m_s[:n]):.2f} m/s, outside "
                f"Xi_v (speed bound {bound:.2f} m/s per axis)"
            )
    sep = 2.0 * (robust.zone_half_width_m if robust.active else design.zone.half_width_m)
    ids = [v.id for v in s.vehicles]
    for a, b, d in slot_separation_violations(s, sep - 1e-9):
        problems.append(
            f"slots of vehicles {ids[a]} and {ids[b]} are {d:.2f} m apart, closer than the "
            f"protection-zone separation {sep:.2f} m"
        )
    if problems:
        raise UnsafeScenarioError(f"{s.source}: cannot start safely: " + "; ".join(problems))


# ---------------------------------------------------------------------------------------------
# measured start positions (module doc)
# ---------------------------------------------------------------------------------------------
GNSS_ALT_TOLERANCE_M = 5.0  # GNSS vertical origin error of a converged receiver, a few metres


@dataclass(frozen=True)
class StartLimits:
    """How far a measured start may be from the configured one (module doc)."""

    max_offset_m: float  # horizontal distance from the configured start [m]
    offset_why: str  # which bound set it, in words
    max_ground_alt_error_m: float  # |team-frame altitude| of a vehicle on the ground [m]
    alt_why: str


@dataclass(frozen=True)
class StartReport:
    """Result of :func:`start_position_report`: ``lines`` in ``--check``'s format."""

    ok: bool
    lines: tuple[str, ...]
    offset_m: float  # horizontal distance from the configured start [m]
    limits: StartLimits


def start_limits(
    scenario: Scenario, design: SetsDesign, vehicle_id: int, max_offset_m: float | None = None
) -> StartLimits:
    """The limits for vehicle ``vehicle_id``; ``max_offset_m`` may only tighten the offset."""
    hw = float(design.zone.half_width_m)
    dc = scenario.protection.collision_distance_m
    p = np.array([v.position_m[:2] for v in scenario.vehicles])
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    np.fill_diagonal(d, np.inf)
    s_min = float(np.min(d))
    pair = 0.5 * (s_min - dc) if math.isfinite(s_min) else math.inf
    if pair < hw:
        off, why = (
            pair,
            (
                f"half of the closest start spacing {s_min:.2f} m minus the collision distance "
                f"{dc:.2f} m"
            ),
        )
    else:
        off, why = hw, "the protection-zone half-width"
    if max_offset_m is not None and max_offset_m < off:
        off, why = float(max_offset_m), "the fleet file's preflight.max_start_offset_m"
    v = next(v for v in scenario.vehicles if v.id == vehicle_id)
    height = -float(v.position_m[2])
    if height > 0 and 0.5 * height < GNSS_ALT_TOLERANCE_M:
        alt, alt_why = 0.5 * height, f"half the flight height {height:.2f} m"
    else:
        alt, alt_why = GNSS_ALT_TOLERANCE_M, "the GNSS/baro origin tolerance"
    return StartLimits(off, why, alt, alt_why)


def start_position_report(
    scenario: Scenario,
    design: SetsDesign,
    vehicle_id: int,
    pos_ned_m: np.ndarray,
    *,
    on_ground: bool,
    max_offset_m: float | None = None,
) -> StartReport:
    """Compare vehicle ``vehicle_id``'s measured team-frame position ``pos_ned_m`` (3,) [m]
    with its configured start (module doc). The altitude is checked only ``on_ground``."""
    lim = start_limits(scenario, design, vehicle_id, max_offset_m)
    v = next(v for v in scenario.vehicles if v.id == vehicle_id)
    pos = np.asarray(pos_ned_m, dtype=float).reshape(3)
    if not np.all(np.isfinite(pos)):
        bad = f"FAIL vehicle {vehicle_id}: team-frame position {pos.tolist()} is not finite"
        return StartReport(False, (bad,), math.nan, lim)
    start = np.asarray(v.position_m[:2], dtype=float)
    off = float(np.linalg.norm(pos[:2] - start))
    lines = []
    ok = off <= lim.max_offset_m
    where = (
        f"at north {pos[0]:.2f} east {pos[1]:.2f} m, configured start north {start[0]:.2f} "
        f"east {start[1]:.2f} m"
    )
    if ok:
        lines.append(
            f"ok   vehicle {vehicle_id} is {_dist(off)} from its configured start ({where}; "
            f"limit {lim.max_offset_m:.2f} m)"
        )
    else:
        lines.append(
            f"FAIL vehicle {vehicle_id} is {_dist(off)} from its configured start ({where}), "
            f"more than the limit {lim.max_offset_m:.2f} m ({lim.offset_why}): move it to its "
            "start, or check the config's [team_frame] and the GNSS fix"
        )
    alt = -float(pos[2])
    if on_ground:
        good = abs(alt) <= lim.max_ground_alt_error_m
        ok &= good
        if good:
            lines.append(
                f"ok   vehicle {vehicle_id} on the ground at team-frame altitude {alt:.2f} m "
                f"(limit +-{lim.max_ground_alt_error_m:.2f} m)"
            )
        else:
            side = "underground" if alt < 0 else "above the team origin"
            lines.append(
                f"FAIL vehicle {vehicle_id} on the ground reads team-frame altitude {alt:.2f} m "
                f"({abs(alt):.1f} m {side}), more than +-{lim.max_ground_alt_error_m:.2f} m "
                f"({lim.alt_why}): the origin altitude is wrong (config [team_frame] alt_m vs "
                "the autopilot's home/EKF origin altitude)"
            )
    else:
        lines.append(f"info vehicle {vehicle_id} is armed: ground altitude not checked")
    return StartReport(ok, tuple(lines), off, lim)


def _dist(m: float) -> str:
    return f"{m / 1000:.1f} km" if m >= 10_000 else f"{m:.2f} m"
