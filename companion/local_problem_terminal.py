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

Stop-point coordinates (docs/ROBUST.md, "A stop point ahead"): the robust design on a
double-integrator belief plans ``s = p + L v`` (``L`` the stop lead), so ``s+ = s + Ts v +
(Ts^2/2 + L Ts) u``, and its obstacle rows keep the stop point out of the margin at every
step. X_f then asks that every stop point of the braking stays out, not only the rest point:
with ``w = -sigma v`` the approach speed, ``sigma p = sigma s + L w``, and after ``j`` full
braking steps (``w >= j a Ts``) the stop point is at ``sigma s - (j Ts w - a Ts^2 j^2/2 - L j a
Ts)``: one row per ``j`` (slope ``j Ts``, intercept ``-a Ts^2 j^2/2 - L j a Ts``). At rest the
stop point is the position, ``sigma s + L w - D(w)``: the chord rows with their slope less
``L``. A row of a ``j`` beyond the braking's length is implied by the rest rows (``j Ts w -
a Ts^2 j^2/2`` is a supporting line of the convex ``D``), so nothing is lost. Moving away
(``w < 0``), the chord rows give ``sigma s >= c + (L - Ts/2)|w|``, which holds the rest point
``sigma s - L|w| + D(|w|)`` (``D(u) >= u Ts/2``) and is kept by a braking step. The braking is
the same time-invariant sequence from every point on it, so X_f is kept one step on, as
before. With ``L = 0`` the ``j`` rows are implied by the chords and are left out: the rows
above.

Only for that double integrator (``p+ = p + Ts v + (Ts^2/2 + L Ts) u``, ``L >= 0``) per axis
with a box Xi_v: the paper's design and the robust design on a belief without a lag (the
lag's further states would need another braking law). Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.local_problem_bounds import di_position_gain, xi_box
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
    n = p.n_axes
    T = p.model.period_s
    b_pos = di_position_gain(p.model)
    if b_pos is None:
        return None
    lead = max((b_pos - 0.5 * T * T) / T, 0.0)  # the stop lead of stop-point coordinates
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
    # D(w) over the chord i: D_i + (w - w_i) T (2 i + 1) / 2, w_i = i a T; the rest point is
    # sigma s + L w - D(w) >= c with w = -sigma v: sigma s + (slope - L) sigma v >= c + icpt
    slope = [np.concatenate([[0.0], T * (2.0 * i + 1.0) / 2.0 - lead])]
    icpt = [np.concatenate([[0.0], -a * T * T * (i * i + i) / 2.0])]
    if lead > 0.0:  # the stop points on the way (module doc), j = 1..m full braking steps
        j = np.arange(1, m + 1, dtype=float)
        slope.append(j * T)
        icpt.append(-a * T * T * j * j / 2.0 - lead * j * a * T)
    slope_a, icpt_a = np.concatenate(slope), np.concatenate(icpt)
    for arr in (slope_a, icpt_a):
        arr.setflags(write=False)
    return TerminalDesign(slope_a, icpt_a, v_max)
