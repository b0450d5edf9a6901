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
"""

from __future__ import annotations

import numpy as np

from companion.config import Scenario
from companion.sets import SetsDesign

__all__ = [
    "UnsafeScenarioError",
    "preflight",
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
    s = scenario
    n = s.model.dimensions
    problems = []
    half = 0.5 * s.protection.collision_distance_m
    for v in s.vehicles:
        p = v.position_m[:n]
        for ob in s.obstacles:
            if np.all(p > ob.min_m[:n] - half) and np.all(p < ob.max_m[:n] + half):
                problems.append(f"vehicle {v.id} starts inside obstacle {ob.name!r}")
        ratio = float(np.max(design.xi_v.H @ v.velocity_m_s[:n] / design.xi_v.h))
        if ratio > 1.0 + 1e-9:
            problems.append(
                f"vehicle {v.id} starts at {np.linalg.norm(v.velocity_m_s[:n]):.2f} m/s, outside "
                f"Xi_v (speed bound {design.xi_v.box_bound_m_s[0]:.2f} m/s per axis)"
            )
    sep = 2.0 * design.zone.half_width_m
    ids = [v.id for v in s.vehicles]
    for a, b, d in slot_separation_violations(s, sep - 1e-9):
        problems.append(
            f"slots of vehicles {ids[a]} and {ids[b]} are {d:.2f} m apart, closer than the "
            f"protection-zone separation {sep:.2f} m"
        )
    if problems:
        raise UnsafeScenarioError(f"{s.source}: cannot start safely: " + "; ".join(problems))
