"""Reachable sets and bounds for P_i(t) (:mod:`companion.local_problem`): the emergency
rollout of a neighbour (the ELSE branch of (16)), the reachable position intervals that give the
big-M values and the pruning, the exact reachable ranges of any output of a linear model under
the input box (which also show which (16c)(16d) rows cannot bind), and the extents of Xi_v.

Pure: arrays in, arrays out (small caches keyed by the model's matrices).
"""

from __future__ import annotations

import math

import numpy as np

from companion.local_problem_types import LocalProblemParams
from companion.model import LinearModel

__all__ = [
    "emergency_rollout",
    "free_response_spread",
    "reachable_intervals",
    "reachable_outputs_linear",
    "reachable_intervals_linear",
    "xi_box",
    "speed_boxes",
    "xi_extents",
]


def emergency_rollout(
    model: LinearModel, K: np.ndarray, x0: np.ndarray, r_e: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Prediction of a vehicle in emergency, the ELSE branch of (16): ``u = -K (x - r_e)`` (4).

    Returns states (N + 1, 2 n) and inputs (N, n).
    """
    xs = np.empty((horizon + 1, model.n_states))
    us = np.empty((horizon, model.n_inputs))
    xs[0] = x0
    for k in range(horizon):
        us[k] = -K @ (xs[k] - r_e)
        xs[k + 1] = model.A @ xs[k] + model.B @ us[k]
    return xs, us


def reachable_intervals(
    x0: np.ndarray,
    period_s: float,
    horizon: int,
    a_max: float,
    v_max: np.ndarray,
    b_pos: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-axis reachable position intervals of the double integrator (1).

    Under ``|u| <= a_max`` and ``|v_k| <= v_max`` (k >= 1), the largest position at step k comes
    from the greedy input ``u = clip((v_max - v)/Ts, -a_max, a_max)`` (position is increasing in
    every earlier velocity), the smallest symmetrically.

    ``b_pos`` is the input's gain on the position, ``Ts^2 / 2`` (the default) for (1) and
    ``Ts^2 / 2 + L Ts`` for the stop point ``p + L v`` of the robust design
    (:func:`di_position_gain`). The greedy stays exact: ``u_j``'s weight in the position of
    step k, ``b_pos + Ts^2 (k - 1 - j)``, falls with j, so the position is a sum of the input's
    partial sums with non-negative weights, and the greedy input makes every partial sum as
    large as the speed box allows.

    Parameters
    ----------
    x0 : ndarray, shape (m, 2 n)
        Current states of m vehicles.
    v_max : ndarray, shape (m, n)

    Returns
    -------
    lo, hi : ndarray, shape (m, N + 1, n)
    """
    n = x0.shape[1] // 2
    m = x0.shape[0]
    Ts = period_s
    # rows 0..m-1 the upper extreme, m..2m-1 the lower one, stepped together
    pos = np.concatenate([x0[:, :n], x0[:, :n]])
    vel = np.concatenate([x0[:, n:], x0[:, n:]])
    target = np.concatenate([np.broadcast_to(v_max, (m, n)), -np.broadcast_to(v_max, (m, n))])
    out = np.empty((2 * m, horizon + 1, n))
    out[:, 0] = pos
    b = 0.5 * Ts**2 if b_pos is None else b_pos  # the input's gain on the position
    for k in range(horizon):
        u = np.clip((target - vel) / Ts, -a_max, a_max)
        pos = pos + Ts * vel + b * u
        vel = vel + Ts * u
        out[:, k + 1] = pos
    return out[m:], out[:m]


def di_position_gain(model: LinearModel) -> float | None:
    """The input's gain on the position, ``b`` of ``p+ = p + Ts v + b u``, when ``model`` is the
    double integrator per axis (``b = Ts^2 / 2``) or its stop-point form (``b = Ts^2 / 2 + L
    Ts``, docs/ROBUST.md); None for any other model (a lag's further states)."""
    n, T = model.n_axes, model.period_s
    if model.n_states != 2 * n or model.n_inputs != n:
        return None
    A_di = np.block([[np.eye(n), T * np.eye(n)], [np.zeros((n, n)), np.eye(n)]])
    b = float(model.B[0, 0])
    B_di = np.vstack([b * np.eye(n), T * np.eye(n)])
    if b < 0.5 * T * T - 1e-12:
        return None
    if not (np.allclose(model.A, A_di, atol=1e-12) and np.allclose(model.B, B_di, atol=1e-12)):
        return None
    return b


_REACH_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def reachable_outputs_linear(
    model: LinearModel, C: np.ndarray, x0: np.ndarray, horizon: int, a_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ranges of the outputs ``y_k = C x_k`` of a linear model under ``|u_j| <= a_max``.

    ``y_k = C A^k x0 + sum_{j<k} C A^(k-1-j) B u_j``. The input box is separable (each
    ``u_j`` component on its own interval), so the largest ``y_k`` row is the free response
    plus ``a_max`` times the absolute sum of that row's impulse responses (the support
    function of the reachable set under the input box, no LP), the smallest minus the same.
    Exact for the input box alone; other constraints (speed box, Xi_v) only shrink the set,
    so the ranges stay valid outer bounds of every feasible plan of P_i(t).

    Parameters
    ----------
    C : ndarray, shape (r, nx)
    x0 : ndarray, shape (m, nx)

    Returns
    -------
    centre, half : ndarray, shapes (m, N + 1, r) and (N + 1, r): ``y_k`` ranges over
    ``centre -+ half``.
    """
    C = np.asarray(C, dtype=float)
    key = (model.A.tobytes(), model.B.tobytes(), C.tobytes(), C.shape, horizon)
    hit = _REACH_CACHE.get(key)
    if hit is None:
        nx = model.n_states
        free = np.empty((horizon + 1, C.shape[0], nx))
        spread = np.zeros((horizon + 1, C.shape[0]))
        Ak = np.eye(nx)
        for k in range(horizon + 1):
            free[k] = C @ Ak
            Ak = model.A @ Ak
        # impulse responses C A^j B, summed in absolute value up to k - 1
        Mj = model.B.copy()
        acc = np.zeros((C.shape[0], model.n_inputs))
        for k in range(1, horizon + 1):
            acc = acc + np.abs(C @ Mj)
            spread[k] = acc.sum(axis=1)
            Mj = model.A @ Mj
        hit = _REACH_CACHE[key] = (free, spread)
    free, spread = hit
    centre = np.einsum("kaj,mj->mka", free, np.asarray(x0, dtype=float))
    return centre, a_max * spread


def free_response_spread(
    model: LinearModel, C: np.ndarray, spread: np.ndarray, horizon: int
) -> np.ndarray:
    """How far the outputs ``y_k = C x_k`` move when ``x_0`` moves within ``-+ spread``:
    ``|C A^k| spread`` (the support function of the box), shape (m, N + 1, r) for ``spread``
    (m, nx). Added to :func:`reachable_outputs_linear`'s half-widths, the ranges stay exact
    outer bounds for an initial state known only within that box."""
    C = np.asarray(C, dtype=float)
    key = ("abs_free", model.A.tobytes(), C.tobytes(), C.shape, horizon)
    free = _REACH_CACHE.get(key)
    if free is None:
        nx = model.n_states
        free = np.empty((horizon + 1, C.shape[0], nx))
        Ak = np.eye(nx)
        for k in range(horizon + 1):
            free[k] = np.abs(C @ Ak)
            Ak = model.A @ Ak
        _REACH_CACHE[key] = free
    return np.einsum("kaj,mj->mka", free, np.asarray(spread, dtype=float))


def reachable_intervals_linear(
    model: LinearModel, x0: np.ndarray, horizon: int, a_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """Outer bounds of the reachable positions of any linear model under ``|u| <= a_max``.

    :func:`reachable_outputs_linear` with ``C = [I 0]``: exact under the input box alone
    (the speed box is ignored, so it is looser than :func:`reachable_intervals`, which is
    exact for the double integrator with its speed box); big-M values only need a valid bound.

    Parameters
    ----------
    x0 : ndarray, shape (m, nx)

    Returns
    -------
    lo, hi : ndarray, shape (m, N + 1, n)
    """
    n = model.n_axes
    C = np.eye(model.n_states)[:n]
    centre, half = reachable_outputs_linear(model, C, x0, horizon, a_max)
    return centre - half[None], centre + half[None]


def xi_box(H: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-axis bounds (lo, hi), each (n,), when Xi_v = {H v <= h} is an axis-aligned box (every
    row of H has one nonzero, every axis is bounded both ways); else None."""
    if H.size == 0:
        return None
    n = H.shape[1]
    nz = H != 0.0
    if not np.all(nz.sum(axis=1) == 1):
        return None
    n = H.shape[1]
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    for r in range(H.shape[0]):
        a = int(np.flatnonzero(nz[r])[0])
        bound = h[r] / H[r, a]
        if H[r, a] > 0:
            hi[a] = min(hi[a], bound)
        else:
            lo[a] = max(lo[a], bound)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        return None  # unbounded or empty: keep the rows and let HiGHS decide
    return lo, hi


def speed_boxes(params: LocalProblemParams, relax: bool) -> np.ndarray:
    """Per-axis speed bound (n,) of a nominal vehicle for the reachable sets."""
    n = params.n_axes
    if relax:
        return np.full(n, params.v_emergency_m_s)
    vmax = np.full(n, params.v_nominal_m_s)
    if params.xi_v_H.size == 0:
        return vmax
    return np.minimum(vmax, xi_extents(params))


_XI_CACHE: dict[tuple, np.ndarray] = {}


def xi_extents(params: LocalProblemParams) -> np.ndarray:
    """Largest ``|v_a|`` over Xi_v per axis (n,), by LP, cached by (H, h)."""
    key = (
        params.xi_v_H.tobytes(),
        params.xi_v_h.tobytes(),
        params.xi_v_H.shape,
        params.xi_v_symmetric,
    )
    if key in _XI_CACHE:
        return _XI_CACHE[key]
    from scipy.optimize import linprog

    n = params.n_axes
    m = params.xi_v_H.shape[1]  # velocities first, then further states (augmented model)
    ext = np.empty(n)
    for a in range(n):
        best = 0.0
        for sg in (1.0, -1.0):
            c = np.zeros(m)
            c[a] = -sg
            H, h = params.xi_v_H, params.xi_v_h
            if params.xi_v_symmetric:
                H, h = np.vstack([H, -H]), np.tile(h, 2)
            res = linprog(c, A_ub=H, b_ub=h, bounds=[(None, None)] * m)
            val = -res.fun if res.status == 0 else math.inf
            best = max(best, val)
        ext[a] = best
    _XI_CACHE[key] = ext
    return ext
