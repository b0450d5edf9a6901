"""Small bases for report / randomize / montecarlo tests: the paper preset (feet, as in the
file) cut down to a few vehicles, with a generous solver time limit so that no step times out
(a time-out depends on the machine's load and would make runs differ between repetitions)."""

from __future__ import annotations

import copy
import tomllib

from companion.config import DEFAULT_CONFIG, Scenario, parse_scenario


def small_base(n_vehicles: int = 3, duration_s: float = 2.0, name: str = "small") -> Scenario:
    d = copy.deepcopy(tomllib.loads(DEFAULT_CONFIG.read_text()))
    d["name"] = name
    d["vehicles"] = d["vehicles"][:n_vehicles]
    d["formation"]["slots"] = d["formation"]["slots"][:n_vehicles]
    d["obstacles"] = []
    d["rhc"]["time_limit_s"] = 5.0
    d["sim"]["duration_s"] = duration_s
    return parse_scenario(d, f"<{name}>")
