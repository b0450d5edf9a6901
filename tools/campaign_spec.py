"""What a Monte-Carlo campaign is: a base scenario, randomization ranges, plant presets, runs,
duration and seed (:class:`CampaignSpec`), read from a campaign TOML file or built in code.

A campaign file (``formation montecarlo --campaign FILE``)::

    name = "geometry_only"            # optional (default: the file's stem)
    description = "..."               # optional
    base = "../paper_six_uav.toml"    # optional, relative to this file; default: the embedded
                                      # paper scenario
    runs = 100
    seed = 0
    duration_s = 20.0                 # optional (default: the base's sim.duration_s)
    plants = ["ideal", "arducopter-4.5"]  # optional: fly every run once per plant preset

    [randomize]                       # every field of companion.randomize.RandomizeOptions
    wind_gust = 0.0                   # a range: [lo, hi], or one number for a fixed value
    peer_loss = [0.0, 0.2]
    half_width = "auto"               # the optional fields: a number, or "auto" (None)

Lengths are in the **base file's units** (``length_unit``), like the scenario file itself, and
their keys drop the unit suffix as scenario keys do (``half_width`` for ``half_width_m``,
``wind_gust`` for ``wind_gust_m_s2``, ``position_noise`` for ``position_noise_m``); every
other key is the dataclass field's name (``route_turn_deg``, ``inner_loop_tau_s``). A key left
out keeps the dataclass default (SI). Errors name the file, the key and what was expected, as
scenario errors do (:class:`companion.config.ConfigError`).

Run ``k`` for plant preset ``P`` is the base randomized with run ``k``'s seed
(:func:`randomized_scenario`) with ``[plant] preset = P`` set in its TOML document before it
is validated: the presets fly the very same geometry, gusts, noise, peer delay and loss
(paired comparison), each with its own identified inner-loop lag (:func:`with_plant`).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import (
    DEFAULT_CONFIG,
    ConfigError,
    Scenario,
    _Reader,
    load_scenario,
    parse_scenario,
)
from companion.randomize import SHAPES, RandomizeOptions, randomize

__all__ = [
    "CampaignSpec",
    "load_campaign",
    "options_from_table",
    "run_seed_sequence",
    "randomized_scenario",
    "with_plant",
    "RANDOMIZE_KEYS",
]

# the parsed base of the campaign a process is flying (workers parse it once, not per run)
_BASES: dict[str, Scenario] = {}

SPEC_FORMAT = 1  # bump when a run's scenario for the same parameters changes meaning

# RandomizeOptions field -> (campaign key, kind, is a length, check)
#   kind: num | opt (number or "auto" = None) | range | irange | shapes | choice
#   check: nonneg | positive | unit (in [0, 1]) | any
RANDOMIZE_KEYS: dict[str, tuple[str, str, bool, str]] = {
    "half_width_m": ("half_width", "opt", True, "positive"),
    "start_margin_m": ("start_margin", "num", True, "nonneg"),
    "start_pad_m": ("start_pad", "opt", True, "nonneg"),
    "heading_spread_deg": ("heading_spread_deg", "num", False, "nonneg"),
    "speed_fraction": ("speed_fraction", "range", False, "nonneg"),
    "route_turn_deg": ("route_turn_deg", "range", False, "any"),
    "route_speed_scale": ("route_speed_scale", "range", False, "nonneg"),
    "route_speed_cap": ("route_speed_cap", "num", False, "positive"),
    "route_duration_s": ("route_duration_s", "opt", False, "positive"),
    "shapes": ("shapes", "shapes", False, "any"),
    "slot_spacing_scale": ("slot_spacing_scale", "range", False, "positive"),
    "slot_jitter": ("slot_jitter", "num", False, "nonneg"),
    "slot_margin_m": ("slot_margin", "num", True, "nonneg"),
    "slot_assignment": ("slot_assignment", "choice", False, "any"),
    "n_obstacles": ("n_obstacles", "irange", False, "nonneg"),
    "obstacle_size_frac": ("obstacle_size_frac", "range", False, "positive"),
    "obstacle_along_frac": ("obstacle_along_frac", "range", False, "any"),
    "obstacle_cross_frac": ("obstacle_cross_frac", "num", False, "nonneg"),
    "obstacle_clearance_m": ("obstacle_clearance", "opt", True, "nonneg"),
    "obstacle_clear_time_s": ("obstacle_clear_time_s", "num", False, "nonneg"),
    "wind_gust_m_s2": ("wind_gust", "range", True, "nonneg"),
    "inner_loop_tau_s": ("inner_loop_tau_s", "range", False, "nonneg"),
    "position_noise_m": ("position_noise", "range", True, "nonneg"),
    "velocity_noise_m_s": ("velocity_noise", "range", True, "nonneg"),
    "peer_delay_steps": ("peer_delay_steps", "irange", False, "nonneg"),
    "peer_loss": ("peer_loss", "range", False, "unit"),
}


def _si(x: float, scale: float) -> float:
    """File units -> SI. Rounded to 15 significant digits: a metre value written in feet to
    full precision (0.5 m = 1.6404199475065615 ft) comes back as the metre value, not one ulp
    off, so that a campaign file can restate a default exactly."""
    return float(f"{x * scale:.15g}") if scale != 1.0 else float(x)


class _CampaignReader(_Reader):
    """companion.config's table reader plus the shapes a campaign file needs."""

    def _check(self, key: str, v: float, check: str) -> None:
        if check == "nonneg" and v < 0:
            raise self.fail(key, "numbers >= 0", v)
        if check == "positive" and v <= 0:
            raise self.fail(key, "numbers > 0", v)
        if check == "unit" and not 0.0 <= v <= 1.0:
            raise self.fail(key, "numbers in [0, 1]", v)

    def range_(self, key: str, default: Any, check: str, integer: bool = False) -> tuple:
        v = self._get(key, default)
        what = "an integer" if integer else "a number"
        expected = f"[lo, hi] with lo <= hi, or {what} for a fixed value"
        if not isinstance(v, list):
            v = [v, v]
        ok_type = (
            (lambda e: isinstance(e, int)) if integer else (lambda e: isinstance(e, int | float))
        )
        if len(v) != 2 or any(isinstance(e, bool) or not ok_type(e) for e in v):
            raise self.fail(key, expected, self.table.get(key))
        if not integer and not all(math.isfinite(e) for e in v):
            raise self.fail(key, expected + " (finite)", self.table.get(key))
        if not v[0] <= v[1]:
            raise self.fail(key, expected, self.table.get(key))
        for e in v:
            self._check(key, e, check)
        return (int(v[0]), int(v[1])) if integer else (float(v[0]), float(v[1]))

    def optional(self, key: str, default: Any, check: str) -> float | None:
        v = self._get(key, default)
        if v is None or v == "auto":
            return None
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(key, 'a number or "auto"', v)
        self._check(key, float(v), check)
        return float(v)

    def string_list(self, key: str, default: Any, choices: tuple[str, ...] | None) -> tuple:
        v = self._get(key, default)
        if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
            raise self.fail(key, "a list of strings", v)
        if choices is not None:
            bad = [e for e in v if e not in choices]
            if bad or not v:
                raise self.fail(key, "a non-empty list of " + ", ".join(map(repr, choices)), v)
        return tuple(v)


def options_from_table(table: dict, src: str, unit_scale: float) -> RandomizeOptions:
    """``[randomize]`` (file units) -> :class:`RandomizeOptions` (SI).

    Parameters
    ----------
    table : dict
        The parsed ``[randomize]`` table; missing keys keep the dataclass defaults.
    src : str
        File name for messages.
    unit_scale : float
        Metres per length unit of the base scenario (``Scenario.unit_scale``).
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: randomize: expected a table, got {table!r}")
    r = _CampaignReader(src, table, "randomize.")
    defaults = RandomizeOptions()
    kw: dict[str, Any] = {}
    for name, (key, kind, length, check) in RANDOMIZE_KEYS.items():
        if key not in table:
            continue  # the dataclass default, in SI: never converted
        d = getattr(defaults, name)
        if kind == "num":
            v = r.number(key, d, nonneg=check == "nonneg", positive=check == "positive")
        elif kind == "opt":
            v = r.optional(key, d, check)
        elif kind == "range":
            v = r.range_(key, d, check)
        elif kind == "irange":
            v = r.range_(key, d, check, integer=True)
        elif kind == "shapes":
            v = r.string_list(key, list(d), SHAPES)
        else:  # choice
            v = r.string(key, d, choices=("nearest", "random"))
        if length and v is not None:
            v = tuple(_si(e, unit_scale) for e in v) if isinstance(v, tuple) else _si(v, unit_scale)
        kw[name] = v
    r.finish()
    return RandomizeOptions(**kw)


# ---------------------------------------------------------------------------------- the runs


def run_seed_sequence(seed: int, k: int) -> np.random.SeedSequence:
    """The seed sequence of run ``k`` of a campaign seeded ``seed`` (independent of the others,
    of the plant preset and of the number or kind of workers)."""
    return np.random.SeedSequence(entropy=seed, spawn_key=(k,))


def randomized_scenario(
    base: Scenario, seed: int, k: int, options: RandomizeOptions | None = None
) -> Scenario:
    """Run ``k``'s scenario: ``randomize`` with run ``k``'s generator, named ``<base>_mc<k>``."""
    rng = np.random.default_rng(run_seed_sequence(seed, k))
    s = randomize(base, rng, options)
    name = f"{base.name}_mc{k}"
    return replace(s, name=name, source=f"{base.source}#mc{seed}/{k}", raw={**s.raw, "name": name})


def with_plant(scenario: Scenario, preset: str) -> Scenario:
    """``scenario`` with ``[plant] preset = <preset>`` in its TOML document, validated again by
    ``parse_scenario`` (so an unknown preset is the scenario loader's ConfigError).

    The preset brings its own identified inner-loop lag: the randomized ``[model]
    inner_loop_tau_s`` is dropped, since the loader lets that older key override the preset's
    lag. Gusts and sensor noise (environment, zero in the presets) stay as randomized."""
    base_name, _, k = scenario.name.rpartition("_mc")
    name = f"{base_name}_{preset}_mc{k}" if base_name else f"{scenario.name}_{preset}"
    raw = {**copy.deepcopy(scenario.raw), "plant": {"preset": preset}, "name": name}
    if isinstance(raw.get("model"), dict):
        raw["model"].pop("inner_loop_tau_s", None)
    return replace(parse_scenario(raw, scenario.source), name=name)


@dataclass(frozen=True)
class CampaignSpec:
    """Everything that decides a campaign's runs. Workers receive this and a run index, never a
    scenario: they rebuild run k's scenario from (base document, options, seed, k, preset).

    Attributes
    ----------
    base_raw : dict
        The base scenario's TOML document (``Scenario.raw``), in its own units.
    base_source : str
        Where the base came from (messages only; not part of the identity).
    options : RandomizeOptions
        SI; ``route_duration_s`` already set from ``duration_s`` when that was None.
    runs : int
        Runs per plant preset (not part of the identity: a campaign can be extended).
    seed : int
    duration_s : float or None
        Flight time per run; None: the base's ``sim.duration_s``.
    plants : tuple of str
        Plant presets to sweep; empty: fly the base's plant as it is.
    name, source : str
        The campaign's name and file (messages only).
    fly_id : str or None
        Identity of a non-default flight function (``run_campaign(fly=...)``), so that two
        variants never share one results table.
    """

    base_raw: dict
    base_source: str
    options: RandomizeOptions
    runs: int
    seed: int
    duration_s: float | None = None
    plants: tuple[str, ...] = ()
    name: str = "campaign"
    source: str = "<campaign>"
    fly_id: str | None = None
    _fingerprint: str = field(default="", repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ValueError(f"runs: expected >= 1, got {self.runs}")
        if self.duration_s is not None and self.options.route_duration_s is None:
            opts = replace(self.options, route_duration_s=float(self.duration_s))
            object.__setattr__(self, "options", opts)
        text = json.dumps(self.identity(), sort_keys=True, default=str)
        object.__setattr__(self, "_fingerprint", hashlib.sha256(text.encode()).hexdigest())

    @classmethod
    def from_scenario(cls, base: Scenario, runs: int, seed: int, **kw: Any) -> CampaignSpec:
        """A campaign of ``base`` (which must carry its ``raw`` document)."""
        kw.setdefault("options", RandomizeOptions())
        if kw["options"] is None:
            kw["options"] = RandomizeOptions()
        kw.setdefault("name", base.name)
        return cls(base_raw=base.raw, base_source=base.source, runs=runs, seed=seed, **kw)

    def base(self) -> Scenario:
        """The validated base scenario (parsed once per process and campaign)."""
        s = _BASES.get(self._fingerprint)
        if s is None:
            s = parse_scenario(copy.deepcopy(self.base_raw), self.base_source)
            _BASES.clear()  # a worker flies one campaign at a time: keep one
            _BASES[self._fingerprint] = s
        return s

    @property
    def presets(self) -> tuple[str, ...]:
        """The plant keys of the runs: the presets, or ``("",)`` for the base's own plant."""
        return self.plants or ("",)

    def scenario(self, preset: str, k: int) -> Scenario:
        """Run ``k``'s scenario for plant ``preset`` ("" = the base's plant)."""
        s = randomized_scenario(self.base(), self.seed, k, self.options)
        return with_plant(s, preset) if preset else s

    def identity(self) -> dict:
        """The parameters that decide every run's result (JSON-able): a results table made with
        another identity is another campaign."""
        return {
            "format": SPEC_FORMAT,
            # an empty array of tables is the same as none (as scenario_toml writes it)
            "base": {k: v for k, v in self.base_raw.items() if v != []},
            "randomize": asdict(self.options),
            "seed": self.seed,
            "duration_s": self.duration_s,
            "plants": list(self.plants),
            "fly": self.fly_id,
        }

    def fingerprint(self) -> str:
        """SHA-256 of :meth:`identity`."""
        return self._fingerprint

    def to_json(self) -> dict:
        """What the results table keeps to rebuild the aggregate (``--report``)."""
        return {
            **self.identity(),
            "runs": self.runs,
            "name": self.name,
            "source": self.source,
            "base_source": self.base_source,
        }

    @classmethod
    def from_json(cls, d: dict) -> CampaignSpec:
        opts = {k: tuple(v) if isinstance(v, list) else v for k, v in d["randomize"].items()}
        return cls(
            base_raw=d["base"],
            base_source=d["base_source"],
            options=RandomizeOptions(**opts),
            runs=d["runs"],
            seed=d["seed"],
            duration_s=d["duration_s"],
            plants=tuple(d["plants"]),
            name=d["name"],
            source=d["source"],
            fly_id=d["fly"],
        )


def load_campaign(
    path: str | Path,
    *,
    base: str | Path | None = None,
    runs: int | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
) -> CampaignSpec:
    """Read and validate a campaign file; the keyword arguments (command-line flags) override
    the file's values.

    Raises
    ------
    ConfigError
        Naming the file, the key and what was expected (or the base scenario's own error).
    """
    p = Path(path)
    src = str(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"{src}: cannot read file ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{src}: not valid TOML: {e}") from None
    top = _CampaignReader(src, data, "")
    name = top.string("name", p.stem)
    top.string("description", "")
    base_key = top.string("base", "")
    n_runs = top.integer("runs", 20, lo=1)
    sd = top.integer("seed", 0, lo=0)
    dur = top._get("duration_s", None)
    if dur is not None:
        dur = top.number("duration_s", None, positive=True)
    plants = top.string_list("plants", [], None)
    for k, pr in enumerate(plants):
        if not pr:
            raise top.fail(f"plants[{k}]", "a non-empty preset name", pr)
    if len(set(plants)) != len(plants):
        raise top.fail("plants", "distinct preset names", list(plants))
    rand = top._get("randomize", {})
    top.finish()

    if base is not None:
        base_path = Path(base)
    elif base_key:
        base_path = Path(base_key) if Path(base_key).is_absolute() else p.parent / base_key
        if not base_path.is_file():
            raise ConfigError(
                f"{src}: base: expected a scenario file, got {base_key!r} (looked for {base_path})"
            )
    else:
        base_path = DEFAULT_CONFIG
    scenario = load_scenario(base_path)
    options = options_from_table(rand, src, scenario.unit_scale)
    spec = CampaignSpec(
        base_raw=scenario.raw,
        base_source=scenario.source,
        options=options,
        runs=runs if runs is not None else n_runs,
        seed=seed if seed is not None else sd,
        duration_s=duration_s if duration_s is not None else dur,
        plants=plants,
        name=name,
        source=src,
    )
    check_plants(spec, src)
    return spec


def check_plants(spec: CampaignSpec, src: str) -> None:
    """Refuse a preset the scenario loader does not accept, before any run flies."""
    base = spec.base()
    for k, preset in enumerate(spec.plants):
        try:
            with_plant(base, preset)
        except ConfigError as e:
            raise ConfigError(
                f"{src}: plants[{k}]: expected a plant preset that the scenario accepts as "
                f"[plant] preset, got {preset!r} ({e})"
            ) from None
