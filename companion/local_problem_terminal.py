"""Braking terminal set of P_i(t) (docs/LIVENESS.md, section 4): the off-line part.

X_f = { x_N : for every obstacle a side (axis a, sign sigma) with
``sigma p_a - D(-sigma v_a) >= c`` }: the vehicle can still brake to rest before the face of
the obstacle's margin, braking at the nominal ``a`` of P_i(t). ``D`` is the braking distance of
the discrete double integrator, ``u = -a`` while the approach speed ``w >= a Ts``, then
``u = -w / Ts``: with the grid ``w_i = i a Ts`` it is ``D_i = a Ts^2 i^2 / 2``, and ``D`` here
is the piecewise-linear interpolation of these points (0 for ``w <= 0``). Being convex, it is
the maximum of its chord lines, so the condition is one linear row per chord and side (plus
``sigma p_a >= c``), all sharing the side's binary.

Recursive feasibility: for w on ``[w_i, w_{i+1}]`` with ``w = (i + lambda) a Ts``,
``D(w) - D(w - a Ts) = a Ts^2 (i + lambda) - a Ts^2 / 2 = w Ts - a Ts^2 / 2``, exactly the
distance one braking step covers (and ``D(w) = w Ts / 2`` for ``w < a Ts``, the last partial
step). So extending a plan by braking every axis (``|u| <= a``, speeds shrinking: inside the
speed box and a box Xi_v) keeps every obstacle's side and its terminal row at N + 1: the
shifted plan stays feasible. Braking is time-optimal, unlike a stop under the slow emergency
gain (measured: the gain's invariant set as X_f kept the recursive-feasibility test green
but cost two liveness scenarios their formation). Neighbours are not covered (their
predictions have no terminal set).

Only for the double integrator ``p+ = p + Ts v + Ts^2/2 u`` per axis with a box Xi_v: the
paper's design (the robust design's belief model has further states). Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.local_problem_bounds import xi_box
from companion.local_problem_types import LocalProblemParams

__all__ = ["TERMINAL_CLEARANCE_M", "TerminalDesign", "terminal_design"]

TERMINAL_CLEARANCE_M = 1e-5  # [m] the braking point stays this far outside every margin


@dataclass(frozen=True)
class TerminalDesign:
    """Rows of X_f, the same on every axis: for side (a, sigma) and row t,
    ``sigma p_a + slope[t] sigma v_a >= c + icpt[t]`` (t rows, the first ``sigma p_a >= c``);
    ``v_max`` the largest planned speed per axis [m/s] (bounds of the rows' values)."""

    slope: np.ndarray  # (t,) [s]
    icpt: np.ndarray  # (t,) [m]
    v_max: float


def terminal_design(p: LocalProblemParams) -> TerminalDesign | None:
    """Rows of X_f for ``p``, or None when the design does not fit (see the module doc)."""
    n, nx = p.n_axes, p.n_states
    if nx != 2 * n:
        return None
    T = p.model.period_s
    A, B = p.model.A, p.model.B
    A_di = np.block([[np.eye(n), T * np.eye(n)], [np.zeros((n, n)), np.eye(n)]])
    B_di = np.vstack([0.5 * T * T * np.eye(n), T * np.eye(n)])
    if not (np.allclose(A, A_di, atol=1e-12) and np.allclose(B, B_di, atol=1e-12)):
        return None
    H = np.vstack([p.xi_v_H, -p.xi_v_H]) if p.xi_v_symmetric else p.xi_v_H
    hh = np.tile(p.xi_v_h, 2) if p.xi_v_symmetric else p.xi_v_h
    box = xi_box(H, hh) if H.shape[1] == n else None
    if box is None:
        return None
    keep = 1.0 - p.xi_v_plan_margin
    v_max = float(min(p.v_nominal_m_s, keep * np.max(np.abs(np.concatenate(box)))))
    a = p.a_nominal_m_s2
    if not (a > 0.0 and v_max > 0.0):
        return None
    m = max(1, math.ceil(v_max / (a * T) - 1e-12))  # chords on [i a T, (i + 1) a T]
    i = np.arange(m, dtype=float)
    # D(w) over the chord i: D_i + (w - w_i) T (2 i + 1) / 2, w_i = i a T
    slope = np.concatenate([[0.0], T * (2.0 * i + 1.0) / 2.0])
    icpt = np.concatenate([[0.0], -a * T * T * (i * i + i) / 2.0])
    # the row is sigma p - D(w) >= c with w = -sigma v: sigma p + slope sigma v >= c + icpt
    for arr in (slope, icpt):
        arr.setflags(write=False)
    return TerminalDesign(slope, icpt, v_max)
