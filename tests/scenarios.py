"""Small scenarios for scheme and team tests, built from the paper preset's physics in metres.

Each builder returns a validated Scenario; geometry is given in metres in the team frame.
"""

from __future__ import annotations

import copy
import tomllib

from companion.config import DEFAULT_CONFIG, Scenario, parse_scenario

FT = 0.3048


def base_dict() -> dict:
    """The paper preset converted to a metres document (physics identical)."""
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d = copy.deepcopy(d)
    d["length_unit"] = "m"
    for k in ("v_emergency", "a_emergency", "emergency_box"):
        d["limits"][k] *= FT
    d["protection"]["collision_distance"] *= FT
    d["protection"]["min_separation"] *= FT
    for k in ("d_min", "d_safe"):
        d["rhc"][k] *= FT
    d["model"]["altitude"] *= FT
    d["sim"]["formation_tolerance"] *= FT
    d["obstacles"] = []
    return d


def build(
    starts: list[list[float]],
    targets: list[list[float]],
    velocities: list[list[float]] | None = None,
    *,
    name: str = "test",
    duration_s: float = 30.0,
    obstacles: list[tuple[list[float], list[float]]] = (),
    rhc: dict | None = None,
    sim: dict | None = None,
) -> Scenario:
    """Vehicles from ``starts`` to fixed ``targets`` (a static formation at the origin)."""
    d = base_dict()
    d["name"] = name
    d["formation"] = {
        "reference_start": [0.0, 0.0],
        "reference_velocity": [0.0, 0.0],
        "slots": [list(t) for t in targets],
    }
    velocities = velocities or [[0.0, 0.0]] * len(starts)
    d["vehicles"] = [
        {"id": k + 1, "position": list(p), "velocity": list(v)}
        for k, (p, v) in enumerate(zip(starts, velocities, strict=True))
    ]
    d["obstacles"] = [{"min": list(lo), "max": list(hi)} for lo, hi in obstacles]
    d["sim"]["duration_s"] = duration_s
    d["sim"]["formation_hold_s"] = 1.0
    d["sim"]["formation_tolerance"] = 0.3
    if rhc:
        d["rhc"].update(rhc)
    if sim:
        d["sim"].update(sim)
    return parse_scenario(d, f"<{name}>")
