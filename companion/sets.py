"""Invariant sets of the emergency stop (Section III) and protection-zone sizing (Section V).

Xi (6)(8)
    The maximal positively invariant set of the emergency closed loop (5) in error coordinates
    ``e = x - r_e`` (centred at the stop position ``p(t_e)``, zero speed), ``e+ = (A - B K) e``,
    under the emergency limits (3) and the emergency region (8)::

        |e_vel,i| <= v_er,   |(K e)_i| <= a_er,   |e_pos,i| <= r_er        (componentwise)

    computed by the Gilbert-Tan iteration (E. G. Gilbert and K. T. Tan, "Linear systems with
    state and control constraints: the theory and application of maximal output admissible
    sets", IEEE TAC 36(9), 1991): ``O_0 = {|Y e| <= y}``, ``O_k = O_{k-1} ∩ {|Y A_cl^k e| <= y}``,
    stopping at the first k whose new rows are all redundant for ``O_{k-1}``, which then equals
    ``O_inf``. Redundancy is decided by linear programs (HiGHS through
    :func:`scipy.optimize.linprog`), and a final pass removes rows made redundant by later ones.
    The set is symmetric (``e in Xi <=> -e in Xi``), so every row is kept as a pair
    ``-1 <= g' e <= 1`` and one LP decides both halves.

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

Pure apart from ``time.perf_counter`` for the reported computation times; no I/O.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass, replace
from itertools import product

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from companion.config import EmergencyWeights, Limits, ProtectionConfig, Scenario
from companion.emergency import EmergencyController, lqr_gain
from companion.model import LinearModel, double_integrator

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

log = logging.getLogger(__name__)

_TOL = 1e-9  # redundancy / containment tolerance on normalized rows (right-hand side 1)


class SetComputationError(RuntimeError):
    """The Gilbert-Tan iteration did not terminate, or an LP failed unexpectedly."""


# ----------------------------------------------------------------------------------- data types


@dataclass(frozen=True)
class InvariantSet:
    """A polytope ``{x : H x <= h}`` (here symmetric, rows normalized so that ``h = 1``).

    Parameters
    ----------
    H : ndarray, shape (k, d)
    h : ndarray, shape (k,)
    iterations : int
        Gilbert-Tan iterations until the new rows were redundant (the determinedness index).
    computation_s : float
        Wall time of the computation [s].
    rows_generated : int
        Half-spaces considered (before the LP redundancy checks), counting +/- pairs as two.
    lp_solves : int
        Linear programs solved.
    """

    H: np.ndarray
    h: np.ndarray
    iterations: int
    computation_s: float
    rows_generated: int = 0
    lp_solves: int = 0

    @property
    def n_halfspaces(self) -> int:
        return int(self.H.shape[0])

    @property
    def dim(self) -> int:
        return int(self.H.shape[1])

    def contains(self, x: np.ndarray, tol: float = 1e-9) -> bool | np.ndarray:
        """Membership ``H x <= h + tol``; x shape (d,) -> bool, (q, d) -> (q,) bool."""
        x = np.asarray(x, dtype=float)
        ok = np.all(x @ self.H.T <= self.h + tol, axis=-1)
        return bool(ok) if ok.ndim == 0 else ok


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
class Validation:
    """Result of :func:`validate`; every count of violations should be zero and tight true."""

    samples: int  # stops simulated from points of Xi
    vertices: int  # of which vertices of Xi
    violations: int  # samples whose stop left the emergency box or a limit
    steps: int  # steps simulated per stop (10x settling)
    settling_steps: int  # 2 % settling of the closed loop
    max_position_m: float  # largest |p - p(t_e)|_inf seen over all stops
    max_speed_m_s: float
    max_accel_m_s2: float
    tight_axes: int  # axes where a start 1 % beyond the Xi_v bound violates a limit
    n_axes: int
    zone_trials: int  # two-vehicle protection-zone simulations
    zone_violations: int  # trials where the pair came closer than the collision distance
    zone_min_distance_m: float  # smallest distance seen in those trials
    neighbour_overshoot_m: float  # how far the stepping neighbour left its emergency box

    @property
    def ok(self) -> bool:
        return self.violations == 0 and self.zone_violations == 0 and self.tight_axes == self.n_axes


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


# ----------------------------------------------------------------------------------------- LPs


class _LP:
    """Counts LP solves; ``max c' x  s.t. |G x| <= 1`` by HiGHS."""

    def __init__(self) -> None:
        self.solves = 0

    def maximize(self, c: np.ndarray, G: np.ndarray) -> tuple[float, np.ndarray | None]:
        self.solves += 1
        k = G.shape[0]
        res = linprog(
            -c,
            A_ub=np.vstack([G, -G]),
            b_ub=np.ones(2 * k),
            bounds=(None, None),
            method="highs",
        )
        if res.status == 3:  # unbounded: the row cuts the set
            return np.inf, None
        if res.status != 0:
            raise SetComputationError(f"LP failed: {res.message}")
        return -float(res.fun), np.asarray(res.x)


def _normalize(Y: np.ndarray, y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    if np.any(y <= 0):
        raise ValueError("constraint bounds must be positive")
    return np.asarray(Y, dtype=float) / y[:, None]


def _symmetric_set(G: np.ndarray, iterations: int, t0: float, generated: int, lps: int):
    G = np.asarray(G)
    H = np.vstack([G, -G])
    h = np.ones(H.shape[0])
    H.setflags(write=False)
    h.setflags(write=False)
    return InvariantSet(H, h, iterations, time.perf_counter() - t0, 2 * generated, lps)


def _dedupe_parallel(G: np.ndarray) -> np.ndarray:
    """Of rows with the same direction (up to sign) keep the one with the largest norm.

    For ``|g x| <= 1`` a larger multiple of the same direction is the tighter row, so this is
    an exact, LP-free redundancy removal.
    """
    norms = np.linalg.norm(G, axis=1)
    G, norms = G[norms > 1e-14], norms[norms > 1e-14]
    U = G / norms[:, None]
    first = np.argmax(np.abs(U) > 1e-12, axis=1)
    U = U * np.sign(U[np.arange(len(U)), first])[:, None]  # canonical sign
    order = np.lexsort(np.round(U, 10).T[::-1])
    keep: list[int] = []
    for i in order:
        if keep and np.allclose(U[i], U[keep[-1]], atol=1e-10, rtol=0):
            if norms[i] > norms[keep[-1]]:
                keep[-1] = i
        else:
            keep.append(i)
    return G[sorted(keep)]


def _prune(G: np.ndarray, lp: _LP, tol: float = _TOL) -> np.ndarray:
    """Remove rows of ``|G x| <= 1`` that are implied by the others (one LP per row)."""
    keep = list(_dedupe_parallel(np.asarray(G, dtype=float)))
    i = 0
    while i < len(keep):
        others = np.array(keep[:i] + keep[i + 1 :])
        if len(others) == 0:
            break
        val, _ = lp.maximize(keep[i], others)
        if val <= 1.0 + tol:
            keep.pop(i)
        else:
            i += 1
    return np.array(keep)


def maximal_invariant_set(
    A_cl: np.ndarray,
    Y: np.ndarray,
    y: np.ndarray,
    *,
    max_iterations: int = 2000,
    tol: float = _TOL,
) -> InvariantSet:
    """Maximal positively invariant set of ``e+ = A_cl e`` inside ``|Y e| <= y`` (Gilbert-Tan).

    Parameters
    ----------
    A_cl : ndarray, shape (d, d)
        Schur-stable closed-loop matrix.
    Y : ndarray, shape (q, d)
        Constraint rows (symmetric: ``-y <= Y e <= y``).
    y : ndarray, shape (q,)
        Positive bounds.
    max_iterations : int
    tol : float
        A row ``g' e <= 1`` is redundant when its maximum over the current set is ``<= 1 + tol``.

    Returns
    -------
    InvariantSet
        Rows normalized to right-hand side 1, redundant rows removed.

    Raises
    ------
    SetComputationError
        If the iteration does not terminate within ``max_iterations``.
    """
    t0 = time.perf_counter()
    A_cl = np.asarray(A_cl, dtype=float)
    d = A_cl.shape[0]
    lp = _LP()
    M = _normalize(Y, y)
    G = [g for g in M if np.linalg.norm(g) > 1e-14]
    generated = len(M)
    pool = np.zeros((1, d))  # points known to lie in the current set
    box = np.full(d, np.inf)  # outer bounding box half-widths of the current set

    def refresh_box() -> None:
        nonlocal pool
        Gm = np.array(G)
        for i in range(d):
            val, x = lp.maximize(np.eye(d)[i], Gm)
            box[i] = val
            if x is not None:
                pool = np.vstack([pool, x])

    refresh_box()
    for k in range(1, max_iterations + 1):
        M = M @ A_cl
        generated += len(M)
        added = False
        for g in M:
            a = np.abs(g)
            if np.linalg.norm(g) <= 1e-14:
                continue
            fin = a > 0
            if np.all(np.isfinite(box[fin])) and float(a[fin] @ box[fin]) <= 1.0 + tol:
                continue  # redundant by the bounding box, no LP needed
            if np.max(np.abs(pool @ g)) <= 1.0 + tol:
                val, x = lp.maximize(g, np.array(G))
                if val <= 1.0 + tol:
                    continue
                if x is not None:
                    pool = np.vstack([pool, x / val])  # on the new boundary, inside
            G.append(g)
            pool = pool[np.abs(pool @ g) <= 1.0 + tol]
            added = True
        if not added:
            Gp = _prune(np.array(G), lp, tol)
            log.debug("Gilbert-Tan: d=%d, %d iterations, %d rows", d, k, len(Gp))
            return _symmetric_set(Gp, k, t0, generated, lp.solves)
        if k % 4 == 0:
            refresh_box()
    raise SetComputationError(f"Gilbert-Tan iteration did not terminate in {max_iterations} steps")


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


# ------------------------------------------------------------------------------ set comparisons


def set_contains_set(outer: InvariantSet, inner: InvariantSet, tol: float = 1e-7) -> bool:
    """True when ``inner`` is a subset of ``outer`` (one LP per row of ``outer``)."""
    for H_row, h_row in zip(outer.H, outer.h, strict=True):
        res = linprog(-H_row, A_ub=inner.H, b_ub=inner.h, bounds=(None, None), method="highs")
        if res.status == 3:
            return False
        if res.status != 0:
            raise SetComputationError(f"LP failed: {res.message}")
        if -res.fun > h_row + tol * max(1.0, abs(h_row)):
            return False
    return True


def vertices(xi: InvariantSet) -> np.ndarray:
    """Vertices of a bounded polytope containing the origin in its interior, shape (q, d)."""
    hs = np.hstack([xi.H, -xi.h[:, None]])
    if xi.dim == 1:
        lo = -np.min(xi.h[xi.H[:, 0] < 0] / -xi.H[xi.H[:, 0] < 0, 0])
        hi = np.min(xi.h[xi.H[:, 0] > 0] / xi.H[xi.H[:, 0] > 0, 0])
        return np.array([[lo], [hi]])
    V = HalfspaceIntersection(hs, np.zeros(xi.dim)).intersections
    # de-duplicate (degenerate vertices are reported once per facet combination)
    V = V[np.lexsort(np.round(V, 9).T[::-1])]
    keep = np.r_[True, np.any(np.abs(np.diff(V, axis=0)) > 1e-9, axis=1)]
    return V[keep]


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


# ---------------------------------------------------------------------------------- validation


def _full_vertices(design: SetsDesign, rng: np.random.Generator, budget: int) -> np.ndarray:
    """Vertices of Xi in the full state (all of them if there are at most ``budget``)."""
    n = design.model.n_states
    if not design.decoupled:
        return vertices(design.xi)
    per_axis = [vertices(s) for s in design.xi_axes]
    total = int(np.prod([len(v) for v in per_axis]))
    if total <= budget:
        combos = list(product(*[range(len(v)) for v in per_axis]))
    else:  # every per-axis vertex at least once, the rest random (axes are independent)
        m = max(len(v) for v in per_axis)
        combos = [tuple(i % len(v) for v in per_axis) for i in range(m)]
        extra = budget - m
        combos += [tuple(int(rng.integers(len(v))) for v in per_axis) for _ in range(extra)]
    out = np.zeros((len(combos), n))
    for r, c in enumerate(combos):
        for j, ix in enumerate(design.axis_index):
            out[r, ix] = per_axis[j][c[j]]
    return out


def _sample_inside(xi: InvariantSet, lo, hi, count: int, rng: np.random.Generator) -> np.ndarray:
    got: list[np.ndarray] = []
    have = 0
    for _ in range(1000):
        if have >= count:
            break
        X = rng.uniform(lo, hi, size=(4 * count, len(lo)))
        X = X[xi.contains(X, tol=0.0)]
        got.append(X)
        have += len(X)
    if have < count:
        raise SetComputationError("could not sample the interior of Xi")
    return np.vstack(got)[:count]


def _stop_excess(design: SetsDesign, X0: np.ndarray, steps: int) -> tuple[np.ndarray, ...]:
    """Stops from error states X0 (q, n) for ``steps`` steps, streamed (no trajectory stored).

    Returns
    -------
    excess : ndarray, shape (q,)
        Largest relative excess over (3)(8) along each stop (``<= 0`` means within limits).
    peak_p, peak_v, peak_a : float
        Largest |position error|, |speed|, |emergency input| over all stops.
    """
    m, L = design.model, design.limits
    A_cl_T = design.controller.closed_loop_A.T
    K_T = design.controller.K.T
    x = np.asarray(X0, dtype=float)
    peak = np.abs(x)
    peak_u = np.abs(x @ K_T)
    for _ in range(steps):
        x = x @ A_cl_T
        np.maximum(peak, np.abs(x), out=peak)
        np.maximum(peak_u, np.abs(x @ K_T), out=peak_u)
    p = peak[:, m.pos].max(axis=1)
    v = peak[:, m.vel].max(axis=1)
    a = peak_u.max(axis=1)
    excess = (
        np.maximum(np.maximum(p / L.emergency_box_m, v / L.v_emergency_m_s), a / L.a_emergency_m_s2)
        - 1.0
    )
    return excess, float(p.max()), float(v.max()), float(a.max())


def _zone_trials(design: SetsDesign, rng: np.random.Generator, trials: int, steps: int):
    """Two vehicles at protection-zone distance; i stops, j makes one worst-case step first.

    All trials are simulated at once. Returns (trials, violations, min distance, overshoot).
    """
    m, L = design.model, design.limits
    na, Ts = m.n_axes, m.period_s
    w = design.zone.half_width_m
    b = design.xi_v.box_bound_m_s
    ctrl = design.controller
    t = np.arange(trials)
    axis = t % na
    sign = np.where((t // na) % 2 == 0, 1.0, -1.0)
    head_on = t < 2 * na  # deterministic worst cases first: head-on at the Xi_v bound
    pj = np.where(head_on[:, None], 0.0, rng.uniform(-2 * w, 2 * w, (trials, na)))
    pj[t, axis] = sign * 2 * w
    toward = -np.sign(pj)
    toward[toward == 0] = 1.0
    vi = np.where(head_on[:, None], -toward * b, rng.uniform(-b, b, (trials, na)))
    vj = np.where(head_on[:, None], toward * b, rng.uniform(-b, b, (trials, na)))
    vi[t, axis] = -toward[t, axis] * b[axis]  # closing at the bound along the separating axis
    vj[t, axis] = toward[t, axis] * b[axis]
    xi0 = np.zeros((trials, m.n_states))
    xj0 = np.zeros((trials, m.n_states))
    xi0[:, m.vel] = vi
    xj0[:, m.pos], xj0[:, m.vel] = pj, vj
    uj = np.zeros((trials, m.n_inputs))
    uj[:, :na] = toward * L.a_emergency_m_s2  # worst-case step straight at i
    xj1 = m.step(xj0, uj)
    ri, rj = ctrl.reference(xi0), ctrl.reference(xj1)
    ti = ctrl.simulate(xi0, ri, steps + 1)  # (steps + 2, trials, n)
    tj = np.concatenate([xj0[None], ctrl.simulate(xj1, rj, steps)])
    ui = ctrl.u(ti[:-1], ri)
    uj_all = np.concatenate([uj[None], ctrl.u(tj[1:-1], rj)])
    overshoot = float(np.max(np.abs(tj[1:, :, m.pos] - rj[None, :, m.pos]))) - L.emergency_box_m
    if m.name == "double_integrator":  # also between samples (ZOH accelerations)
        sub = 10
        fine = double_integrator(Ts / sub, na)
        pi_f = _fine_positions(fine, ti, ui, sub)
        pj_f = _fine_positions(fine, tj, uj_all, sub)
    else:
        pi_f, pj_f = ti[..., m.pos], tj[..., m.pos]
    dist = np.min(np.linalg.norm(pi_f - pj_f, axis=-1), axis=0)  # (trials,)
    bad = int(np.sum(dist < design.protection.collision_distance_m))
    return trials, bad, float(np.min(dist)), max(overshoot, 0.0)


def _fine_positions(fine: LinearModel, traj: np.ndarray, inputs: np.ndarray, sub: int):
    """Positions at ``sub`` points per period: traj (T + 1, q, n), inputs (T, q, m)."""
    na = fine.n_axes
    pts = [traj[:-1, :, :na]]
    xs = traj[:-1, :, : 2 * na]
    for _ in range(1, sub):
        xs = xs @ fine.A.T + inputs[..., :na] @ fine.B.T
        pts.append(xs[..., :na])
    pts.append(traj[-1:, :, :na])
    return np.concatenate(pts)


def validate(design: SetsDesign, n_samples: int = 1000, seed: int = 0) -> Validation:
    """Simulate emergency stops from Xi and two-vehicle encounters at zone distance.

    1. The vertices of Xi (all of them if there are at most ``n_samples``, else every per-axis
       vertex and random combinations) and ``n_samples`` uniform samples of Xi are stopped by
       (5) for 10x the 2 % settling time; each stop must keep ``|p - p(t_e)|_inf <= r_er``,
       ``|v| <= v_er`` and ``|K e| <= a_er`` (relative tolerance 1e-7).
    2. Tightness: a start at position 0 with speed 1.01 times the Xi_v bound of one axis (0 on
       the others) must violate some limit, for every axis.
    3. Protection zone: vehicle i stops at once; vehicle j, ``2 w`` away along some axis (random
       offsets on the others, speeds in the Xi_v box, head-on at the bound first), first makes
       one step with ``a_er`` straight at i and then stops; their distance, also between samples,
       must never fall below the collision distance.

    Parameters
    ----------
    design : SetsDesign
    n_samples : int
        Uniform samples of Xi (simulated in addition to its vertices).
    seed : int

    Returns
    -------
    Validation
    """
    rng = np.random.default_rng(seed)
    m = design.model
    settling = design.controller.settling_steps(0.02)
    steps = 10 * settling
    V = _full_vertices(design, rng, budget=max(n_samples, 1))
    lo, hi = V.min(axis=0), V.max(axis=0)
    X = np.vstack([V, _sample_inside(design.xi, lo, hi, n_samples, rng)])
    excess, peak_p, peak_v, peak_a = _stop_excess(design, X, steps)
    violations = int(np.sum(excess > 1e-7))
    b = design.xi_v.box_bound_m_s
    starts = np.zeros((m.n_axes, m.n_states))
    starts[np.arange(m.n_axes), m.vel.start + np.arange(m.n_axes)] = 1.01 * b
    tight = int(np.sum(_stop_excess(design, starts, steps)[0] > 1e-9))
    trials, bad, min_d, over = _zone_trials(design, rng, 12 * m.n_axes + 40, steps)
    return Validation(
        samples=int(len(X)),
        vertices=int(len(V)),
        violations=violations,
        steps=steps,
        settling_steps=settling,
        max_position_m=peak_p,
        max_speed_m_s=peak_v,
        max_accel_m_s2=peak_a,
        tight_axes=tight,
        n_axes=m.n_axes,
        zone_trials=trials,
        zone_violations=bad,
        zone_min_distance_m=float(min_d),
        neighbour_overshoot_m=float(over),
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
