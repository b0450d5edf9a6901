"""Braking terminal set of P_i(t) (docs/LIVENESS.md, section 4): the off-line part.

X_f = { x_N : a stop point r with e = x_N - (r, 0) in Xi_nom and the closed-loop stop
from e, ``p(j) = r + C A_cl^j e`` (j >= 0, ``A_cl = A - B K``), clear of every obstacle }.

Xi_nom is the maximal positively invariant set of ``e+ = A_cl e`` under the *nominal* limits
of P_i(t) (``|K e| <= a_nominal``, the planned speed box and box Xi_v), so extending a plan
by ``u_N = -K (x_N - (r, 0))`` is admissible in P_i(t + Ts) and keeps x_{N+1} in X_f with the
same r: the shifted plan stays feasible. The clearance rows are, per obstacle side,
``sigma (p(j))_a >= c`` for all j; their coefficient points ``(alpha_j, beta_j)`` (the first
row of the per-axis ``A_cl^j``) lie on a decaying spiral towards ``(0, 0)`` (j = inf: r
itself), and a row that is linear in (alpha, beta) holds on the convex hull of the points
where it holds, so only the hull vertices are kept (the same for the rows of Xi_nom). The
vertices are spiral points themselves, which keeps the set invariant (the rows at a
vertex, applied to ``A_cl e``, are the rows of the next spiral point); a coarser enclosing
polygon would be a smaller set but not an invariant one (measured: it kept the 5 failures).
Paper preset: 18 Xi_nom rows and 63 clearance rows per axis.

Only for the double integrator with a per-axis (decoupled) K and a box Xi_v: the paper's
design. Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from companion.local_problem_bounds import xi_box
from companion.local_problem_types import LocalProblemParams

__all__ = ["TERMINAL_CLEARANCE_M", "TerminalDesign", "terminal_design"]

TERMINAL_CLEARANCE_M = 1e-5  # [m] the stop stays this far outside every obstacle margin
_STEPS = 2000  # powers of A_cl generated (400 s at Ts = 0.2: the spiral is below 1e-12)


@dataclass(frozen=True)
class TerminalDesign:
    """Per-axis rows of the terminal set (n axes, same row count on every axis).

    ``inv`` (n, r, 2): Xi_nom = { (e_p, e_v) per axis : inv[a] @ (e_p, e_v) <= 1 };
    ``tail`` (n, t, 2): the (alpha, beta) of the kept clearance rows, position
    ``r + alpha e_p + beta e_v``; ``ep_max`` (n,): the largest |e_p| in Xi_nom [m];
    ``dev`` (n, t, 2): the [min, max] over Xi_nom of each clearance row's position minus
    p_N, ``(alpha - 1) e_p + beta e_v`` [m] (big-M and pruning).
    """

    inv: np.ndarray
    tail: np.ndarray
    ep_max: np.ndarray
    dev: np.ndarray


def _hull_points(P: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull of the 2-D points P (m, 2)."""
    hull = ConvexHull(P)
    return P[np.sort(hull.vertices)]


def terminal_design(p: LocalProblemParams) -> TerminalDesign | None:
    """Rows of X_f for ``p``, or None when the design does not fit (see the module doc)."""
    n, nx = p.n_axes, p.n_states
    if nx != 2 * n:
        return None
    K = p.K_emergency
    A, B = p.model.A, p.model.B
    H = np.vstack([p.xi_v_H, -p.xi_v_H]) if p.xi_v_symmetric else p.xi_v_H
    hh = np.tile(p.xi_v_h, 2) if p.xi_v_symmetric else p.xi_v_h
    box = xi_box(H, hh) if H.shape[1] == n else None
    if box is None:
        return None
    keep = 1.0 - p.xi_v_plan_margin
    invs, tails, epm = [], [], []
    for a in range(n):
        ix = [a, n + a]
        off = K[a].copy()
        off[ix] = 0.0
        if np.any(off != 0.0) or np.any(A[np.ix_(ix, [c for c in range(nx) if c not in ix])]):
            return None
        Aa = A[np.ix_(ix, ix)]
        Ba = B[ix, a]
        Ka = K[a, ix]
        Acl = Aa - np.outer(Ba, Ka)
        vb = min(p.v_nominal_m_s, keep * box[1][a], -keep * box[0][a])
        Y = np.array([[0.0, 1.0 / vb], Ka / p.a_nominal_m_s2])
        G, T = [], []
        Pj = np.eye(2)
        for _ in range(_STEPS):
            G.append(Y @ Pj)
            T.append(Pj[0])
            Pj = Acl @ Pj
        if np.max(np.abs(Pj)) > 1e-9:
            return None  # A_cl not (fast enough) stable
        G = np.vstack(G)
        invs.append(_hull_points(np.vstack([G, -G])))
        tails.append(_hull_points(np.vstack([np.array(T), np.zeros((1, 2))])))
    n_inv = max(len(g) for g in invs)
    n_tail = max(len(t) for t in tails)
    # pad with repeated rows (the same row twice is harmless) to one shape per axis
    inv = np.stack([np.vstack([g, np.repeat(g[:1], n_inv - len(g), 0)]) for g in invs])
    tail = np.stack([np.vstack([t, np.repeat(t[:1], n_tail - len(t), 0)]) for t in tails])
    dev = np.empty((n, n_tail, 2))

    def lp_max(a: int, c: np.ndarray) -> float | None:
        res = linprog(-c, A_ub=inv[a], b_ub=np.ones(n_inv), bounds=[(None, None)] * 2)
        return None if res.status != 0 else -float(res.fun)

    for a in range(n):
        e = lp_max(a, np.array([1.0, 0.0]))
        if e is None:
            return None
        epm.append(e)
        for t in range(n_tail):
            c = np.array([tail[a, t, 0] - 1.0, tail[a, t, 1]])
            hi, lo = lp_max(a, c), lp_max(a, -c)
            if hi is None or lo is None:
                return None
            dev[a, t] = (-lo - 1e-9, hi + 1e-9)
    ep = np.array(epm)
    for arr in (inv, tail, ep, dev):
        arr.setflags(write=False)
    return TerminalDesign(inv, tail, ep, dev)
