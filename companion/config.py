"""Scenario configuration: TOML -> validated frozen dataclasses, SI units and local NED inside.

The file may be written in feet (``length_unit = "ft"``, the paper's preset) or metres; every
length, speed and acceleration is converted once here. Angles and times are never converted.
Positions are ``[north, east, down]`` in the team frame [m]; a planar scenario (``dimensions =
2``) may give 2-vector positions, and the down coordinate then comes from ``altitude``.

Any problem raises :class:`ConfigError` whose message names the file, the key and what was
expected, in one line, e.g.::

    configs/x.toml: limits.alpha: expected a number >= 1, got 0.5
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ConfigError",
    "Scenario",
    "ModelConfig",
    "Limits",
    "EmergencyWeights",
    "ProtectionConfig",
    "RhcConfig",
    "FormationConfig",
    "VehicleConfig",
    "Obstacle",
    "TeamFrame",
    "SimConfig",
    "PlantConfig",
    "BeliefConfig",
    "plant_presets",
    "IDENTIFIED_BELIEFS",
    "load_scenario",
    "parse_scenario",
    "DEFAULT_CONFIG",
    "FT",
]

FT = 0.3048  # [m per ft], exact
STOP_LEAD_MAX_S = 2.0  # [model] stop_lead_s's upper bound (companion.robust_design)
_LENGTH_UNITS = {"m": 1.0, "ft": FT}

# The embedded default config (the paper's Section VI) ships inside the package's data dir so that
# `formation sim` works from any directory; configs/ holds the same file for users to copy.
DEFAULT_CONFIG = Path(__file__).resolve().parent / "data" / "paper_six_uav.toml"


class ConfigError(ValueError):
    """A config file that cannot be used. The message names file, key and expectation."""


def _frozen_array(values: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.array(values, dtype=float)
    if shape is not None:
        a = a.reshape(shape)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class ModelConfig:
    """Model (1): sampling period and axes; plant-only inner-loop lag."""

    period_s: float
    dimensions: int  # 2 planar (north, east), 3 full NED
    inner_loop_tau_s: float = 0.0  # plant lag used by sim/SITL (0 = ideal double integrator)


@dataclass(frozen=True)
class PlantConfig:
    """What sim and SITL fly: the truth (``[plant]``), SI.

    ``preset`` names an identified stack (:func:`plant_presets`), every other field overrides
    it. ``delay_s`` dead time of the command; ``tau_s`` first-order lag of the achieved
    acceleration; ``jerk_limit_m_s3`` rate limit of the command (0 = none); ``drag_per_s``
    linear drag; ``accel_limit_m_s2`` lean cap (inf = none); ``wind_gust_m_s2`` standard
    deviation of the gust acceleration, correlated over ``wind_tau_s`` (0: a new draw every
    period); ``position_noise_m``, ``velocity_noise_m_s`` standard deviations of the
    autopilot's state noise; ``model_error_m_s2`` the preset's identified residual (what a
    belief model of delay, lag and drag gets wrong, as a bound on the acceleration);
    ``nav_velocity_error_m_s`` / ``nav_velocity_error_east_m_s`` / ``nav_velocity_error_tau_s``
    the north and east std and the time constant of the velocity error of the stack's own
    state estimate, which its loops regulate (PX4's EKF2 on SIH, :mod:`companion.plant`; the
    key ``nav_velocity_error`` sets both axes unless ``nav_velocity_error_east`` is given);
    ``nav_position_error_m`` / ``nav_position_error_tau_s`` its smooth position error (not in
    the belief: the companion regulates the estimate); ``nav_error_shared`` the fraction of
    both errors' variance common to every vehicle; ``nav_accel_underread_s`` /
    ``nav_accel_underread_east_s`` / ``nav_accel_underread_tau_s`` the estimate's transient
    under-read of the true acceleration (north and east gain, kernel scale)."""

    preset: str = "ideal"
    delay_s: float = 0.0
    tau_s: float = 0.0
    jerk_limit_m_s3: float = 0.0
    drag_per_s: float = 0.0
    accel_limit_m_s2: float = math.inf
    wind_gust_m_s2: float = 0.0
    wind_tau_s: float = 0.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    model_error_m_s2: float = 0.0
    nav_velocity_error_m_s: float = 0.0
    nav_velocity_error_east_m_s: float = 0.0
    nav_velocity_error_tau_s: float = 0.0
    nav_position_error_m: float = 0.0
    nav_position_error_tau_s: float = 0.0
    nav_error_shared: float = 0.0
    nav_accel_underread_s: float = 0.0
    nav_accel_underread_east_s: float = 0.0
    nav_accel_underread_tau_s: float = 3.0


@dataclass(frozen=True)
class BeliefConfig:
    """What the controller assumes (``[model]``): the inner loop it plans with and the
    disturbances its constraints are tightened for, SI. By default the plant itself
    (``[model] plant = "same"``); ``kappa_sigma`` is how many standard deviations of a Gaussian
    term the tightening covers."""

    plant: str = "same"
    delay_s: float = 0.0
    tau_s: float = 0.0
    drag_per_s: float = 0.0
    wind_gust_m_s2: float = 0.0
    wind_tau_s: float = 0.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    model_error_m_s2: float = 0.0
    # the stack's estimate error (PlantConfig; from the plant, the larger of its two axes); the
    # tightening takes what it moves the velocity in one period as a white acceleration on top
    # of model_error (robust_design)
    nav_velocity_error_m_s: float = 0.0
    nav_velocity_error_tau_s: float = 0.0
    kappa_sigma: float = 3.0
    # drag law fed forward, c1 v + c2 |v_h| v_h at the velocity target, on every acceleration
    # sent (companion/setpoints.py); the rest of the belief is the stack *with* it
    drag_ff_per_s: float = 0.0
    drag_ff_quad_per_m: float = 0.0
    # the emergency stop's reference ahead of the vehicle, r_e = p + lead v [s]; None: derived
    # (companion.robust_design.choose_stop_lead; the paper's design keeps 0)
    stop_lead_s: float | None = None

    @property
    def ideal(self) -> bool:
        return (
            self.delay_s == self.tau_s == self.drag_per_s == self.wind_gust_m_s2 == 0.0
            and self.position_noise_m == self.velocity_noise_m_s == self.model_error_m_s2 == 0.0
            and self.nav_velocity_error_m_s == 0.0
        )


def plant_presets() -> dict[str, dict[str, float]]:
    """Identified plant presets (name -> PlantConfig field values, SI).

    "ideal" is the paper's double integrator. The identified stacks come from
    :mod:`companion.plant` (fits of ../shared/stack_responses, see docs/plants.md)."""
    presets: dict[str, dict[str, float]] = {"ideal": {}}
    try:
        from companion import plant as _plant  # identified stacks, if present
    except ImportError:
        return presets
    fields = set(PlantConfig.__dataclass_fields__) - {"preset"}
    for name, params in getattr(_plant, "PRESETS", {}).items():
        values = {k: float(getattr(params, k)) for k in fields if hasattr(params, k)}
        presets[name] = values
    return presets


@dataclass(frozen=True)
class Limits:
    """Emergency limits (3), emergency region (8), and the nominal scaling (2)."""

    v_emergency_m_s: float
    a_emergency_m_s2: float
    emergency_box_m: float  # half-width of X_p^ER: |p - p(t_e)|_inf <= this (8)
    alpha: float  # nominal acceleration limit = a_emergency / alpha (2)
    beta: float  # nominal speed limit = v_emergency / beta (2)

    @property
    def v_nominal_m_s(self) -> float:
        return self.v_emergency_m_s / self.beta

    @property
    def a_nominal_m_s2(self) -> float:
        return self.a_emergency_m_s2 / self.alpha


@dataclass(frozen=True)
class EmergencyWeights:
    """LQR weights of the emergency controller (4): Q = diag(q_pos, q_vel) per axis, R = r I."""

    q_pos: float
    q_vel: float
    r: float


@dataclass(frozen=True)
class ProtectionConfig:
    """Vehicle size and extra separation used to size protection zones (Section V, Fig. 2)."""

    collision_distance_m: float  # two vehicles closer than this (Euclidean) have collided
    min_separation_m: float = 0.0  # optional extra separation kept even during emergency stops


@dataclass(frozen=True)
class RhcConfig:
    """Local problem P_i(t) (16), (19)-(22) and the graph (12)."""

    horizon: int
    d_min_m: float  # (12) arcs to vehicles within this distance
    max_neighbours: int  # at most this many nearest neighbours; 0 = no limit
    line_of_sight: bool  # drop arcs whose line of sight crosses an obstacle
    d_safe_m: float  # (19)
    rho: float  # (22) slack weight
    time_limit_s: float  # solver wall-time limit per step
    w_formation_keeping: float  # 1-norm weight on relative slot errors to neighbours
    w_formation_flying: float  # 1-norm weight on own slot error vs the moving reference
    w_terminal: float  # weight on the terminal slot error (joining)
    w_input: float  # 1-norm input effort
    right_of_way: bool = True
    hybrid_speed_relaxation: bool = False
    mip_rel_gap: float = 1e-4
    peer_timeout_s: float = 1.0  # a peer not heard of for longer is a worst-case obstacle
    deadlock_recovery: bool = True  # Section IV cases ii, iii: companion/recovery.py
    deadlock_window_s: float = 4.0  # no progress for this long = stuck
    deadlock_progress_m: float = 0.3  # ... "progress" = slot error reduced by at least this
    deadlock_turn_timeout_s: float = 20.0  # longest turn of one vehicle in a recovery
    xi_v_plan_margin: float = 0.0  # planned speeds inside (1 - margin) Xi_v (local_problem.py)
    # a neighbour's predicted box may reach this far into an obstacle margin (rounded peer data)
    neighbour_obstacle_tolerance_m: float = 0.01
    # P_i(t) with the braking terminal set next to obstacles (recursive feasibility,
    # companion/local_problem_terminal.py, docs/LIVENESS.md section 4)
    terminal_set: bool = True


@dataclass(frozen=True)
class FormationConfig:
    """Moving formation: reference r(t) = start + velocity t, slot s_i relative to it [m, NED]."""

    reference_start_m: np.ndarray  # (3,)
    reference_velocity_m_s: np.ndarray  # (3,)
    slots_m: np.ndarray  # (n_vehicles, 3), in vehicle order

    def reference_at(self, t_s: float) -> np.ndarray:
        """Formation reference position r(t), shape (3,)."""
        return self.reference_start_m + self.reference_velocity_m_s * t_s


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle: system id (1..255) and initial state in the team frame."""

    id: int
    position_m: np.ndarray  # (3,) NED
    velocity_m_s: np.ndarray  # (3,) NED


@dataclass(frozen=True)
class Obstacle:
    """Axis-aligned box obstacle [m, NED]; planar scenarios use only north/east."""

    min_m: np.ndarray  # (3,)
    max_m: np.ndarray  # (3,)
    name: str = ""


@dataclass(frozen=True)
class TeamFrame:
    """Geodetic origin of the team frame (always degrees and metres AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class SimConfig:
    """Simulation knobs (in-process sim, SITL); every random draw is seeded."""

    duration_s: float
    seed: int = 0
    formation_tolerance_m: float = 0.5  # every slot error within this ...
    formation_hold_s: float = 2.0  # ... for at least this long = "in formation"
    wind_gust_m_s2: float = 0.0  # std of a random acceleration disturbance
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    peer_delay_steps: int = 0
    peer_loss: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A whole scenario. ``source`` is the file it came from (for messages and caching)."""

    name: str
    source: str
    length_unit: str
    model: ModelConfig
    limits: Limits
    emergency: EmergencyWeights
    protection: ProtectionConfig
    rhc: RhcConfig
    formation: FormationConfig
    vehicles: tuple[VehicleConfig, ...]
    obstacles: tuple[Obstacle, ...]
    team_frame: TeamFrame
    sim: SimConfig
    description: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)
    plant: PlantConfig = field(default_factory=PlantConfig)
    belief: BeliefConfig = field(default_factory=BeliefConfig)

    @property
    def n_vehicles(self) -> int:
        return len(self.vehicles)

    @property
    def unit_scale(self) -> float:
        """Metres per file length unit (for printing figures in the file's units)."""
        return _LENGTH_UNITS[self.length_unit]


# ----------------------------------------------------------------------------------- validation


class _Reader:
    """Reads one TOML table, remembering which keys were consumed to reject unknown ones."""

    def __init__(self, src: str, table: dict, prefix: str):
        self.src, self.table, self.prefix = src, table, prefix
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def fail(self, key: str, expected: str, got: Any = None) -> ConfigError:
        tail = "" if got is None else f", got {got!r}"
        return ConfigError(f"{self.src}: {self._key(key)}: expected {expected}{tail}")

    def _get(self, key: str, default: Any) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is _REQUIRED:
                raise ConfigError(f"{self.src}: {self._key(key)}: missing (required)")
            return default
        return self.table[key]

    def number(
        self,
        key: str,
        default: Any = None,
        *,
        positive: bool = False,
        nonneg: bool = False,
        at_least: float | None = None,
        at_most: float | None = None,
    ) -> float:
        v = self._get(key, default)
        if v is None and key not in self.table:
            return None  # an optional key that is absent (default None)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(key, "a number", v)
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(key, "a finite number", v)
        if positive and v <= 0:
            raise self.fail(key, "a number > 0", v)
        if nonneg and v < 0:
            raise self.fail(key, "a number >= 0", v)
        if at_least is not None and v < at_least:
            raise self.fail(key, f"a number >= {at_least:g}", v)
        if at_most is not None and v > at_most:
            raise self.fail(key, f"a number <= {at_most:g}", v)
        return v

    def integer(
        self, key: str, default: Any = None, *, lo: int | None = None, hi: int | None = None
    ):
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, "an integer", v)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            lo_s = "-inf" if lo is None else lo
            hi_s = "inf" if hi is None else hi
            rng = f"an integer in [{lo_s}, {hi_s}]"
            raise self.fail(key, rng, v)
        return v

    def boolean(self, key: str, default: Any = None) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, "true or false", v)
        return v

    def string(self, key: str, default: Any = None, choices: tuple[str, ...] | None = None) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise self.fail(key, "a string", v)
        if choices is not None and v not in choices:
            raise self.fail(key, "one of " + ", ".join(repr(c) for c in choices), v)
        return v

    def vector(self, key: str, sizes: tuple[int, ...], default: Any = None) -> list[float]:
        v = self._get(key, default)
        what = " or ".join(f"a list of {n} numbers" for n in sizes)
        if not isinstance(v, list) or len(v) not in sizes:
            raise self.fail(key, what, v)
        for e in v:
            if isinstance(e, bool) or not isinstance(e, int | float) or not math.isfinite(e):
                raise self.fail(key, what + " (finite)", v)
        return [float(e) for e in v]

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            known = ", ".join(sorted(self.used))
            raise ConfigError(
                f"{self.src}: {self._key(unknown[0])}: unknown key (known keys here: {known})"
            )


_REQUIRED = object()


def _sub(src: str, top: _Reader, key: str, required: bool = True) -> _Reader:
    default = _REQUIRED if required else {}
    v = top._get(key, default)
    if not isinstance(v, dict):
        raise top.fail(key, "a table", v)
    return _Reader(src, v, f"{key}.")


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario file.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or fails validation.
    """
    p = Path(path)
    src = str(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{src}: cannot read file ({e.strerror or e})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{src}: not valid TOML: {e}") from None
    return parse_scenario(data, src)


def parse_scenario(data: dict, src: str = "<config>") -> Scenario:
    """Validate a parsed TOML document (see :func:`load_scenario`)."""
    top = _Reader(src, data, "")
    unit = top.string("length_unit", "m", choices=tuple(_LENGTH_UNITS))
    L = _LENGTH_UNITS[unit]
    name = top.string("name", Path(src).stem)
    description = top.string("description", "")

    r = _sub(src, top, "model")
    period = r.number("period_s", _REQUIRED, positive=True, at_most=10.0)
    dims = r.integer("dimensions", 2, lo=2, hi=3)
    legacy_tau = r.number("inner_loop_tau_s", None, nonneg=True)
    altitude = r.number("altitude", 10.0 / L) * L  # planar flight height above origin
    belief_raw = {
        "plant": r.string("plant", "same"),
        "delay_s": r.number("delay_s", None, nonneg=True, at_most=10.0),
        "tau_s": r.number("tau_s", None, nonneg=True, at_most=10.0),
        "drag_per_s": r.number("drag_per_s", None, nonneg=True, at_most=100.0),
        "wind_gust_m_s2": _scaled(r.number("wind_gust", None, nonneg=True), L),
        "wind_tau_s": r.number("wind_tau_s", None, nonneg=True),
        "position_noise_m": _scaled(r.number("position_noise", None, nonneg=True), L),
        "velocity_noise_m_s": _scaled(r.number("velocity_noise", None, nonneg=True), L),
        "model_error_m_s2": _scaled(r.number("model_error", None, nonneg=True), L),
        "nav_velocity_error_m_s": _scaled(r.number("nav_velocity_error", None, nonneg=True), L),
        "nav_velocity_error_tau_s": r.number("nav_velocity_error_tau_s", None, nonneg=True),
        "kappa_sigma": r.number("kappa_sigma", 3.0, positive=True, at_most=10.0),
        "stop_lead_s": r.number("stop_lead_s", None, nonneg=True, at_most=STOP_LEAD_MAX_S),
        "drag_ff_per_s": r.number("drag_feedforward", None, nonneg=True, at_most=100.0),
        "drag_ff_quad_per_m": _scaled(
            r.number("drag_feedforward_quad", None, nonneg=True, at_most=100.0), 1.0 / L
        ),
    }
    r.finish()

    r = _sub(src, top, "limits")
    alpha = r.number("alpha", _REQUIRED, at_least=1.0)
    beta = r.number("beta", _REQUIRED, at_least=1.0)
    limits = Limits(
        v_emergency_m_s=r.number("v_emergency", _REQUIRED, positive=True) * L,
        a_emergency_m_s2=r.number("a_emergency", _REQUIRED, positive=True) * L,
        emergency_box_m=r.number("emergency_box", _REQUIRED, positive=True) * L,
        alpha=alpha,
        beta=beta,
    )
    r.finish()

    r = _sub(src, top, "emergency")
    # Weights are dimensionless numbers on SI states; see companion/emergency.py.
    weights = EmergencyWeights(
        q_pos=r.number("lqr_q_pos", 1.0, positive=True),
        q_vel=r.number("lqr_q_vel", 1.0, nonneg=True),
        r=r.number("lqr_r", 1.0, positive=True),
    )
    r.finish()

    r = _sub(src, top, "protection")
    protection = ProtectionConfig(
        collision_distance_m=r.number("collision_distance", _REQUIRED, positive=True) * L,
        min_separation_m=r.number("min_separation", 0.0, nonneg=True) * L,
    )
    r.finish()

    r = _sub(src, top, "rhc")
    rhc = RhcConfig(
        horizon=r.integer("horizon", 10, lo=1, hi=100),
        d_min_m=r.number("d_min", _REQUIRED, positive=True) * L,
        max_neighbours=r.integer("max_neighbours", 2, lo=0, hi=64),
        line_of_sight=r.boolean("line_of_sight", True),
        d_safe_m=r.number("d_safe", 0.0, nonneg=True) * L,
        rho=r.number("rho", 10.0, nonneg=True),
        time_limit_s=r.number("time_limit_s", 0.5 * period, positive=True),
        w_formation_keeping=r.number("w_formation_keeping", 1.0, nonneg=True),
        w_formation_flying=r.number("w_formation_flying", 1.0, nonneg=True),
        w_terminal=r.number("w_terminal", 5.0, nonneg=True),
        w_input=r.number("w_input", 0.1, nonneg=True),
        right_of_way=r.boolean("right_of_way", True),
        hybrid_speed_relaxation=r.boolean("hybrid_speed_relaxation", False),
        mip_rel_gap=r.number("mip_rel_gap", 1e-4, nonneg=True, at_most=1.0),
        peer_timeout_s=r.number("peer_timeout_s", 1.0, positive=True),
        deadlock_recovery=r.boolean("deadlock_recovery", True),
        deadlock_window_s=r.number("deadlock_window_s", 4.0, positive=True),
        deadlock_progress_m=r.number("deadlock_progress", 0.3 / L, positive=True) * L,
        deadlock_turn_timeout_s=r.number("deadlock_turn_timeout_s", 20.0, positive=True),
        terminal_set=r.boolean("terminal_set", True),
        xi_v_plan_margin=r.number("xi_v_plan_margin", 0.0, nonneg=True, at_most=0.5),
        neighbour_obstacle_tolerance_m=r.number(
            "neighbour_obstacle_tolerance", 0.01 / L, nonneg=True, at_most=1.0 / L
        )
        * L,
    )
    r.finish()

    def pos3(rd: _Reader, key: str, default: Any = _REQUIRED) -> np.ndarray:
        v = rd.vector(key, (2, 3) if dims == 2 else (3,), default)
        if len(v) == 2:
            v = [v[0], v[1], -altitude / L]
        return np.array(v) * L

    def vel3(rd: _Reader, key: str, default: Any) -> np.ndarray:
        v = rd.vector(key, (2, 3) if dims == 2 else (3,), default)
        if len(v) == 2:
            v = [v[0], v[1], 0.0]
        return np.array(v) * L

    r = _sub(src, top, "formation")
    ref0 = pos3(r, "reference_start")
    refv = vel3(r, "reference_velocity", [0.0, 0.0])
    slots_raw = r._get("slots", _REQUIRED)
    if not isinstance(slots_raw, list) or not slots_raw:
        raise r.fail("slots", "a non-empty list of [north, east(, down)] offsets", slots_raw)
    slots = []
    for k, s in enumerate(slots_raw):
        rk = _Reader(src, {f"slots[{k}]": s}, "formation.")
        v = rk.vector(f"slots[{k}]", (2, 3) if dims == 2 else (3,), _REQUIRED)
        slots.append((v + [0.0])[:3] if len(v) == 2 else v)
    r.finish()
    slots_m = np.array(slots) * L

    vehicles_raw = top._get("vehicles", _REQUIRED)
    if not isinstance(vehicles_raw, list) or not vehicles_raw:
        raise top.fail("vehicles", "a non-empty array of tables [[vehicles]]", vehicles_raw)
    vehicles = []
    for k, vt in enumerate(vehicles_raw):
        if not isinstance(vt, dict):
            raise top.fail(f"vehicles[{k}]", "a table", vt)
        rv = _Reader(src, vt, f"vehicles[{k}].")
        vid = rv.integer("id", k + 1, lo=1, hi=250)
        vehicles.append(
            VehicleConfig(
                vid,
                _frozen_array(pos3(rv, "position")),
                _frozen_array(vel3(rv, "velocity", [0.0, 0.0] if dims == 2 else [0.0] * 3)),
            )
        )
        rv.finish()
    ids = [v.id for v in vehicles]
    if len(set(ids)) != len(ids):
        raise top.fail("vehicles", "distinct vehicle ids", ids)
    if len(slots) != len(vehicles):
        raise ConfigError(
            f"{src}: formation.slots: expected one slot per vehicle ({len(vehicles)}), "
            f"got {len(slots)}"
        )

    obstacles = []
    obs_raw = top._get("obstacles", [])
    if not isinstance(obs_raw, list):
        raise top.fail("obstacles", "an array of tables [[obstacles]]", obs_raw)
    for k, ot in enumerate(obs_raw):
        if not isinstance(ot, dict):
            raise top.fail(f"obstacles[{k}]", "a table", ot)
        ro = _Reader(src, ot, f"obstacles[{k}].")
        lo = ro.vector("min", (2, 3) if dims == 2 else (3,), _REQUIRED)
        hi = ro.vector("max", (2, 3) if dims == 2 else (3,), _REQUIRED)
        oname = ro.string("name", f"obstacle{k + 1}")
        ro.finish()
        if len(lo) != len(hi) or any(a >= b for a, b in zip(lo, hi, strict=False)):
            raise ro.fail("max", "every component greater than min", hi)
        if len(lo) == 2:  # planar obstacles extend over all heights
            lo, hi = lo + [-1e4 / L], hi + [1e4 / L]
        obstacles.append(
            Obstacle(_frozen_array(np.array(lo) * L), _frozen_array(np.array(hi) * L), oname)
        )

    r = _sub(src, top, "team_frame", required=False)
    team_frame = TeamFrame(
        lat_deg=r.number("lat_deg", 47.397742, at_least=-90, at_most=90),
        lon_deg=r.number("lon_deg", 8.545594, at_least=-180, at_most=180),
        alt_m=r.number("alt_m", 488.0),
    )
    r.finish()

    r = _sub(src, top, "sim", required=False)
    legacy_noise = {
        "wind_gust_m_s2": _scaled(r.number("wind_gust", None, nonneg=True), L),
        "position_noise_m": _scaled(r.number("position_noise", None, nonneg=True), L),
        "velocity_noise_m_s": _scaled(r.number("velocity_noise", None, nonneg=True), L),
    }
    sim_fields = dict(
        duration_s=r.number("duration_s", 60.0, positive=True),
        seed=r.integer("seed", 0, lo=0),
        formation_tolerance_m=r.number("formation_tolerance", 0.5 / L, positive=True) * L,
        formation_hold_s=r.number("formation_hold_s", 2.0, nonneg=True),
        peer_delay_steps=r.integer("peer_delay_steps", 0, lo=0, hi=100),
        peer_loss=r.number("peer_loss", 0.0, nonneg=True, at_most=1.0),
    )
    r.finish()

    plant = _parse_plant(src, top, L, legacy_tau, legacy_noise)
    belief = _parse_belief(src, belief_raw, plant)
    model = ModelConfig(period, dims, plant.tau_s)
    sim = SimConfig(
        **sim_fields,
        wind_gust_m_s2=plant.wind_gust_m_s2,
        position_noise_m=plant.position_noise_m,
        velocity_noise_m_s=plant.velocity_noise_m_s,
    )
    top.finish()

    scenario = Scenario(
        name=name,
        source=src,
        length_unit=unit,
        model=model,
        limits=limits,
        emergency=weights,
        protection=protection,
        rhc=rhc,
        formation=FormationConfig(_frozen_array(ref0), _frozen_array(refv), _frozen_array(slots_m)),
        vehicles=tuple(vehicles),
        obstacles=tuple(obstacles),
        team_frame=team_frame,
        sim=sim,
        description=description,
        raw=data,
        plant=plant,
        belief=belief,
    )
    _check_start_geometry(scenario)
    return scenario


def _scaled(v: float | None, L: float) -> float | None:
    return None if v is None else v * L


_PLANT_KEYS = {  # [plant] key -> (PlantConfig field, is a length, upper bound)
    "delay_s": ("delay_s", False, 10.0),
    "tau_s": ("tau_s", False, 10.0),
    "jerk_limit": ("jerk_limit_m_s3", True, 1e6),
    "drag_per_s": ("drag_per_s", False, 100.0),
    "accel_limit": ("accel_limit_m_s2", True, 1e6),
    "wind_gust": ("wind_gust_m_s2", True, 1e3),
    "wind_tau_s": ("wind_tau_s", False, 1e4),
    "position_noise": ("position_noise_m", True, 1e3),
    "velocity_noise": ("velocity_noise_m_s", True, 1e3),
    "model_error": ("model_error_m_s2", True, 1e3),
    "nav_velocity_error": ("nav_velocity_error_m_s", True, 1e3),
    "nav_velocity_error_east": ("nav_velocity_error_east_m_s", True, 1e3),
    "nav_velocity_error_tau_s": ("nav_velocity_error_tau_s", False, 1e4),
    "nav_position_error": ("nav_position_error_m", True, 1e3),
    "nav_position_error_tau_s": ("nav_position_error_tau_s", False, 1e4),
    "nav_error_shared": ("nav_error_shared", False, 1.0),
    "nav_accel_underread_s": ("nav_accel_underread_s", False, 1e3),
    "nav_accel_underread_east_s": ("nav_accel_underread_east_s", False, 1e3),
    "nav_accel_underread_tau_s": ("nav_accel_underread_tau_s", False, 1e4),
}


def _parse_plant(
    src: str, top: _Reader, L: float, legacy_tau: float | None, legacy_noise: dict
) -> PlantConfig:
    """``[plant]``: a preset and overrides; ``[model] inner_loop_tau_s`` and ``[sim]`` noise and
    gust keys (older files) fill the same fields, but never both for one field."""
    presets = plant_presets()
    r = _sub(src, top, "plant", required=False)
    preset = r.string("preset", "ideal")
    if preset not in presets:
        raise r.fail("preset", f"one of {sorted(presets)}", preset)
    values: dict[str, float] = dict(presets[preset])
    given: dict[str, float] = {}
    for key, (fname, is_len, hi) in _PLANT_KEYS.items():
        v = r.number(key, None, nonneg=True, at_most=hi / (L if is_len else 1.0))
        if v is not None:
            given[fname] = v * (L if is_len else 1.0)
    r.finish()
    if "nav_velocity_error_m_s" in given:  # one value for both axes unless east is given
        given.setdefault("nav_velocity_error_east_m_s", given["nav_velocity_error_m_s"])
    legacy = {k: v for k, v in legacy_noise.items() if v is not None}
    if legacy_tau is not None:
        legacy["tau_s"] = legacy_tau
    where = {"tau_s": "model.inner_loop_tau_s", "wind_gust_m_s2": "sim.wind_gust"}
    where |= {"position_noise_m": "sim.position_noise", "velocity_noise_m_s": "sim.velocity_noise"}
    for k in legacy:
        if k in given and given[k] != legacy[k]:
            raise ConfigError(
                f"{src}: {where[k]}: {legacy[k]!r} disagrees with [plant]'s {given[k]!r}; "
                "expected one value (give it in [plant] only)"
            )
    values.update(legacy)
    values.update(given)
    gains = tuple(values.get(f"nav_accel_underread{a}_s", 0.0) for a in ("", "_east"))
    tau = values.get("nav_accel_underread_tau_s", PlantConfig.nav_accel_underread_tau_s)
    if max(gains) > 0 and not tau > 0:
        raise ConfigError(
            f"{src}: plant.nav_accel_underread_tau_s: expected a number > 0 with an "
            f"acceleration under-read (nav_accel_underread_s {gains[0]:g}, _east_s "
            f"{gains[1]:g}), got {tau!r}"
        )
    return PlantConfig(preset=preset, **values)


# The flight behaviour of each identified stack as the belief model sees it: delay, lag and
# drag fitted to the preset's response to plan-like acceleration commands, and the RMS of the
# per-period acceleration residual as the model error's standard deviation (companion/identify.py;
# regenerate with `python -m companion.identify`, checked by tests/test_identify.py).
IDENTIFIED_BELIEFS: dict[str, dict[str, float]] = {
    "arducopter-4.5": {
        "delay_s": 0.0976,
        "tau_s": 0.0662,
        "drag_per_s": 0.0099,
        "model_error_m_s2": 0.0591,
    },
    "px4-sih-accel": {
        "delay_s": 0.1110,
        "tau_s": 0.0492,
        "drag_per_s": 0.5606,
        "model_error_m_s2": 0.0581,
    },
    # velocity + feed-forward setpoints with the preset's drag law fed forward
    # (companion/setpoints.py): PX4's velocity loop closes on the plan, the feed-forward holds
    # the speed against drag
    "px4-sih-velff": {
        "delay_s": 0.1223,
        "tau_s": 0.0174,
        "drag_per_s": 0.0018,
        "model_error_m_s2": 0.0473,
        "drag_ff_per_s": 0.1180,
        "drag_ff_quad_per_m": 0.5720,
    },
}
_DYNAMICS = ("delay_s", "tau_s", "drag_per_s")


def _parse_belief(src: str, raw: dict, plant: PlantConfig) -> BeliefConfig:
    """``[model]``'s belief: ``plant = "same"`` (the [plant] values), a preset name, or
    "ideal"; any key given in [model] overrides."""
    name = raw["plant"]
    presets = plant_presets()
    fields = [
        f
        for f in BeliefConfig.__dataclass_fields__
        if f not in ("plant", "kappa_sigma", "stop_lead_s")
    ]
    if name == "same":
        base = {f: getattr(plant, f, 0.0) for f in fields}  # a plant has no feed-forward
        base["nav_velocity_error_m_s"] = max(
            plant.nav_velocity_error_m_s, plant.nav_velocity_error_east_m_s
        )
        ident = IDENTIFIED_BELIEFS.get(plant.preset)
        preset_dyn = presets.get(plant.preset, {})
        if ident and all(getattr(plant, f) == preset_dyn.get(f, 0.0) for f in _DYNAMICS):
            base.update(ident)  # the preset's own dynamics: its identified flight behaviour
    elif name in presets:
        p = PlantConfig(preset=name, **presets[name])
        base = {f: getattr(p, f, 0.0) for f in fields}
        base["nav_velocity_error_m_s"] = max(
            p.nav_velocity_error_m_s, p.nav_velocity_error_east_m_s
        )
        base.update(IDENTIFIED_BELIEFS.get(name, {}))
    else:
        raise ConfigError(
            f'{src}: model.plant: expected "same" or one of {sorted(presets)}, got {name!r}'
        )
    for f in fields:
        if raw.get(f) is not None:
            base[f] = raw[f]
    return BeliefConfig(
        plant=name, kappa_sigma=raw["kappa_sigma"], stop_lead_s=raw["stop_lead_s"], **base
    )


def _check_start_geometry(s: Scenario) -> None:
    """Refuse starts where vehicles already overlap (closer than the collision distance)."""
    d = s.protection.collision_distance_m
    axes = s.model.dimensions
    for a in range(len(s.vehicles)):
        for b in range(a + 1, len(s.vehicles)):
            va, vb = s.vehicles[a], s.vehicles[b]
            sep = float(np.linalg.norm(va.position_m[:axes] - vb.position_m[:axes]))
            if sep < d:
                raise ConfigError(
                    f"{s.source}: vehicles[{b}].position: expected vehicle {vb.id} at least the "
                    f"collision distance ({d / s.unit_scale:g} {s.length_unit}) from vehicle "
                    f"{va.id}, got {sep / s.unit_scale:g} {s.length_unit}"
                )
