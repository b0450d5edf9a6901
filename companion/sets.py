"""Invariant sets of the emergency stop (Section III) and protection-zone sizing (Section V).

Xi (6)(8)
    The maximal positively invariant set of the emergency closed loop (5) in error coordinates
    ``e = x - r_e`` (centred at the stop position ``p(t_e)``, zero speed), ``e+ = (A - B K) e``,
    under the emergency limits (3) and the emergency region (8)::

        |e_vel,i| <= v_er,   |(K e)_i| <= a_er,   |e_pos,i| <= r_er        (componentwise)

    computed by :func:`companion.sets_polytope.maximal_invariant_set` (the Gilbert-Tan
    iteration, rows decided redundant by LPs; see that module). The set is symmetric
    (``e in Xi <=> -e in Xi``), so every row is kept as a pair ``-1 <= g' e <= 1``.

    With diagonal weights the closed loop and the constraints decouple per axis, so Xi is the
    Cartesian product of per-axis sets. Both are computed: :attr:`SetsDesign.xi` by the
    iteration in the full dimension, :attr:`SetsDesign.xi_axes` per axis; the tests check that
    they are the same set.

Xi_v (7), Fig. 1
    ``Xi_v = {v : (0, v) in Xi}``: the speeds from which a stop started at that position ends
    inside the emergency region; it is enforced as linear rows (16c)(16d) in the local problem.
    :attr:`XiV.box_bound_m_s` holds the largest symmetric per-axis speed bounds inside it (for a
    decoupled loop, per axis, from the one-dimensional section; otherwise one cube bound).

Time-optimal bound
    ``time_optimal_v_max_m_s`` is the largest speed from which *any* input sequence with
    ``|a| <= a_er`` stops (velocity 0) inside ``|p| <= r_er`` with ``|v| <= v_er`` at every sample
    instant of the discrete double integrator (1). It is computed by one LP and is a hair above
    the continuous-time ``sqrt(2 a_er r_er)`` (also reported), because (1) constrains positions
    only at sample instants. The tuned LQR's Xi_v bound is reported as a fraction of the LP value.

Protection zone (Section V, Fig. 2b)
    See :func:`protection_zone` for the derivation of the half-width.

Validation
    :func:`design_sets_for` validates every design it returns by simulation
    (:func:`companion.sets_validation.validate`: stops from Xi, tightness of Xi_v, two-vehicle
    encounters at zone distance).

Layout: this module holds the emergency-stop design (:class:`SetsDesign`, Xi_v, the bounds,
the protection zone, the cache, weight tuning); the generic polytope machinery (Gilbert-Tan,
redundancy removal, vertices, containment) is :mod:`companion.sets_polytope` and the
simulation check :mod:`companion.sets_validation`. Every name of both is importable from here.

Pure apart from ``time.perf_counter`` for the reported computation times; no I/O.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import linprog

from companion.config import EmergencyWeights, Limits, ProtectionConfig, Scenario
from companion.emergency import EmergencyController, lqr_gain
from companion.model import LinearModel, double_integrator
from companion.sets_polytope import (  # _LP, _normalize, _prune: companion.robust* import them here
    _LP,
    InvariantSet,
    SetComputationError,
    _prune,
    maximal_invariant_set,
    set_contains_set,
    vertices,
)
from companion.sets_polytope import _normalize as _normalize
from companion.sets_validation import Validation, validate

__all__ = [
    "SetComputationError",
    "InvariantSet",
    "XiV",
    "ProtectionZone",
    "Validation",
    "SetsDesign",
    "constraint_rows",
    "maximal_invariant_set",
    "axis_indices",
    "xi_v_from_xi",
    "section_bound",
    "time_optimal_speed",
    "protection_zone",
    "vertices",
    "set_contains_set",
    "design_sets",
    "design_sets_for",
    "validate",
    "tune_weights",
    "clear_cache",
]

# ----------------------------------------------------------------------------------- data types


@dataclass(frozen=True)
class XiV:
    """Xi_v = {v : (0, v) in Xi} = {v : H v <= h} (7), Fig. 1.

    Parameters
    ----------
    H : ndarray, shape (k, n_axes)
    h : ndarray, shape (k,)
    box_bound_m_s : ndarray, shape (n_axes,)
        Largest b with the box ``|v_i| <= b_i`` inside Xi_v [m/s].
    """

    H: np.ndarray
    h: np.ndarray
    box_bound_m_s: np.ndarray

    def contains(self, v: np.ndarray, tol: float = 1e-9) -> bool | np.ndarray:
        """Membership of velocities, shape (n_axes,) or (q, n_axes)."""
        v = np.asarray(v, dtype=float)
        ok = np.all(v @ self.H.T <= self.h + tol, axis=-1)
        return bool(ok) if ok.ndim == 0 else ok


@dataclass(frozen=True)
class ProtectionZone:
    """Box protection zone of one vehicle, used by (16a)(16b) (Section V, Fig. 2).

    ``half_width_m = emergency_box_m + worst_case_step_m + collision_half_m
    + min_separation_m / 2``; two vehicles keep ``|p_i - p_j|_inf >= 2 half_width_m``.
    """

    half_width_m: float
    worst_case_step_m: float  # v_max Ts + a_er Ts^2 / 2
    emergency_box_m: float  # r_er of (8)
    collision_half_m: float  # collision distance / 2
    min_separation_m: float  # optional extra separation (the zone holds half of it)


@dataclass(frozen=True)
class SetsDesign:
    """Everything off-line about the emergency stop of one scenario.

    Parameters
    ----------
    model : LinearModel
    controller : EmergencyController
    weights : EmergencyWeights
    limits : Limits
    protection : ProtectionConfig
    xi : InvariantSet
        Xi of (6)(8), full dimension, error coordinates, shape of H (k, n).
    xi_axes : tuple of InvariantSet
        Per-axis Xi in the axis coordinates ``x[axis_index[j]]`` (empty if not decoupled).
    axis_index : tuple of ndarray
        State indices of each axis (position, velocity, further states).
    xi_v : XiV
    zone : ProtectionZone
    time_optimal_v_max_m_s : float
        Discrete-time optimal stopping bound (LP, see module docstring).
    time_optimal_continuous_m_s : float
        ``sqrt(2 a_er r_er)``.
    validation : Validation or None
        None only inside :func:`design_sets_for` before validation ran; never returned so.
    """

    model: LinearModel
    controller: EmergencyController
    weights: EmergencyWeights
    limits: Limits
    protection: ProtectionConfig
    xi: InvariantSet
    xi_axes: tuple[InvariantSet, ...]
    axis_index: tuple[np.ndarray, ...]
    xi_v: XiV
    zone: ProtectionZone
    time_optimal_v_max_m_s: float
    time_optimal_continuous_m_s: float
    validation: Validation | None
    computation_s: float

    @property
    def decoupled(self) -> bool:
        return len(self.xi_axes) > 0

    @property
    def fraction_of_time_optimal(self) -> float:
        """min over axes of the Xi_v box bound / the time-optimal bound."""
        return float(np.min(self.xi_v.box_bound_m_s) / self.time_optimal_v_max_m_s)


# ---------------------------------------------------------------- Xi, Xi_v, bounds, protection zone


def constraint_rows(
    model: LinearModel, K: np.ndarray, limits: Limits
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of (3)(8) in error coordinates: ``|Y e| <= y``.

    Returns
    -------
    Y : ndarray, shape (2 n_axes + m, n)
        Velocities, ``K`` (the emergency input), positions.
    y : ndarray, shape (2 n_axes + m,)
        ``v_er``, ``a_er``, ``r_er``.
    """
    n, na, m = model.n_states, model.n_axes, model.n_inputs
    eye = np.eye(n)
    Y = np.vstack([eye[model.vel], np.asarray(K, dtype=float), eye[model.pos]])
    y = np.concatenate(
        [
            np.full(na, limits.v_emergency_m_s),
            np.full(m, limits.a_emergency_m_s2),
            np.full(na, limits.emergency_box_m),
        ]
    )
    return Y, y


def axis_indices(model: LinearModel, K: np.ndarray, tol: float = 1e-12) -> tuple[np.ndarray, ...]:
    """State indices per axis if the closed loop and constraints decouple, else ``()``.

    Axis j owns states ``j, j + n_axes, j + 2 n_axes, ...`` (position, velocity, further states)
    and input j.
    """
    n, na = model.n_states, model.n_axes
    if n % na or model.n_inputs != na:
        return ()
    idx = tuple(np.arange(j, n, na) for j in range(na))
    A_cl = model.A - model.B @ K
    for i in range(na):
        for j in range(na):
            if i == j:
                continue
            if np.any(np.abs(A_cl[np.ix_(idx[i], idx[j])]) > tol):
                return ()
            if np.any(np.abs(np.asarray(K)[i, idx[j]]) > tol):
                return ()
    return idx


def xi_v_from_xi(xi: InvariantSet, model: LinearModel, decoupled: bool) -> XiV:
    """Xi_v = {v : (0, v) in Xi} (7) as H-form with redundant rows removed, plus box bounds."""
    half = xi.H.shape[0] // 2
    Gv = np.asarray(xi.H[:half][:, model.vel])  # +/- pairs: first half are the g rows
    Gv = Gv[np.linalg.norm(Gv, axis=1) > 1e-14]
    Gv = _prune(Gv, _LP())
    if decoupled:
        box = 1.0 / np.max(np.abs(Gv), axis=0)  # 1-D section along each axis
    else:
        box = np.full(model.n_axes, 1.0 / np.max(np.sum(np.abs(Gv), axis=1)))  # cube inside
    H = np.vstack([Gv, -Gv])
    h = np.ones(H.shape[0])
    for a in (H, h, box):
        a.setflags(write=False)
    return XiV(H, h, box)


def section_bound(model: LinearModel, K: np.ndarray, limits: Limits, axis: int) -> float:
    """Largest s with ``(0, s e_axis)`` in Xi, directly from the trajectory (no LP).

    Xi = {e : |Y A_cl^k e| <= y for all k >= 0}, so along the ray ``e = s d`` the bound is
    ``min_{k, i} y_i / |Y_i A_cl^k d|``. The sum stops soundly once no later step can bind: with
    ``P`` solving ``A_cl' P A_cl - P = -I``, ``|x|_P`` decreases along the loop and
    ``|Y_i x| <= |Y_i|_{P^-1} |x|_P``. Used by tuning and as an independent check of Xi_v.
    """
    from scipy.linalg import solve_discrete_lyapunov

    Y, y = constraint_rows(model, K, limits)
    A_cl = model.A - model.B @ K
    P = solve_discrete_lyapunov(A_cl.T, np.eye(model.n_states))
    Pinv = np.linalg.inv(P)
    gain = float(np.max(np.sqrt(np.einsum("ij,jk,ik->i", Y, Pinv, Y)) / y))
    x = np.zeros(model.n_states)
    x[model.vel.start + axis] = 1.0
    best = np.inf
    for _ in range(100000):
        c = np.abs(Y @ x)
        pos = c > 0
        if np.any(pos):
            best = min(best, float(np.min(y[pos] / c[pos])))
        if gain * np.sqrt(x @ P @ x) * best < 1.0 - 1e-12:
            return best
        x = A_cl @ x
    raise SetComputationError("section_bound: closed loop does not converge")


def time_optimal_speed(period_s: float, limits: Limits) -> float:
    """Largest v0 from which some input ``|a| <= a_er`` stops inside ``|p| <= r_er`` (LP).

    Per-axis discrete double integrator (1), start ``p = 0``, ``v = v0``; constraints
    ``|p_k| <= r_er``, ``|v_k| <= v_er`` at every sample and ``v_N = 0`` with N long enough to
    stop from ``v_er``.
    """
    Ts, a, r, vmax = (
        period_s,
        limits.a_emergency_m_s2,
        limits.emergency_box_m,
        limits.v_emergency_m_s,
    )
    N = int(np.ceil(vmax / a / Ts)) + 5
    # variables u_0..u_{N-1}, v0.  p_k = v0 k Ts + sum_{j<k} u_j Ts^2 (k - j - 1/2); v_k = v0 + ..
    k = np.arange(1, N + 1)[:, None]
    j = np.arange(N)[None, :]
    P = np.where(j < k, Ts**2 * (k - j - 0.5), 0.0)
    V = np.where(j < k, Ts, 0.0)
    P = np.hstack([P, k * Ts])
    V = np.hstack([V, np.ones((N, 1))])
    A_ub = np.vstack([P, -P, V, -V])
    b_ub = np.concatenate([np.full(2 * N, r), np.full(2 * N, vmax)])
    res = linprog(
        np.r_[np.zeros(N), -1.0],
        A_ub=A_ub,
        b_ub=b_ub,
        A_eq=V[-1:],
        b_eq=[0.0],
        bounds=[(-a, a)] * N + [(0.0, None)],
        method="highs",
    )
    if res.status != 0:
        raise SetComputationError(f"time-optimal LP failed: {res.message}")
    return float(-res.fun)


def protection_zone(
    v_max_m_s: float, period_s: float, limits: Limits, protection: ProtectionConfig
) -> ProtectionZone:
    """Half-width of a vehicle's box protection zone (Section V, Fig. 2b).

    Derivation. Let ``w`` be the half-width, ``r = r_er`` the emergency box (8), ``c`` the
    collision distance and ``s`` the optional minimum separation.

    1. The separation rows (16a)(16b) keep the zones of two vehicles i, j from overlapping at
       every instant the local problems are feasible: ``|p_i - p_j|_inf >= 2 w``, i.e. along
       some axis the centres are at least ``2 w`` apart.
    2. Vehicle i finds P_i infeasible at t_e and starts its stop. Its state is in Xi because
       (16c) held, so by (6)(8) it stays within ``r`` of ``p_i(t_e)`` along every axis.
    3. Its neighbour j may find out one period later (Fig. 2b: the zones may already be
       violated by disturbances, model mismatch or a wrong prediction). In that period it moves
       at most ``d = v_max Ts + a_er Ts^2 / 2`` along each axis: ``v_max`` is the Xi_v box bound,
       the fastest any vehicle flies while (16c) holds, and ``a_er`` the largest acceleration
       there is. Then j stops within ``r`` (plus a small overshoot ``o``, because its worst-case
       step may end slightly outside Xi_v, at speed up to ``v_max + a_er Ts``) of where it
       started its stop.
    4. Along the separating axis the two vehicles are therefore always at least
       ``2 w - d - 2 r - o`` apart. Giving each zone its emergency box, one full worst-case
       step and half of ``c + s``::

           w = r + d + c / 2 + s / 2

       leaves a gap ``>= c + s + (d - o)``. The overshoot ``o`` is smaller than ``d`` for the
       paper's limits (:func:`validate` simulates the encounter and reports ``o``), and the
       same ``w`` also covers both vehicles making one late step whose end respects (16c)
       (each then moves at most ``d``, stops within ``r``: gap ``>= c + s``).

    Since Euclidean distance is at least the distance along one axis, the vehicles never come
    closer than ``c + s``.

    Parameters
    ----------
    v_max_m_s : float
        Xi_v box bound [m/s] (largest over axes).
    period_s : float
        Ts [s].
    limits : Limits
    protection : ProtectionConfig
    """
    Ts = period_s
    d = v_max_m_s * Ts + 0.5 * limits.a_emergency_m_s2 * Ts**2
    c2 = 0.5 * protection.collision_distance_m
    s = protection.min_separation_m
    w = limits.emergency_box_m + d + c2 + 0.5 * s
    return ProtectionZone(float(w), float(d), float(limits.emergency_box_m), float(c2), float(s))


# ------------------------------------------------------------------------------------- design


def _embed_product(
    sets: tuple[InvariantSet, ...], idx: tuple[np.ndarray, ...], n: int
) -> InvariantSet:
    rows = []
    for s, ix in zip(sets, idx, strict=True):
        half = s.n_halfspaces // 2  # symmetric sets: [G; -G]
        G = np.zeros((half, n))
        G[:, ix] = s.H[:half] / s.h[:half, None]
        rows.append(G)
    G = np.vstack(rows)
    H = np.vstack([G, -G])
    return InvariantSet(
        H,
        np.ones(H.shape[0]),
        max(s.iterations for s in sets),
        sum(s.computation_s for s in sets),
        sum(s.rows_generated for s in sets),
        sum(s.lp_solves for s in sets),
    )


def product_of_axes(design: SetsDesign) -> InvariantSet:
    """The per-axis sets embedded in the full state as one polytope (their Cartesian product)."""
    if not design.decoupled:
        raise ValueError("closed loop does not decouple per axis")
    return _embed_product(design.xi_axes, design.axis_index, design.model.n_states)


def _compute(
    model: LinearModel,
    weights: EmergencyWeights,
    limits: Limits,
    protection: ProtectionConfig,
    K: np.ndarray,
) -> SetsDesign:
    t0 = time.perf_counter()
    controller = EmergencyController(model, K)
    A_cl = controller.closed_loop_A
    Y, y = constraint_rows(model, K, limits)
    xi = maximal_invariant_set(A_cl, Y, y)
    idx = axis_indices(model, K)
    xi_axes: list[InvariantSet] = []
    if idx:
        na = model.n_axes
        done: dict[bytes, InvariantSet] = {}
        for j, ix in enumerate(idx):
            rows = [j, na + j, na + model.n_inputs + j]  # vel j, K_j, pos j
            Yj = Y[np.ix_(rows, ix)]
            Aj = A_cl[np.ix_(ix, ix)]
            key = Aj.tobytes() + Yj.tobytes() + y[rows].tobytes()
            if key not in done:  # identical axes are computed once
                done[key] = maximal_invariant_set(Aj, Yj, y[rows])
            xi_axes.append(done[key])
    xi_v = xi_v_from_xi(xi, model, bool(idx))
    zone = protection_zone(float(np.max(xi_v.box_bound_m_s)), model.period_s, limits, protection)
    return SetsDesign(
        model=model,
        controller=controller,
        weights=weights,
        limits=limits,
        protection=protection,
        xi=xi,
        xi_axes=tuple(xi_axes),
        axis_index=idx,
        xi_v=xi_v,
        zone=zone,
        time_optimal_v_max_m_s=time_optimal_speed(model.period_s, limits),
        time_optimal_continuous_m_s=float(
            np.sqrt(2 * limits.a_emergency_m_s2 * limits.emergency_box_m)
        ),
        validation=None,
        computation_s=time.perf_counter() - t0,
    )


_CACHE: dict[str, SetsDesign] = {}
_GAINS: dict[tuple, np.ndarray] = {}


def clear_cache() -> None:
    """Forget every cached :class:`SetsDesign` and gain (benchmarks use this for cold timings)."""
    _CACHE.clear()
    _GAINS.clear()


def _key(model: LinearModel, K: np.ndarray, limits: Limits, protection, weights, n_samples, seed):
    h = hashlib.sha256()
    for a in (model.A, model.B, np.asarray(K)):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
        h.update(str(a.shape).encode())
    h.update(repr((model.period_s, model.n_axes, limits, protection, weights)).encode())
    h.update(repr((n_samples, seed)).encode())
    return h.hexdigest()


def design_sets_for(
    model: LinearModel,
    weights: EmergencyWeights,
    limits: Limits,
    protection: ProtectionConfig,
    *,
    n_samples: int = 1000,
    seed: int = 0,
) -> SetsDesign:
    """Emergency controller, Xi, Xi_v, protection zone and validation for any linear model.

    Cached in-process on a hash of A, B, K, the limits, the period and the weights.

    Raises
    ------
    companion.emergency.NotStabilizableError
        If (A, B) is not stabilizable.
    SetComputationError
    """
    gkey = (model.A.tobytes(), model.B.tobytes(), model.A.shape, model.B.shape, weights)
    K = _GAINS.get(gkey)
    if K is None:  # the gain is a function of (A, B, weights): computed once per process
        K = _GAINS[gkey] = lqr_gain(model, weights)
    key = _key(model, K, limits, protection, weights, n_samples, seed)
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    design = _compute(model, weights, limits, protection, K)
    t0 = time.perf_counter()
    v = validate(design, n_samples=n_samples, seed=seed)
    design = replace(
        design, validation=v, computation_s=design.computation_s + time.perf_counter() - t0
    )
    _CACHE[key] = design
    return design


def design_sets(
    scenario: Scenario, weights: EmergencyWeights | None = None, *, n_samples: int = 1000
) -> SetsDesign:
    """Sets of a scenario: double integrator (1) for its period and axes, its LQR weights.

    Parameters
    ----------
    scenario : Scenario
    weights : EmergencyWeights, optional
        Overrides ``scenario.emergency``.
    n_samples : int
        Points of Xi whose stops :func:`validate` simulates.
    """
    model = double_integrator(scenario.model.period_s, scenario.model.dimensions)
    return design_sets_for(
        model,
        scenario.emergency if weights is None else weights,
        scenario.limits,
        scenario.protection,
        n_samples=n_samples,
        seed=scenario.sim.seed,
    )


# -------------------------------------------------------------------------------------- tuning


def tune_weights(
    scenario: Scenario,
    *,
    log10_r: tuple[float, float] = (-2.0, 4.0),
    log10_qvel: tuple[float, float] = (-3.0, 2.0),
) -> tuple[EmergencyWeights, float]:
    """LQR weights with the largest Xi_v bound, and that bound as a fraction of time-optimal.

    Only ratios matter (scaling Q and R together leaves K unchanged), so ``q_pos = 1`` and the
    search is over ``log10 r`` and ``log10 q_vel``: a coarse grid, then Nelder-Mead from the
    best grid point. The velocity weight matters little (the optimum sits at its lower end, a
    nearly pure position weight), so its range stops at 1e-3 to keep the weights readable.
    The objective is the smallest per-axis Xi_v section bound
    (:func:`section_bound`, exact and LP-free).

    Returns
    -------
    weights : EmergencyWeights
        Rounded to 3 significant digits (what a config file holds).
    fraction : float
        Xi_v bound of the rounded weights / :func:`time_optimal_speed`.
    """
    from scipy.optimize import minimize

    model = double_integrator(scenario.model.period_s, scenario.model.dimensions)
    limits = scenario.limits

    def bound(lr: float, lq: float) -> float:
        w = EmergencyWeights(1.0, 10.0**lq, 10.0**lr)
        try:
            K = lqr_gain(model, w)
        except ValueError:
            return 0.0
        return min(section_bound(model, K, limits, j) for j in range(model.n_axes))

    grid = [
        (bound(lr, lq), lr, lq)
        for lr in np.linspace(*log10_r, 25)
        for lq in np.linspace(*log10_qvel, 13)
    ]
    _, lr0, lq0 = max(grid)
    res = minimize(
        lambda z: -bound(z[0], z[1]),
        x0=[lr0, lq0],
        method="Nelder-Mead",
        bounds=[log10_r, log10_qvel],
        options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 400},
    )
    lr, lq = res.x

    def sig3(x: float) -> float:
        return float(f"{x:.3g}")

    w = EmergencyWeights(1.0, sig3(10.0**lq), sig3(10.0**lr))
    K = lqr_gain(model, w)
    b = min(section_bound(model, K, limits, j) for j in range(model.n_axes))
    return w, b / time_optimal_speed(model.period_s, limits)
