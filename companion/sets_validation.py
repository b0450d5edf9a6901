"""Validation of an emergency-stop design by simulation (:func:`validate`).

Given a :class:`companion.sets.SetsDesign`, stops are simulated from the vertices and from
uniform samples of Xi (each must stay inside the emergency limits (3) and region (8)), the
tightness of the Xi_v box bounds is checked, and two vehicles at protection-zone distance are
flown through the worst case of Section V (one stops, the other makes one worst-case step
first). :func:`companion.sets.design_sets_for` runs it on every design it returns; the result
is :class:`Validation`.

Pure (arrays in, arrays out); no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product
from typing import TYPE_CHECKING

import numpy as np

from companion.model import LinearModel, double_integrator
from companion.sets_polytope import InvariantSet, SetComputationError, vertices

if TYPE_CHECKING:
    from companion.sets import SetsDesign

__all__ = ["Validation", "validate"]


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
