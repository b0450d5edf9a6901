"""Symmetric polytopes ``{x : |G x| <= 1}`` and the maximal positively invariant set (Gilbert-Tan).

:func:`maximal_invariant_set` computes the maximal positively invariant set of a Schur-stable
``e+ = A_cl e`` inside ``|Y e| <= y`` by the Gilbert-Tan iteration (E. G. Gilbert and K. T. Tan,
"Linear systems with state and control constraints: the theory and application of maximal
output admissible sets", IEEE TAC 36(9), 1991): ``O_0 = {|Y e| <= y}``,
``O_k = O_{k-1} ∩ {|Y A_cl^k e| <= y}``, stopping at the first k whose new rows are all
redundant for ``O_{k-1}``, which then equals ``O_inf``. Redundancy is decided by linear programs
(HiGHS through :func:`scipy.optimize.linprog`), and a final pass removes rows made redundant by
later ones. The set is symmetric (``e in O <=> -e in O``), so every row is kept as a pair
``-1 <= g' e <= 1`` and one LP decides both halves.

Also here: the LP helper and redundancy removal that the robust design reuses, the vertices of
a polytope and the containment test of two polytopes. :mod:`companion.sets` applies all this to
the emergency stop (Xi (6)(8)); it re-exports every name of this module.

Pure apart from ``time.perf_counter`` for the reported computation times; no I/O.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

__all__ = [
    "SetComputationError",
    "InvariantSet",
    "maximal_invariant_set",
    "set_contains_set",
    "vertices",
]

log = logging.getLogger("companion.sets")  # the name it logged under before the split

_TOL = 1e-9  # redundancy / containment tolerance on normalized rows (right-hand side 1)


class SetComputationError(RuntimeError):
    """The Gilbert-Tan iteration did not terminate, or an LP failed unexpectedly."""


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
