"""Local problem P_i(t) of Borrelli, Keviczky and Balas: (16) with the slacks (19)-(22), in HiGHS.

One highspy model per *structure* (horizon N, neighbour count, obstacle count, planar or 3-D) is
built once and cached (:class:`LocalProblemCache`); each step changes only column bounds, row
bounds and the big-M coefficients of the free binaries, in batches. Everything else (the logic
state of the neighbours, the hybrid speed relaxation, which pairs can meet) is expressed through
bounds, so the structure never changes with the emergency pattern.

Formulation (the only place where each constraint family lives is :class:`_Structure`):

* Variables: states ``x_k^v`` (k = 0..N) and inputs ``u_k^v`` (k = 0..N-1) of vehicle i (v = 0)
  and of each neighbour (v = 1..k); per pair and step a slack ``eps`` (20)(21) and 2 n_axes
  binaries; per vehicle, obstacle and step 2 n_axes binaries; auxiliaries for the 1-norms.
* Dynamics and initial state (16e): rows ``x_{k+1} - A x_k - B u_k = 0``; ``x_0`` fixed by its
  column bounds to the measured state.
* Nominal boxes (2): column bounds ``|u_k| <= a_nom`` (k = 0..N-1), ``|v_k| <= v_nom``
  (k = 1..N). With ``relax_xi_v`` (Section V-A) the speed box becomes the emergency box (3)
  ``|v_k| <= v_er`` and the Xi_v rows are switched off; the input box stays nominal.
* Xi_v (16c) for i and (16d) for nominal neighbours: rows ``H v_k <= h``, k = 0..N, tightened to
  ``(1 - xi_v_plan_margin) h`` for the planned k >= 1 (a margin against lag and delay; k = 0 is a
  check of the measured speed, as the paper writes ``k >= 0``). A box Xi_v (every row of H on
  one axis: the per-axis design of ``sets.py``) is the same set as column bounds on the planned
  velocities plus a check of the measured one, and is written that way (no rows).
* A neighbour in emergency (logic state 1, the ELSE branch of (16)) is predicted by the emergency
  controller ``u = -K (x - r_e)`` (4): its states and inputs are rolled out with ``A - B K`` and
  fixed through ``lb = ub``; its (16d) rows and obstacle rows are switched off.
* Terminal set X_f: ``x_N`` velocity in Xi_v (already (16c)(16d) at k = N) and the avoidance
  rows (16a)(16b) kept at k = N as well, i.e. ``X_f = {x : v in Xi_v, zones disjoint}``; the
  joining cost pulls ``p_N`` to its slot. No terminal box (it would make far-away joins
  infeasible, which the scheme would turn into needless emergencies).
* Pair avoidance (16a) i-j and (16b) neighbour-neighbour, with the slack form (19)-(21), k = 1..N:
  for each side s = (axis a, sign sigma) a binary ``b_s``, exactly one side selected
  (``sum_s b_s = 1``; symmetry breaking, equivalent to ">= 1"), and the row
  ``sigma (p_v - p_w)_a + d_safe eps - M_s b_s >= L_s`` with ``M_s = c - L_s``,
  ``c = 2 hw + d_safe``: when ``b_s = 1`` it reads ``sigma (p_v - p_w)_a >= 2 hw + d_safe (1 -
  eps)``, i.e. (19) with ``g = 2 hw + d_safe - sigma (p_v - p_w)_a``; ``eps`` costs ``rho`` (22).
  A pair may come as close as 2 hw (hard) but pays to be within 2 hw + d_safe.
* Box obstacles, k = 1..N, every nominal vehicle: the vehicle box of half-width
  ``obstacle_margin`` outside the obstacle box, ``sigma p_a - M_s b_s >= L_s``, exactly one side.
  Hard (no slack).
* Big-M from reachable sets: ``L_s`` is the smallest value of ``sigma (p_v - p_w)_a`` (or
  ``sigma p_a``) over the reachable intervals of both vehicles at step k from their current states
  under the input box and the speed box (exact for the double integrator: greedy
  max/min acceleration clipped by the speed box, :func:`reachable_intervals`); emergency
  neighbours have degenerate intervals. ``M_s = c - L_s`` is therefore the smallest valid M.
* Pruning: with the upper value ``U_s``: a side with ``U_s < 2 hw`` (``< c`` for obstacles) is
  impossible: ``b_s`` fixed to 0 and its row switched off; if some side has ``L_s >= c`` the
  pair/step is guaranteed: one such side (the right-of-way one if possible) is fixed to 1, the
  others to 0, ``eps`` to 0, the rows switched off. Only the rest are free binaries.
* Costs (1-norms through auxiliaries ``t >= +-(e)``; the inputs themselves are split
  ``u = u+ - u-``, both >= 0 and weighted, so that the input effort needs no row): formation
  flying
  ``w_ff |p_k^v - (r_k + s_v)|_1`` k = 1..N-1 for every vehicle; joining (terminal)
  ``w_terminal |p_N^v - (r_N + s_v)|_1``; formation keeping
  ``w_fk |(p_k^i - p_k^j) - (s_i - s_j)|_1`` k = 1..N for each neighbour j; optional velocity
  tracking ``w_velocity |v_k^v - v_ref|_1`` k = 1..N (damping; off by default); input effort
  ``w_input |u_k^v|_1``; slacks ``rho eps`` (22); right of way (below). Costs of an emergency
  neighbour are constants (its trajectory is fixed) and are part of the reported objective.
* Right of way (Section V): for each pair both vehicles compute the same preferred side from
  shared data (:func:`right_of_way_side`): if the pair is closing, the vehicle with the higher
  id ends up on the right-hand side of the relative velocity ``v_hi - v_lo`` (seen from the
  lower id; the rule is symmetric, both swerve to their right as in the rules of the air);
  otherwise the side that separates them now. Each non-preferred binary of the pair costs
  ``w_right_of_way`` per step, so i's prediction of j agrees with j's own plan more often.

Solving (``LocalProblem.solve``): an instance whose binaries are all fixed by pruning is a pure
LP, solved on the structure's model after changing bounds, row bounds, costs and big-M
coefficients in batches (``changeColsBounds``, ``changeRowsBounds``, ``changeColsCost``,
``changeCoeff``), hot-started from the previous step. An instance with free binaries goes to a
second HiGHS object that holds only its *reduced LP* (our own exact presolve): columns fixed by
their bounds (x_0, emergency neighbours, pruned binaries, eps of guaranteed pairs) are
substituted into the row bounds, rows left without a free column are checked and dropped
(median 364 columns x 345 rows of the 742 x 770 structure on the benchmark instances; HiGHS's
run overhead and iteration cost both grow with the model, about 0.3 us per row + column for a
re-solve). When the kept columns and rows are those of the model HiGHS holds (84 % of the steps
in the paper scenario) the reduced model is updated in place, so HiGHS keeps its basis;
otherwise it is rebuilt and started from the previous basis mapped onto the new columns and
rows. This departs from "one model per structure, changed by bounds only" on purpose: it is
what HiGHS's own presolve would do, without losing the simplex hot start. Then

1. the LP relaxation (every column continuous): infeasible => P_i(t) is infeasible; else a valid
   lower bound, and the answer if its free binaries are integral;
2. rounding: each free disjunction takes its largest side; the LP with those sides fixed is a
   feasible point; if it is within ``mip_rel_gap`` of the bound it is optimal: done;
3. otherwise a depth-first branch and bound on the disjunctions (children = the sides of the
   first fractional disjunction, HiGHS as the LP solver, pruning at ``mip_rel_gap``), up to
   ``max_bnb_lps`` LPs; beyond that HiGHS MIP is run from the incumbent (or, without one, from
   the shifted previous plan offered through ``setSolution``).

The answer depends only on the instance (tests: warm vs cold, pruned vs plain HiGHS, cvxpy).
The time limit counts HiGHS time over all these runs (Python overhead, about 1 ms, is not
counted); with an incumbent at the limit the result is FEASIBLE with its gap, else TIMEOUT.

Speed techniques, measured one at a time (``tools/bench_milp.py``, planar, N = 10, 2 neighbours,
2 obstacles, 120 states from a closed-loop run of the paper scenario, time limit off, min of 3
solves per state, ms; shared 2-core machine under load 4-5 from other jobs, so absolute figures
are inflated about 2x: read the rows against each other; objectives agree to the MIP gap):

=====================================================================  =====  =====  =====
variant (cumulative)                                                   p50    p95    max
=====================================================================  =====  =====  =====
1 textbook: constant M, every binary free (341), sum b >= 1, HiGHS      34.0  175.1  432
2 + reachable-set big-M per side and step                                25.4  103.8  306
3 + pruning (impossible sides fixed 0, guaranteed pairs fixed): 15 free  14.2   85.8  145
4 + exactly one side (symmetry breaking)                                 22.4  124.8  253
5 + HiGHS primal heuristics off (RINS, RENS, FJ, shifting, ...)          16.7   67.2   91
6 + LP bound and rounding before the MIP                                  6.5   80.6  116
7 + own disjunctive branch and bound, depth-first, LP presolve            6.1   57.9   76
8 + best-first after the first incumbent, LPs hot-started                2.5   32.4   48
=====================================================================  =====  =====  =====

Second series (this session's changes, one run, 200 instances, min of 3 solves, load about 2; the
previous module as row 8 on the same instances):

=====================================================================  =====  =====  =====
variant (cumulative)                                                   p50    p95    max
=====================================================================  =====  =====  =====
8 the formulation above, one model per structure, root LP presolved     5.14  30.67   71
9 + split inputs (no |u| rows), box Xi_v as bounds (1022 -> 770 rows)  3.30  22.06   51
10 + reduced LP per instance, updated in place when its sets repeat     3.45  14.43   37
11 + previous basis mapped onto a rebuilt reduced LP (default)          3.00  13.86   36
=====================================================================  =====  =====  =====

Rows 10 and 11 differ little here because the benchmark's instances come in random order; in
flight (``formation sim`` of the paper scenario, run after it) the realtime factor went 9.7x
(row 9) -> 11.2x (10) -> 12.0x (11). Also measured and not kept: the 1-norms of the costs in
split form as well (one equality row per term instead of two): 10 % faster, but a different
choice among equal optima sent the emergency variant of the paper scenario into a recovery
cycle (vehicle 5 infeasible for 50 s next to a holder): see the issue report.

Earlier runs on other instance sets from the same scenario gave the same ordering (e.g. 30.8/155
-> 15.2/96 -> 16.5/98 -> 14.1/98 -> 11.0/43 -> 3.3/50 -> 2.4/23 ms p50/p95 for 1..7). Also
measured: HiGHS heuristics back on within the default: no change (32.5 ms p95); offering the
shifted previous plan as a MIP start does not pay (see tools/bench_milp.py and the issue
report); declaring fixed binaries continuous: within the noise (kept, the LP steps need it).
Exactly-one-side is noise for HiGHS alone but makes the own B&B's children a partition.

Pure: arrays in, arrays out; the solver time limit is the only clock (inside HiGHS).
"""

from __future__ import annotations

import enum
import heapq
import logging
import math
import os
import sys
from dataclasses import dataclass, field

import highspy
import numpy as np

from companion.model import LinearModel

__all__ = [
    "SolveStatus",
    "LocalProblemParams",
    "LocalInput",
    "SolverStats",
    "LocalResult",
    "LocalProblem",
    "LocalProblemCache",
    "reachable_intervals",
    "reachable_intervals_linear",
    "right_of_way_side",
    "emergency_rollout",
    "SPEED_TABLE",
]

log = logging.getLogger(__name__)

_INF = highspy.kHighsInf
_FEAS_TOL = 1e-7  # HiGHS's default primal_feasibility_tolerance
_INT_TOL = 1e-6  # a binary this close to 0 or 1 counts as integral (as in the B&B)
_BASIS_KINDS = (
    highspy.HighsBasisStatus.kLower,
    highspy.HighsBasisStatus.kBasic,
    highspy.HighsBasisStatus.kUpper,
    highspy.HighsBasisStatus.kZero,
)
_BASIS_KIND_BY_INT = {int(k): k for k in highspy.HighsBasisStatus.__members__.values()}

SPEED_TABLE = __doc__[__doc__.index("Speed techniques") :]


class SolveStatus(enum.Enum):
    """Outcome of one solve of P_i(t)."""

    OPTIMAL = "optimal"  # within mip_rel_gap
    FEASIBLE = "feasible"  # incumbent at the time limit (gap in stats)
    INFEASIBLE = "infeasible"  # P_i(t) has no solution: emergency (18)
    TIMEOUT = "timeout"  # no feasible point by the deadline: emergency
    ERROR = "error"  # solver trouble: emergency


@dataclass(frozen=True)
class LocalProblemParams:
    """Data of P_i(t) that does not change from step to step.

    Parameters
    ----------
    model : LinearModel
        Double integrator (1), ``companion.model.double_integrator(Ts, n_axes)``.
    horizon : int
        N >= 1.
    v_nominal_m_s, a_nominal_m_s2 : float
        Nominal boxes (2), per axis.
    v_emergency_m_s, a_emergency_m_s2 : float
        Emergency boxes (3); ``v_emergency`` is the speed box of the relaxation (V-A).
    xi_v_H, xi_v_h : ndarray, shapes (r, n_axes) (or (r, nx - n_axes) over velocities and
        further states), (r,)
        Xi_v = {v : H v <= h}, rows (16c)(16d).
    xi_v_plan_margin : float
        Planned speeds (k >= 1) satisfy ``H v <= (1 - margin) h``; the measured speed (k = 0)
        only ``H v <= h``. A plan that rides the exact boundary is overshot by any lag, delay or
        rounding of the real vehicle, and the next P_i(t) is then infeasible at k = 0. Off by
        default (config ``rhc.xi_v_plan_margin``): measured in sim, 3 % changed the paper
        scenario from 0 emergencies to 4 plus a dead-lock recovery, 1 % broke the head-on swap;
        the scheme's 2 % projection of measured speeds covers the small overshoots instead.
    zone_half_width_m : float
        Protection zone half-width hw; pairs need ``|p_i - p_j|_inf >= 2 hw`` (16a)(16b).
    obstacle_margin_m : float
        Vehicle box half-width kept outside every obstacle box.
    neighbour_obstacle_tolerance_m : float
        How far a *neighbour's* predicted box may reach into an obstacle's margin. Vehicle i
        cannot act on a neighbour's obstacle constraint (the neighbour keeps it in its own
        P_j(t)); it only shapes the prediction. Received states are rounded (1 cm, 1 cm/s on
        the peer link), and a neighbour braking a few millimetres from an obstacle margin (the
        paper's vehicle 2 at the west tower) then looks past its braking curve: P_i(t) was
        infeasible and i stopped for nothing. The own rows stay exact.
    d_safe_m, rho : float
        (19)-(22).
    w_formation_keeping, w_formation_flying, w_terminal, w_input : float
        1-norm weights.
    K_emergency : ndarray, shape (n_axes, 2 n_axes)
        LQR gain of the emergency controller (4).
    right_of_way : bool
        Right-of-way weights on the pair binaries (Section V).
    time_limit_s : float
        HiGHS wall-time limit per solve (``inf`` = off).
    mip_rel_gap : float
        HiGHS relative MIP gap.
    w_velocity_tracking : float
        Optional 1-norm weight on ``v_k - v_ref`` (damping), 0 = off (no rows built).
    w_right_of_way : float
        Cost per non-preferred pair binary per step.
    right_of_way_min_closing_m_s : float
        Closing speed below which a pair is not "closing" for the right-of-way rule
        (:func:`right_of_way_side`). 0 (the rule as written) for exact data; the scheme sets
        twice the resolution of the peers' velocities (2 cm/s over the peer link: two rounded
        planar velocities can fake 1.4 cm/s). ``formation sim`` has exact states and keeps 0:
        the threshold changes when the rule starts in slow, symmetric crossings.
    presolve : bool
        HiGHS presolve.
    """

    model: LinearModel
    horizon: int
    v_nominal_m_s: float
    a_nominal_m_s2: float
    v_emergency_m_s: float
    a_emergency_m_s2: float
    xi_v_H: np.ndarray
    xi_v_h: np.ndarray
    zone_half_width_m: float
    obstacle_margin_m: float
    d_safe_m: float
    rho: float
    w_formation_keeping: float
    w_formation_flying: float
    w_terminal: float
    w_input: float
    K_emergency: np.ndarray
    right_of_way: bool = True
    time_limit_s: float = 0.1
    mip_rel_gap: float = 1e-4
    w_velocity_tracking: float = 0.0
    w_right_of_way: float = 0.05
    right_of_way_min_closing_m_s: float = 0.0
    presolve: bool = True
    # benchmarking switches (defaults = the fast formulation)
    reachable_big_m: bool = True  # False: one constant M per family (textbook)
    prune: bool = True  # False: every binary free
    exactly_one_side: bool = True  # False: sum b >= 1
    highs_heuristics: bool = False  # HiGHS primal heuristics (RINS, RENS, FJ, ...)
    lp_dive: bool = True  # LP bound + rounding before branch and bound
    lp_presolve: bool = False  # presolve for the re-solved LPs (off: simplex hot start)
    root_lp_presolve: bool = False  # presolve for the root LP (helped the full model only)
    branching: str = "earliest"  # disjunction choice in the B&B: first|earliest|undecided|decided
    search: str = "hybrid"  # own B&B node order: depth | hybrid (best-first after an incumbent)
    max_bnb_lps: int = 400  # own disjunctive branch and bound; beyond: HiGHS MIP (0 = off)
    xi_v_plan_margin: float = 0.0  # planned speeds (k >= 1) inside (1 - margin) Xi_v
    neighbour_obstacle_tolerance_m: float = 0.0  # neighbours' obstacle rows relaxed by this
    reduced_lp: bool = True  # HiGHS sees only the free columns and live rows of each instance
    reduced_lp_memory: bool = True  # its root LP starts from the previous instance's basis
    # Xi_v rows are symmetric, -h <= H v <= h: one ranged LP row per pair (the robust design's
    # (16c) rows come in +/- pairs; half the rows of writing both)
    xi_v_symmetric: bool = False
    # (16c)(16d) rows that the input box alone implies (exact reachable ranges) are left out
    drop_implied_xi_rows: bool = True

    def __post_init__(self) -> None:
        n = self.model.n_axes
        nx = self.model.n_states
        if nx < 2 * n or nx % n or self.model.n_inputs != n:
            raise ValueError(
                "LocalProblem needs a model [p; v; further states per axis], u = a per axis"
            )
        H = np.array(self.xi_v_H, dtype=float).reshape(-1, nx - n)  # on (v, further states)
        h = np.array(self.xi_v_h, dtype=float).reshape(-1)
        K = np.array(self.K_emergency, dtype=float).reshape(n, nx)
        if H.shape[0] != h.shape[0]:
            raise ValueError("xi_v_H and xi_v_h disagree in row count")
        if self.horizon < 1:
            raise ValueError("horizon must be >= 1")
        if not 0.0 <= self.xi_v_plan_margin < 1.0:
            raise ValueError("xi_v_plan_margin must be in [0, 1)")
        if not 0.0 <= self.neighbour_obstacle_tolerance_m < self.obstacle_margin_m + 1e-12:
            raise ValueError("neighbour_obstacle_tolerance_m must be in [0, obstacle_margin_m]")
        for arr in (H, h, K):
            if not np.all(np.isfinite(arr)):
                raise ValueError("non-finite Xi_v or K")
            arr.setflags(write=False)
        object.__setattr__(self, "xi_v_H", H)
        object.__setattr__(self, "xi_v_h", h)
        object.__setattr__(self, "K_emergency", K)

    @property
    def n_axes(self) -> int:
        return self.model.n_axes

    @property
    def n_states(self) -> int:
        return self.model.n_states


@dataclass(frozen=True)
class LocalInput:
    """Data of P_i(t) at time t (team NED frame, SI).

    Shapes (``nx`` the model's states, ``2 n`` for the double integrator): ``x_self`` (nx,),
    ``x_neighbours`` (k, nx), ``neighbour_emergency`` (k,) bool, ``neighbour_r_e`` (k, nx),
    ``slot_self_m`` (n,), ``slot_neighbours_m`` (k, n), ``reference_m`` (N + 1, n) =
    r(t + k Ts), ``reference_velocity_m_s`` (n,), ``obstacles``
    (o, 2, n) boxes [min, max]. ``relax_xi_v``: hybrid speed relaxation (V-A).
    """

    x_self: np.ndarray
    x_neighbours: np.ndarray
    neighbour_emergency: np.ndarray
    neighbour_r_e: np.ndarray
    self_id: int
    neighbour_ids: tuple[int, ...]
    slot_self_m: np.ndarray
    slot_neighbours_m: np.ndarray
    reference_m: np.ndarray
    reference_velocity_m_s: np.ndarray
    obstacles: np.ndarray
    relax_xi_v: bool = False


@dataclass(frozen=True)
class SolverStats:
    """Statistics of one solve.

    ``solve_time_s`` HiGHS time over all runs of this solve; ``nodes`` HiGHS B&B nodes when the
    HiGHS MIP ran, else the LPs of the own branch and bound (0: closed by the root rounding);
    ``mip_gap`` relative gap of the returned point (inf without a bound); ``objective`` (22)
    including the constant costs of emergency neighbours; ``n_binaries`` all binaries of the
    structure, ``n_binaries_free`` those not fixed by pruning; ``warm_started`` the shifted
    previous plan was offered to HiGHS; ``model_status`` HiGHS's status string when HiGHS MIP
    decided, else the status value.
    """

    status: SolveStatus
    solve_time_s: float
    nodes: int
    mip_gap: float
    objective: float
    n_binaries: int
    n_binaries_free: int
    warm_started: bool
    model_status: str = ""


@dataclass(frozen=True)
class LocalResult:
    """Result of P_i(t): the plan (when feasible) and the solver statistics.

    ``u0`` (n,) is the input to apply (17); ``states_self`` (N + 1, 2 n), ``inputs_self`` (N, n),
    ``states_neighbours`` (k, N + 1, 2 n), ``inputs_neighbours`` (k, N, n), ``slacks``
    (n_pairs, N) the eps of (19) for k = 1..N (pairs: (i, j) for each neighbour, then
    neighbour pairs in lexicographic order). All plan arrays are None when not feasible.
    """

    status: SolveStatus
    stats: SolverStats
    u0: np.ndarray | None = None
    states_self: np.ndarray | None = None
    inputs_self: np.ndarray | None = None
    states_neighbours: np.ndarray | None = None
    inputs_neighbours: np.ndarray | None = None
    slacks: np.ndarray | None = None
    binaries_pairs: np.ndarray | None = field(default=None, repr=False)

    @property
    def feasible(self) -> bool:
        return self.status in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE) and self.u0 is not None

    @property
    def objective(self) -> float:
        return self.stats.objective


# ------------------------------------------------------------------------------ shared helpers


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
    x0: np.ndarray, period_s: float, horizon: int, a_max: float, v_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-axis reachable position intervals of the double integrator (1).

    Under ``|u| <= a_max`` and ``|v_k| <= v_max`` (k >= 1), the largest position at step k comes
    from the greedy input ``u = clip((v_max - v)/Ts, -a_max, a_max)`` (position is increasing in
    every earlier velocity), the smallest symmetrically.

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
    half = 0.5 * Ts**2
    for k in range(horizon):
        u = np.clip((target - vel) / Ts, -a_max, a_max)
        pos = pos + Ts * vel + half * u
        vel = vel + Ts * u
        out[:, k + 1] = pos
    return out[m:], out[:m]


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


def right_of_way_side(
    id_a: int,
    x_a: np.ndarray,
    id_b: int,
    x_b: np.ndarray,
    n_axes: int,
    min_closing_m_s: float = 0.0,
) -> tuple[int, int]:
    """Preferred side of the pair (a, b) by the right-of-way rule (Section V).

    Both vehicles evaluate it from shared data (ids and states at time t) and get the same
    answer. Let lo/hi be the lower/higher id, ``d = p_hi - p_lo``, ``w = v_hi - v_lo``. If the
    pair is closing (closing speed ``-d . w / |d|`` above ``min_closing_m_s``) the preferred
    final geometry puts hi on the right-hand side of ``w`` (north/east plane, right of (n, e) is
    (-e, n)): both swerve to their right. Otherwise the side that separates them now (largest
    ``|d_a|``).

    The threshold matters in formation, where ``w`` is zero up to measurement error: peers'
    velocities come in 1 cm/s steps (UTM_GLOBAL_POSITION), and a pair "closing" at 4 mm/s
    would prefer the side they are not on, which costs every step and makes the root LP
    fractional (a 0.2 ms LP became a 10 ms branch and bound in launch).

    Returns
    -------
    (axis, sign) : tuple of int
        The preferred side for ``sigma (p_a - p_b)_axis >= ...`` with sign in {+1, -1}.
    """
    n = n_axes
    if id_a < id_b:
        lo_x, hi_x, flip = x_a, x_b, -1  # side is for p_a - p_b = -(p_hi - p_lo)
    else:
        lo_x, hi_x, flip = x_b, x_a, 1
    d = hi_x[:n] - lo_x[:n]
    w = hi_x[n : 2 * n] - lo_x[n : 2 * n]
    r = None
    dist = float(np.linalg.norm(d))
    closing = -float(d @ w) / dist if dist > 0.0 else 0.0
    if closing > max(min_closing_m_s, 0.0) and float(np.hypot(w[0], w[1])) > 1e-6:
        r = np.zeros(n)
        r[0], r[1] = -w[1], w[0]
    if r is None:
        r = d
    axis = int(np.argmax(np.abs(r) + 1e-12 * np.arange(n)[::-1]))
    sign = 1 if r[axis] >= 0 else -1
    return axis, sign * flip


def side_index(axis: int, sign: int) -> int:
    """Column order of the 2 n side binaries: s = 2 axis + (0 for +, 1 for -)."""
    return 2 * axis + (0 if sign > 0 else 1)


def validate_input(params: LocalProblemParams, inp: LocalInput) -> dict:
    """Shapes and finiteness of ``inp``; returns float arrays. Raises ValueError."""
    n = params.n_axes
    nx = params.n_states
    N = params.horizon

    def arr(name: str, shape: tuple) -> np.ndarray:
        a = np.asarray(getattr(inp, name), dtype=float)
        if a.shape != shape:
            raise ValueError(f"LocalInput.{name}: expected shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"LocalInput.{name}: non-finite values")
        return a

    xn = np.asarray(inp.x_neighbours, dtype=float)
    if xn.ndim != 2:
        xn = xn.reshape(-1, nx)
    k = xn.shape[0]
    obs = np.asarray(inp.obstacles, dtype=float)
    if obs.size == 0:
        obs = obs.reshape(0, 2, n)
    o = obs.shape[0]
    out = {
        "x_self": arr("x_self", (nx,)),
        "x_neighbours": arr("x_neighbours", (k, nx)),
        "r_e": arr("neighbour_r_e", (k, nx)),
        "slot_self": arr("slot_self_m", (n,)),
        "slot_nb": arr("slot_neighbours_m", (k, n)),
        "ref": arr("reference_m", (N + 1, n)),
        "vref": arr("reference_velocity_m_s", (n,)),
        "obstacles": obs,
    }
    if obs.shape != (o, 2, n) or not np.all(np.isfinite(obs)):
        raise ValueError(f"LocalInput.obstacles: expected finite (o, 2, {n}), got {obs.shape}")
    if np.any(obs[:, 0] > obs[:, 1]):
        raise ValueError("LocalInput.obstacles: min > max")
    em = np.asarray(inp.neighbour_emergency, dtype=bool).reshape(-1)
    if em.shape != (k,):
        raise ValueError(f"LocalInput.neighbour_emergency: expected shape ({k},), got {em.shape}")
    out["emergency"] = em
    ids = tuple(int(i) for i in inp.neighbour_ids)
    if len(ids) != k or len(set(ids) | {int(inp.self_id)}) != k + 1:
        raise ValueError("LocalInput.neighbour_ids: need k distinct ids, none equal to self_id")
    out["ids"] = (int(inp.self_id),) + ids
    return out


# ------------------------------------------------------------------------------ the structure


def _xi_box(H: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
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


class _Structure:
    """Columns and rows of P_i(t) for (N, k neighbours, o obstacles, n axes): built once."""

    def __init__(self, params: LocalProblemParams, n_nb: int, n_obs: int):
        p = params
        self.p = p
        n, N = p.n_axes, p.horizon
        nx, nu = p.n_states, n
        nv = n_nb + 1
        self.n, self.N, self.nv, self.n_nb, self.n_obs = n, N, nv, n_nb, n_obs
        self.templates: dict[bool, tuple] = {}  # per relax flag: constant bounds (_templates)
        ns = 2 * n
        self.ns = ns
        cost: list[float] = []
        integ: list[int] = []
        self._ncol = 0

        def cols(shape: tuple, c: float = 0.0, integer: bool = False) -> np.ndarray:
            size = int(np.prod(shape))
            idx = np.arange(self._ncol, self._ncol + size).reshape(shape)
            self._ncol += size
            cost.extend([c] * size)
            integ.extend([1 if integer else 0] * size)
            return idx

        self.X = cols((nv, N + 1, nx))
        # inputs split u = u+ - u- (both >= 0, each costing w_input): the 1-norm of the input
        # effort without auxiliary rows (a quarter of the reduced LP's rows, measured)
        self.UP = cols((nv, N, nu), c=p.w_input)
        self.UM = cols((nv, N, nu), c=p.w_input)
        self.pairs = [(0, j) for j in range(1, nv)] + [
            (q, r) for q in range(1, nv) for r in range(q + 1, nv)
        ]
        npair = len(self.pairs)
        self.EPS = cols((npair, N), c=p.rho)
        self.BP = cols((npair, N, ns), integer=True)
        self.BO = cols((nv, n_obs, N, ns), integer=True)

        rows_i: list[int] = []
        rows_j: list[int] = []
        rows_v: list[float] = []
        self._nrow = 0

        def new_rows(shape: tuple) -> np.ndarray:
            size = int(np.prod(shape))
            idx = np.arange(self._nrow, self._nrow + size).reshape(shape)
            self._nrow += size
            return idx

        def put(r: int, c: int, v: float) -> None:
            rows_i.append(int(r))
            rows_j.append(int(c))
            rows_v.append(float(v))

        A, B = p.model.A, p.model.B
        # (16e) dynamics: x_{k+1} - A x_k - B u_k = 0
        self.R_dyn = new_rows((nv, N, nx))
        for v in range(nv):
            for k in range(N):
                for r in range(nx):
                    row = self.R_dyn[v, k, r]
                    put(row, self.X[v, k + 1, r], 1.0)
                    for c in range(nx):
                        if A[r, c] != 0.0:
                            put(row, self.X[v, k, c], -A[r, c])
                    for c in range(nu):
                        if B[r, c] != 0.0:
                            put(row, self.UP[v, k, c], -B[r, c])
                            put(row, self.UM[v, k, c], B[r, c])
        # (16c)(16d) Xi_v: H v_k <= h, k = 0..N. A box Xi_v (every row of H on one axis, the
        # per-axis design of sets.py) is column bounds instead: a third fewer LP rows.
        H = p.xi_v_H
        Hb, hb = (np.vstack([H, -H]), np.tile(p.xi_v_h, 2)) if p.xi_v_symmetric else (H, p.xi_v_h)
        self.xi_box = _xi_box(Hb, hb) if H.shape[1] == n else None
        n_xi_rows = 0 if self.xi_box is not None else H.shape[0]
        self.xi_C = np.hstack([np.zeros((H.shape[0], n)), H])  # the rows as outputs H x_k[n:]
        self.R_xi = new_rows((nv, N + 1, n_xi_rows))
        for v in range(nv):
            for k in range(N + 1):
                for r in range(n_xi_rows):
                    for a in range(H.shape[1]):  # velocities, then further states
                        if H[r, a] != 0.0:
                            put(self.R_xi[v, k, r], self.X[v, k, n + a], H[r, a])

        # 1-norm terms: t >= lin - target, t >= target - lin:
        #   row_plus:  t - lin >= -target ;  row_minus: t + lin >= target
        abs_terms: list[tuple[list[tuple[int, float]], float]] = []  # (lin, weight)
        self.abs_kind: list[tuple] = []  # ('ff'|'fk'|'vel', ...) to compute targets

        def add_abs(lin: list[tuple[int, float]], w: float, kind: tuple) -> None:
            abs_terms.append((lin, w))
            self.abs_kind.append(kind)

        for v in range(nv):
            for k in range(1, N + 1):
                w = p.w_terminal if k == N else p.w_formation_flying
                if w > 0:
                    for a in range(n):
                        add_abs([(self.X[v, k, a], 1.0)], w, ("ff", v, k, a))
        if p.w_formation_keeping > 0:
            for j in range(1, nv):
                for k in range(1, N + 1):
                    for a in range(n):
                        lin = [(self.X[0, k, a], 1.0), (self.X[j, k, a], -1.0)]
                        add_abs(lin, p.w_formation_keeping, ("fk", j, k, a))
        if p.w_velocity_tracking > 0:
            for v in range(nv):
                for k in range(1, N + 1):
                    for a in range(n):
                        add_abs([(self.X[v, k, n + a], 1.0)], p.w_velocity_tracking, ("vel", a))
        nabs = len(abs_terms)
        self.T = cols((nabs,))
        for t_i, (_, w) in enumerate(abs_terms):
            cost[self.T[t_i]] = w
        self.R_abs = new_rows((nabs, 2))
        for t_i, (lin, _) in enumerate(abs_terms):
            rp, rm = self.R_abs[t_i]
            put(rp, self.T[t_i], 1.0)
            put(rm, self.T[t_i], 1.0)
            for c, val in lin:
                put(rp, c, -val)
                put(rm, c, val)

        # (16a)(16b) with (19)-(21): sigma (p_v - p_w)_a + d_safe eps - M b >= L
        self.R_pair = new_rows((npair, N, ns))
        self.R_pair_sum = new_rows((npair, N))
        for pi, (v, w) in enumerate(self.pairs):
            for k in range(N):
                for s in range(ns):
                    a, sg = s // 2, (1.0 if s % 2 == 0 else -1.0)
                    row = self.R_pair[pi, k, s]
                    put(row, self.X[v, k + 1, a], sg)
                    put(row, self.X[w, k + 1, a], -sg)
                    put(row, self.EPS[pi, k], p.d_safe_m)
                    put(row, self.BP[pi, k, s], -1.0)  # -M, set per solve
                    put(self.R_pair_sum[pi, k], self.BP[pi, k, s], 1.0)
        # obstacles: sigma p_a - M b >= L
        self.R_obs = new_rows((nv, n_obs, N, ns))
        self.R_obs_sum = new_rows((nv, n_obs, N))
        for v in range(nv):
            for o in range(n_obs):
                for k in range(N):
                    for s in range(ns):
                        a, sg = s // 2, (1.0 if s % 2 == 0 else -1.0)
                        row = self.R_obs[v, o, k, s]
                        put(row, self.X[v, k + 1, a], sg)
                        put(row, self.BO[v, o, k, s], -1.0)
                        put(self.R_obs_sum[v, o, k], self.BO[v, o, k, s], 1.0)

        self.ncol, self.nrow = self._ncol, self._nrow
        self.cost = np.array(cost)
        self.integrality = np.array(integ, dtype=np.int32)
        self.A_rows = np.array(rows_i, dtype=np.int32)
        self.A_cols = np.array(rows_j, dtype=np.int32)
        self.A_vals = np.array(rows_v)
        self.n_binaries = int(self.integrality.sum())
        # per-solve data for the 1-norm targets, vectorised
        kinds = self.abs_kind
        self.abs_ff = np.array([(i,) + kd[1:] for i, kd in enumerate(kinds) if kd[0] == "ff"])
        self.abs_fk = np.array([(i,) + kd[1:] for i, kd in enumerate(kinds) if kd[0] == "fk"])
        self.abs_vel = np.array([(i, kd[1]) for i, kd in enumerate(kinds) if kd[0] == "vel"])


# ------------------------------------------------------------------------------ per-solve data


@dataclass
class _Data:
    col_lb: np.ndarray
    col_ub: np.ndarray
    row_lb: np.ndarray
    row_ub: np.ndarray
    coeff_rows: np.ndarray  # big-M rows of free binaries
    coeff_cols: np.ndarray
    coeff_vals: np.ndarray
    cost: np.ndarray  # column costs (right-of-way changes the binary costs)
    n_free: int
    em_states: dict  # neighbour index -> (states, inputs)
    free_cols: np.ndarray  # (f,) int32 free binaries
    free_groups: np.ndarray  # (f,) disjunction id of each free binary
    free_steps: np.ndarray  # (f,) step index (k - 1) of each free binary
    integrality: np.ndarray | None = None  # (ncol,) for the MIP: free binaries only
    x0_outside_xi: bool = False  # a measured nominal speed outside a box Xi_v: infeasible


def _speed_boxes(params: LocalProblemParams, relax: bool) -> np.ndarray:
    """Per-axis speed bound (n,) of a nominal vehicle for the reachable sets."""
    n = params.n_axes
    if relax:
        return np.full(n, params.v_emergency_m_s)
    vmax = np.full(n, params.v_nominal_m_s)
    if params.xi_v_H.size == 0:
        return vmax
    return np.minimum(vmax, _xi_extents(params))


_XI_CACHE: dict[tuple, np.ndarray] = {}


def _xi_extents(params: LocalProblemParams) -> np.ndarray:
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


def _templates(
    st: _Structure, p: LocalProblemParams, relax: bool, vbox: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Column and row bounds that are the same in every instance (cached on the structure):
    the nominal boxes (2) with a box Xi_v for k >= 1, binaries and eps in [0, 1], dynamics
    rows = 0; everything else free."""
    cache = st.templates
    if relax in cache:
        return cache[relax]
    n = st.n
    col_lb = np.full(st.ncol, -_INF)
    col_ub = np.full(st.ncol, _INF)
    row_lb = np.full(st.nrow, -_INF)
    row_ub = np.full(st.nrow, _INF)
    for u in (st.UP, st.UM):
        col_lb[u] = 0.0
        col_ub[u] = p.a_nominal_m_s2
    lo_v, hi_v = -vbox, vbox
    if not relax and st.xi_box is not None:
        keep = 1.0 - p.xi_v_plan_margin  # plans keep a margin; k = 0 is the measurement
        lo_v = np.maximum(lo_v, keep * st.xi_box[0])
        hi_v = np.minimum(hi_v, keep * st.xi_box[1])
    col_lb[st.X[:, 1:, n : 2 * n]] = lo_v
    col_ub[st.X[:, 1:, n : 2 * n]] = hi_v
    for cols in (st.EPS, st.BP, st.BO):
        col_lb[cols] = 0.0
        col_ub[cols] = 1.0
    row_lb[st.R_dyn] = 0.0
    row_ub[st.R_dyn] = 0.0
    for a in (col_lb, col_ub, row_lb, row_ub):
        a.setflags(write=False)
    cache[relax] = (col_lb, col_ub, row_lb, row_ub)
    return cache[relax]


def build_data(st: _Structure, params: LocalProblemParams, d: dict, relax: bool) -> _Data:
    """Bounds, right-hand sides and big-M coefficients of one instance (see module doc)."""
    p = params
    n, N, nv = st.n, st.N, st.nv
    ns = st.ns
    em = np.concatenate([[False], d["emergency"]])
    X0 = np.vstack([d["x_self"][None], d["x_neighbours"]])
    vbox = _speed_boxes(p, relax)
    col_lb, col_ub, row_lb, row_ub = (a.copy() for a in _templates(st, p, relax, vbox))
    cost = st.cost.copy()
    col_lb[st.X[:, 0]] = X0
    col_ub[st.X[:, 0]] = X0
    em_states = {}
    traj_lo = np.empty((nv, N + 1, n))
    traj_hi = np.empty((nv, N + 1, n))
    nom = np.flatnonzero(~em)
    if p.n_states == 2 * n:
        lo, hi = reachable_intervals(X0[nom], p.model.period_s, N, p.a_nominal_m_s2, vbox[None])
    else:
        lo, hi = reachable_intervals_linear(p.model, X0[nom], N, p.a_nominal_m_s2)
    traj_lo[nom], traj_hi[nom] = lo, hi
    for v in np.flatnonzero(em):
        xs, us = emergency_rollout(p.model, p.K_emergency, X0[v], d["r_e"][v - 1], N)
        em_states[int(v)] = (xs, us)
        col_lb[st.X[v]] = xs
        col_ub[st.X[v]] = xs
        col_lb[st.UP[v]] = col_ub[st.UP[v]] = np.maximum(us, 0.0)
        col_lb[st.UM[v]] = col_ub[st.UM[v]] = np.maximum(-us, 0.0)
        traj_lo[v] = xs[:, :n]
        traj_hi[v] = xs[:, :n]
    # Xi_v (16c)(16d) for nominal vehicles, unless relaxed (V-A); a box Xi_v is in the
    # template's velocity bounds (an emergency neighbour's are overwritten by its rollout)
    x0_outside = False
    if not relax and st.xi_box is None:
        ub_xi = np.tile(p.xi_v_h, (st.N + 1, 1))
        ub_xi[1:] *= 1.0 - p.xi_v_plan_margin  # plans keep a margin; k = 0 is the measurement
        ub_nom = np.broadcast_to(ub_xi, (len(nom),) + ub_xi.shape).copy()
        lb_nom = -ub_nom if p.xi_v_symmetric else np.full_like(ub_nom, -_INF)
        if p.drop_implied_xi_rows and len(nom):
            # a (16c)(16d) row at k >= 1 that every input sequence within the input box keeps
            # (its exact range, reachable_outputs_linear) cuts nothing off: left free, so the
            # reduced LP drops it (on the px4-sih-accel belief every such row, 2/3 of the LP)
            c, half = reachable_outputs_linear(p.model, st.xi_C, X0[nom], N, p.a_nominal_m_s2)
            tol = 1e-9 * (1.0 + np.abs(ub_nom))
            implied = (c + half[None] <= ub_nom - tol) & (c - half[None] >= lb_nom + tol)
            implied[:, 0] = False  # k = 0 checks the measured state
            ub_nom[implied] = _INF
            lb_nom[implied] = -_INF
        row_ub[st.R_xi[nom]] = ub_nom
        row_lb[st.R_xi[nom]] = lb_nom
    elif not relax:
        lo_b, hi_b = st.xi_box
        # k = 0 is the measured speed: outside the box, P_i(t) is infeasible (HiGHS's primal
        # feasibility tolerance, as the rows had)
        v0 = X0[nom, n : 2 * n]
        x0_outside = bool(np.any(v0 > hi_b + _FEAS_TOL) or np.any(v0 < lo_b - _FEAS_TOL))
    # 1-norm targets
    t = np.zeros(len(st.abs_kind))
    slots = np.vstack([d["slot_self"][None], d["slot_nb"]])
    if len(st.abs_ff):
        i, v, k, a = st.abs_ff.T
        t[i] = d["ref"][k, a] + slots[v, a]
    if len(st.abs_fk):
        i, j, k, a = st.abs_fk.T
        t[i] = slots[0, a] - slots[j, a]
    if len(st.abs_vel):
        i, a = st.abs_vel.T
        t[i] = d["vref"][a]
    if len(t):
        row_lb[st.R_abs[:, 0]] = -t
        row_lb[st.R_abs[:, 1]] = t

    sides_a = np.arange(ns) // 2
    sides_sg = np.where(np.arange(ns) % 2 == 0, 1.0, -1.0)
    c_pair = 2 * p.zone_half_width_m + p.d_safe_m
    hard_pair = 2 * p.zone_half_width_m
    rows_c: list[np.ndarray] = []
    cols_c: list[np.ndarray] = []
    vals_c: list[np.ndarray] = []
    grp_c: list[np.ndarray] = []
    stp_c: list[np.ndarray] = []
    n_free = 0
    n_groups = 0
    ids = d["ids"]
    # global bounds for the textbook constant-M variant
    glo = traj_lo.min(axis=(0, 1))
    ghi = traj_hi.max(axis=(0, 1))

    def place(L, U, c_req, c_impossible, rows, bcols, sum_rows, pref, eps_cols=None):
        """L, U: (m, N, ns) lower/upper values of the side expression; pruning and big-M."""
        nonlocal n_free, n_groups
        if not p.reachable_big_m:
            span = (ghi - glo)[sides_a]
            Lc = -np.broadcast_to(span, L.shape) - 1.0
            if eps_cols is None:  # obstacles: sigma p >= c, p within [glo, ghi]
                Lc = np.where(sides_sg > 0, glo[sides_a], -ghi[sides_a]) - 1.0
                Lc = np.broadcast_to(Lc, L.shape)
            L_use = Lc
        else:
            L_use = L
        impossible = U < c_impossible
        guaranteed = L >= c_req
        if not p.prune:
            impossible = np.zeros_like(impossible)
            guaranteed = np.zeros_like(guaranteed)
        any_g = guaranteed.any(axis=2)
        if pref is not None:
            # right of way: a guaranteed pair/step is fixed only if the preferred side is
            # guaranteed or impossible; otherwise choosing it could still save its cost
            mi = np.arange(L.shape[0])[:, None]
            ki = np.arange(L.shape[1])[None, :]
            pr = np.asarray(pref)[:, None]
            any_g &= guaranteed[mi, ki, pr] | impossible[mi, ki, pr]
        free = ~impossible & ~any_g[..., None]
        # sum rows
        if p.exactly_one_side:
            row_lb[sum_rows] = 1.0
            row_ub[sum_rows] = 1.0
        else:
            row_lb[sum_rows] = 1.0
        # impossible sides: b = 0, row off
        col_ub[bcols[impossible]] = 0.0
        # guaranteed pair/steps: fix one guaranteed side to 1 (preferred if possible)
        if any_g.any():
            gm, gk = np.nonzero(any_g)
            s_fix = np.argmax(guaranteed[gm, gk], axis=1)  # first guaranteed side
            if pref is not None:
                pr = np.asarray(pref)[gm]
                s_fix = np.where(guaranteed[gm, gk, pr], pr, s_fix)
            col_lb[bcols[gm, gk]] = 0.0
            col_ub[bcols[gm, gk]] = 0.0
            col_lb[bcols[gm, gk, s_fix]] = 1.0
            col_ub[bcols[gm, gk, s_fix]] = 1.0
            if eps_cols is not None:
                col_ub[eps_cols[gm, gk]] = 0.0
        # free sides: row active with M = c - L (kept >= 1e-3 for a side already guaranteed;
        # the row lower bound c - M keeps "b = 1 <=> side holds" exact)
        M = np.maximum(c_req - L_use, 1e-3)
        row_lb[rows[free]] = (c_req - M)[free]
        rows_c.append(rows[free])
        cols_c.append(bcols[free])
        vals_c.append(-M[free])
        grp = n_groups + np.arange(L.shape[0] * L.shape[1]).reshape(L.shape[0], L.shape[1])
        grp_c.append(np.broadcast_to(grp[..., None], L.shape)[free])
        stp_c.append(np.broadcast_to(np.arange(L.shape[1])[None, :, None], L.shape)[free])
        n_groups += L.shape[0] * L.shape[1]
        n_free += int(free.sum())

    # pairs
    npair = len(st.pairs)
    if npair:
        vv = np.array([v for v, _ in st.pairs])
        ww = np.array([w for _, w in st.pairs])
        both_em = em[vv] & em[ww]
        # sigma (p_v - p_w)_a: lower = lo_v - hi_w (sigma +), lo_w - hi_v (sigma -)
        Lp = np.where(
            sides_sg > 0,
            traj_lo[vv][:, 1:, sides_a] - traj_hi[ww][:, 1:, sides_a],
            traj_lo[ww][:, 1:, sides_a] - traj_hi[vv][:, 1:, sides_a],
        )
        Up = np.where(
            sides_sg > 0,
            traj_hi[vv][:, 1:, sides_a] - traj_lo[ww][:, 1:, sides_a],
            traj_hi[ww][:, 1:, sides_a] - traj_lo[vv][:, 1:, sides_a],
        )
        pref = None
        if p.right_of_way:
            pref = np.empty(npair, dtype=int)
            for pi, (v, w) in enumerate(st.pairs):
                a, sg = right_of_way_side(
                    ids[v], X0[v], ids[w], X0[w], n, p.right_of_way_min_closing_m_s
                )
                pref[pi] = side_index(a, sg)
                others = np.delete(np.arange(ns), pref[pi])
                cost[st.BP[pi][:, others]] = p.w_right_of_way
        act = np.flatnonzero(~both_em)
        if len(act):
            place(
                Lp[act],
                Up[act],
                c_pair,
                hard_pair,
                st.R_pair[act],
                st.BP[act],
                st.R_pair_sum[act],
                None if pref is None else pref[act],
                st.EPS[act],
            )
        off = np.flatnonzero(both_em)
        if len(off):  # two emergency neighbours: nothing to decide
            col_ub[st.BP[off]] = 0.0
            col_ub[st.EPS[off]] = 0.0
            cost[st.BP[off]] = 0.0
    # obstacles, nominal vehicles only
    if st.n_obs:
        obs = d["obstacles"]
        m = p.obstacle_margin_m
        # sigma p_a >= c_s with c_+ = max_a + m, c_- = -min_a + m
        c_obs = np.where(sides_sg > 0, obs[:, 1, sides_a] + m, -obs[:, 0, sides_a] + m)  # (o, ns)
        col_ub[st.BO[em]] = 0.0
        if len(nom):  # every (nominal vehicle, obstacle) at once, vehicle-major as the groups
            lo_v = traj_lo[nom, 1:][..., sides_a]  # (m, N, ns)
            hi_v = traj_hi[nom, 1:][..., sides_a]
            Lv = np.where(sides_sg > 0, lo_v, -hi_v)
            Uv = np.where(sides_sg > 0, hi_v, -lo_v)
            no = st.n_obs
            shape = (len(nom) * no, N, ns)
            Lvo = np.broadcast_to(Lv[:, None], (len(nom), no, N, ns)).reshape(shape)
            Uvo = np.broadcast_to(Uv[:, None], (len(nom), no, N, ns)).reshape(shape)
            # neighbours' rows (vehicle index > 0) relaxed by the tolerance, the own row exact
            tol = np.where(nom > 0, p.neighbour_obstacle_tolerance_m, 0.0)
            cc = (c_obs[None, :, None, :] - tol[:, None, None, None]).reshape(len(nom) * no, 1, ns)
            place(
                Lvo,
                Uvo,
                cc,
                cc,
                st.R_obs[nom].reshape(shape),
                st.BO[nom].reshape(shape),
                st.R_obs_sum[nom].reshape(shape[:2]),
                None,
                None,
            )
    coeff_rows = np.concatenate(rows_c) if rows_c else np.zeros(0, dtype=int)
    coeff_cols = np.concatenate(cols_c) if cols_c else np.zeros(0, dtype=int)
    coeff_vals = np.concatenate(vals_c) if vals_c else np.zeros(0)
    groups = np.concatenate(grp_c) if grp_c else np.zeros(0, dtype=int)
    steps = np.concatenate(stp_c) if stp_c else np.zeros(0, dtype=int)
    return _Data(
        col_lb,
        col_ub,
        row_lb,
        row_ub,
        coeff_rows,
        coeff_cols,
        coeff_vals,
        cost,
        n_free,
        em_states,
        coeff_cols.astype(np.int32),
        groups,
        steps,
        x0_outside_xi=x0_outside,
    )


# ------------------------------------------------------------------------------ the solver


_STATUS_NAMES = {
    highspy.HighsModelStatus.kOptimal: SolveStatus.OPTIMAL,
    highspy.HighsModelStatus.kInfeasible: SolveStatus.INFEASIBLE,
    highspy.HighsModelStatus.kUnboundedOrInfeasible: SolveStatus.INFEASIBLE,
}


_HEURISTICS = (
    "mip_heuristic_run_feasibility_jump",
    "mip_heuristic_run_rens",
    "mip_heuristic_run_rins",
    "mip_heuristic_run_root_reduced_cost",
    "mip_heuristic_run_shifting",
    "mip_heuristic_run_zi_round",
)


_BANNER_SHOWN = False


def _new_highs() -> highspy.Highs:
    """A Highs object. highspy prints its licence banner on the C-level stdout when the first one
    of a process is built, before any option can silence it; that would corrupt the JSON that
    ``formation bench --json`` and ``formation sets --json`` print, so the first construction
    runs with file descriptor 1 pointed at /dev/null."""
    global _BANNER_SHOWN
    if _BANNER_SHOWN:
        return highspy.Highs()
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    _BANNER_SHOWN = True
    return h


class LocalProblem:
    """P_i(t) for one structure (N, n_neighbours, n_obstacles, n_axes) as one HiGHS model.

    The model is built once in ``__init__`` (``n_builds`` counts it); :meth:`solve` only changes
    column bounds, row bounds, binary costs and big-M coefficients.
    """

    n_builds_total = 0  # class-wide counter (tests: structures are not rebuilt)

    def __init__(self, params: LocalProblemParams, n_neighbours: int, n_obstacles: int):
        self.params = params
        self.n_neighbours = int(n_neighbours)
        self.n_obstacles = int(n_obstacles)
        self.st = _Structure(params, self.n_neighbours, self.n_obstacles)
        _speed_boxes(params, False)  # Xi_v extents by LP once, here rather than in solve
        self.h = _new_highs()
        self._set_options()
        self._pass_model()
        self.n_builds = 1
        self.n_solves = 0
        LocalProblem.n_builds_total += 1
        self._last_cost = self.st.cost.copy()
        self._last_integ = self.st.integrality.copy()
        self._mip_integrality = self._last_integ
        self._continuous = np.zeros_like(self._last_integ)
        self.lp_dive = bool(params.lp_dive)
        self.reduced = bool(params.reduced_lp)
        # full column index -> model column (identity unless the reduced LP is loaded)
        self._kc = np.arange(self.st.ncol, dtype=np.int32)
        self._pos = self._kc.copy()
        self._xf = np.zeros(self.st.ncol)  # values of the columns not in the model
        self._init_matrix()
        self._kr: np.ndarray | None = None  # rows of the reduced model (None: not built yet)
        self.n_reduced_builds = 0  # reduced LPs passed to HiGHS (tests, benchmarks)
        self.n_reduced_updates = 0  # ... and updated in place instead
        self._pos_r: np.ndarray | None = None
        # two HiGHS objects: the structure's model, updated in place (pure LPs, hot-started from
        # the previous step), and the reduced model of an instance with free binaries
        self._active = "full"
        self._saved: dict[str, tuple] = {}
        if self.reduced:
            full = self._state()
            self.h = _new_highs()
            self._set_options()
            self._active, self._saved["full"] = "reduced", full
            self._use("full")

    def _set_options(self) -> None:
        h, p = self.h, self.params
        h.setOptionValue("output_flag", False)
        h.setOptionValue("threads", 1)
        h.setOptionValue("mip_rel_gap", float(p.mip_rel_gap))
        self._presolve = "on" if p.presolve else "off"
        self._presolve_now = self._presolve
        h.setOptionValue("presolve", self._presolve)
        if not p.highs_heuristics:  # measured: the primal heuristics cost more than they save
            for name in _HEURISTICS:
                h.setOptionValue(name, False)
            h.setOptionValue("mip_heuristic_effort", 0.0)
        tl = float(p.time_limit_s)
        h.setOptionValue("time_limit", tl if math.isfinite(tl) and tl > 0 else _INF)

    def _pass_model(self) -> None:
        st = self.st
        from scipy.sparse import csc_matrix

        A = csc_matrix((st.A_vals, (st.A_rows, st.A_cols)), shape=(st.nrow, st.ncol))
        A.sum_duplicates()
        A.sort_indices()
        self._A = A
        lb = np.zeros(st.ncol)
        ub = np.ones(st.ncol)
        rl = np.full(st.nrow, -_INF)
        ru = np.full(st.nrow, _INF)
        self.h.passModel(
            st.ncol,
            st.nrow,
            A.nnz,
            int(highspy.MatrixFormat.kColwise),
            int(highspy.ObjSense.kMinimize),
            0.0,
            st.cost,
            lb,
            ub,
            rl,
            ru,
            A.indptr.astype(np.int32),
            A.indices.astype(np.int32),
            A.data,
            st.integrality,
        )

    def _init_matrix(self) -> None:
        """Entry arrays of the constraint matrix for the reduced LP: the column of every entry
        and, for each binary, the position of its big-M entry (in its side row)."""
        A, st = self._A, self.st
        self._A_col = np.repeat(np.arange(st.ncol), np.diff(A.indptr))
        self._A_row = A.indices
        big_m_pos = np.full(st.ncol, -1, dtype=np.int64)
        side_rows = np.concatenate([st.R_pair.ravel(), st.R_obs.ravel()])
        side_cols = np.concatenate([st.BP.ravel(), st.BO.ravel()])
        for r, c in zip(side_rows.tolist(), side_cols.tolist(), strict=True):
            lo, hi = A.indptr[c], A.indptr[c + 1]
            big_m_pos[c] = lo + int(np.flatnonzero(A.indices[lo:hi] == r)[0])
        self._big_m_pos = big_m_pos

    _STATE = ("h", "_kc", "_pos", "_xf", "_last_integ", "_presolve_now")

    def _state(self) -> tuple:
        return tuple(getattr(self, a) for a in self._STATE)

    def _use(self, which: str) -> None:
        """Make the full or the reduced HiGHS object (and its column map) the active one."""
        if which == self._active:
            return
        self._saved[self._active] = self._state()
        for a, v in zip(self._STATE, self._saved[which], strict=True):
            setattr(self, a, v)
        self._active = which

    def _load_full(self, data: _Data) -> None:
        """Update the structure's model in place: bounds, costs, big-M coefficients."""
        self._use("full")
        h, st = self.h, self.st
        idx_c = np.arange(st.ncol, dtype=np.int32)
        idx_r = np.arange(st.nrow, dtype=np.int32)
        h.changeColsBounds(st.ncol, idx_c, data.col_lb, data.col_ub)
        h.changeRowsBounds(st.nrow, idx_r, data.row_lb, data.row_ub)
        changed = np.flatnonzero(data.cost != self._last_cost).astype(np.int32)
        if len(changed):
            h.changeColsCost(len(changed), changed, data.cost[changed])
            self._last_cost = data.cost
        for r, c, v in zip(
            data.coeff_rows.tolist(),
            data.coeff_cols.tolist(),
            data.coeff_vals.tolist(),
            strict=True,
        ):
            h.changeCoeff(r, c, v)

    def _load_reduced(self, data: _Data) -> bool:
        """Pass HiGHS only what this instance leaves open (our own presolve, exact).

        Columns fixed by their bounds (x_0, emergency neighbours, pruned binaries, eps of
        guaranteed pairs) are substituted into the row bounds; rows left with no free column
        (switched-off side rows, finished disjunctions, the rollout of an emergency neighbour)
        are dropped after checking them (see the module docstring for sizes and gains).
        Returns False when a dropped row is violated: the instance is infeasible.
        """
        st = self.st
        vals = self._A.data.copy()
        vals[self._big_m_pos[data.coeff_cols]] = data.coeff_vals
        fixed = data.col_lb == data.col_ub
        xf = np.where(fixed, data.col_lb, 0.0)
        act = np.bincount(self._A_row, weights=vals * xf[self._A_col], minlength=st.nrow)
        keep_entry = ~fixed[self._A_col]
        has_free = np.bincount(self._A_row[keep_entry], minlength=st.nrow) > 0
        bounded = (data.row_lb > -_INF) | (data.row_ub < _INF)
        dead = bounded & ~has_free
        if dead.any():
            tol = 1e-6 * (1.0 + np.abs(act[dead]))
            if np.any(act[dead] < data.row_lb[dead] - tol) or np.any(
                act[dead] > data.row_ub[dead] + tol
            ):
                return False
        live = bounded & has_free
        kc = np.flatnonzero(~fixed).astype(np.int32)
        kr = np.flatnonzero(live).astype(np.int32)
        offset = float(data.cost @ xf)
        rl = data.row_lb[kr] - act[kr]
        ru = data.row_ub[kr] - act[kr]
        self._use("reduced")
        h = self.h
        if self._kr is not None and np.array_equal(kc, self._kc) and np.array_equal(kr, self._kr):
            # Same columns and rows as the model HiGHS holds (measured: 84 % of the steps in
            # the paper scenario): update it in place, so that HiGHS keeps its basis.
            nc, nr = len(kc), len(kr)
            h.changeColsBounds(nc, np.arange(nc, dtype=np.int32), data.col_lb[kc], data.col_ub[kc])
            h.changeRowsBounds(nr, np.arange(nr, dtype=np.int32), rl, ru)
            cost = data.cost[kc]
            ch = np.flatnonzero(cost != self._red_cost).astype(np.int32)
            if len(ch):
                h.changeColsCost(len(ch), ch, cost[ch])
                self._red_cost = cost
            h.changeObjectiveOffset(offset)
            self.n_reduced_updates += 1
            mr = self._pos_r[data.coeff_rows].tolist()
            mc = self._pos[data.coeff_cols].tolist()
            for r, c, v in zip(mr, mc, data.coeff_vals.tolist(), strict=True):
                h.changeCoeff(r, c, v)
            self._xf = xf
            return True
        memory = self._read_basis() if self._kr is not None else None
        self.n_reduced_builds += 1
        pos_c = np.full(st.ncol, -1, dtype=np.int32)
        pos_c[kc] = np.arange(len(kc), dtype=np.int32)
        pos_r = np.full(st.nrow, -1, dtype=np.int32)
        pos_r[kr] = np.arange(len(kr), dtype=np.int32)
        ent = keep_entry & live[self._A_row]
        new_col = pos_c[self._A_col[ent]]
        start = np.zeros(len(kc) + 1, dtype=np.int32)
        np.cumsum(np.bincount(new_col, minlength=len(kc)), out=start[1:])
        h.passModel(
            len(kc),
            len(kr),
            int(ent.sum()),
            int(highspy.MatrixFormat.kColwise),
            int(highspy.ObjSense.kMinimize),
            offset,
            data.cost[kc],
            data.col_lb[kc],
            data.col_ub[kc],
            rl,
            ru,
            start,
            pos_r[self._A_row[ent]],
            vals[ent],
            np.zeros(len(kc), dtype=np.int32),
        )
        self._red_cost = data.cost[kc]
        self._kc, self._pos, self._xf, self._kr, self._pos_r = kc, pos_c, xf, kr, pos_r
        self._last_integ = np.zeros(st.ncol, dtype=np.int32)
        if memory is not None and self.params.reduced_lp_memory:
            self._start_from(memory, data)
        return True

    def _read_basis(self) -> tuple | None:
        """The basis HiGHS holds for the current reduced model, with its column and row maps
        (int8 statuses), or None when it has none."""
        bas = self.h.getBasis()
        if not bas.valid:
            return None
        cs = np.fromiter(map(int, bas.col_status), dtype=np.int8, count=len(self._kc))
        rs = np.fromiter(map(int, bas.row_status), dtype=np.int8, count=len(self._kr))
        return cs, self._pos, rs, self._pos_r

    def _start_from(self, memory: tuple, data: _Data) -> None:
        """Start HiGHS on the reduced model just passed from the previous model's basis
        (``memory`` from :meth:`_read_basis`): kept columns and rows take their old status, new
        columns are nonbasic at a bound and new rows basic; then as many row slacks are made
        basic (or columns nonbasic) as the basic count is off, and HiGHS's factorization repairs
        what is left singular. Measured in the paper scenario: the root LP takes a few dozen
        iterations instead of about 400 from the slack basis."""
        old_c, old_pos_c, old_r, old_pos_r = memory
        lower, basic, upper, zero = (int(k) for k in _BASIS_KINDS)
        lb = data.col_lb[self._kc]
        ub = data.col_ub[self._kc]
        at_bound = np.where(lb > -_INF, lower, np.where(ub < _INF, upper, zero)).astype(np.int8)
        j = old_pos_c[self._kc]
        c2 = np.where(j >= 0, old_c[np.maximum(j, 0)], at_bound)
        j = old_pos_r[self._kr]
        r2 = np.where(j >= 0, old_r[np.maximum(j, 0)], basic).astype(np.int8)
        diff = len(r2) - int(np.count_nonzero(c2 == basic)) - int(np.count_nonzero(r2 == basic))
        if diff > 0:
            r2[np.flatnonzero(r2 != basic)[:diff]] = basic
        elif diff < 0:
            k = np.flatnonzero(c2 == basic)[:-diff]
            c2[k] = at_bound[k]
        kinds = _BASIS_KIND_BY_INT
        b = highspy.HighsBasis()
        b.col_status = [kinds[v] for v in c2.tolist()]
        b.row_status = [kinds[v] for v in r2.tolist()]
        b.valid = True
        self.h.setBasis(b)

    def _cols(self, full_idx: np.ndarray) -> np.ndarray:
        """Model column indices of full-structure columns (all free, so all in the model)."""
        return self._pos[full_idx]

    def _x(self) -> np.ndarray:
        """The model's primal solution as a full-structure column vector."""
        x = self._xf.copy()
        x[self._kc] = self.h.getSolution().col_value
        return x

    # ---------------------------------------------------------------------------------- solve

    def solve(self, inp: LocalInput, warm_start: LocalResult | None = None) -> LocalResult:
        """Solve P_i(t) for ``inp``; see the module docstring for the formulation.

        Raises
        ------
        ValueError
            Malformed input (shapes, NaN/inf, wrong neighbour or obstacle count).
        """
        p, st = self.params, self.st
        d = validate_input(p, inp)
        if d["x_neighbours"].shape[0] != st.n_nb or d["obstacles"].shape[0] != st.n_obs:
            raise ValueError(
                f"structure is ({st.n_nb} neighbours, {st.n_obs} obstacles), input has "
                f"({d['x_neighbours'].shape[0]}, {d['obstacles'].shape[0]})"
            )
        data = build_data(st, p, d, bool(inp.relax_xi_v))
        try:
            if data.x0_outside_xi:
                return self._make(SolveStatus.INFEASIBLE, data, None, math.inf, math.inf, 0, 0.0)
            if not self.reduced or data.n_free == 0:
                self._load_full(data)  # a pure LP: hot-started from the previous one
            elif not self._load_reduced(data):
                return self._make(SolveStatus.INFEASIBLE, data, None, math.inf, math.inf, 0, 0.0)
            # fixed binaries (lb == ub) are declared continuous: same feasible set, less MIP work
            integ = st.integrality.copy()
            integ[data.col_lb == data.col_ub] = 0
            data.integrality = integ
            return self._solve_loaded(d, data, warm_start)
        except Exception as exc:  # noqa: BLE001 - solver trouble is a result, not a crash
            log.warning("HiGHS failed: %s", exc)
            return self._failed(SolveStatus.ERROR, data, str(exc))
        finally:
            self.n_solves += 1

    def _set_integrality(self, integ: np.ndarray) -> None:
        """Integrality (full-structure vector) of the model's columns."""
        ch = np.flatnonzero(integ[self._kc] != self._last_integ[self._kc])
        if len(ch):
            cols = self._kc[ch]
            self.h.changeColsIntegrality(len(ch), ch.astype(np.int32), integ[cols])
            self._last_integ = integ

    def _run(self, budget_s: float, relaxation: bool, root: bool = False) -> float:
        """One HiGHS run within ``budget_s``; returns its run time [s].

        LPs (``relaxation``) are solved as true LPs (every column continuous), so that the
        simplex hot-starts from the basis of the previous LP; the MIP gets its integrality back.
        """
        h = self.h
        if relaxation:
            self._set_integrality(self._continuous)
        else:
            self._set_integrality(self._mip_integrality)
        # re-solved LPs: no presolve, so that the simplex hot-starts from the previous basis
        lp_pre = self.params.lp_presolve or (root and self.params.root_lp_presolve)
        want = "off" if (relaxation and not lp_pre) else self._presolve
        if want != self._presolve_now:
            h.setOptionValue("presolve", want)
            self._presolve_now = want
        t0 = h.getRunTime()
        # HiGHS 1.16 has two clocks (both measured): the MIP branch and bound applies time_limit
        # to each run() (8 runs of a hard MIP with time_limit 0.02 each stop at ~20 ms; offset by
        # getRunTime() they took 24, 45, 94, 184, 403 ... ms), but an LP, and a MIP that presolve
        # reduces to an LP, is checked against the run time accumulated over ALL runs of the
        # object (once that passed the limit, every such solve "timed out" after 4 us). So LPs
        # get the offset limit, the MIP the per-run one.
        if not math.isfinite(budget_s):
            limit = _INF
        elif relaxation:
            limit = t0 + budget_s
        else:
            limit = budget_s
        h.setOptionValue("time_limit", limit)
        h.run()
        return h.getRunTime() - t0

    def _solve_loaded(self, d: dict, data: _Data, warm_start: LocalResult | None) -> LocalResult:
        """LP dive (bound + rounding incumbent), then the MIP only if the gap is still open.

        1. LP relaxation (binaries in [0, 1]): infeasible => P_i(t) infeasible; else a valid lower
           bound ``z_lp``.
        2. Rounding: each free pair/obstacle step takes its side with the largest LP value; the
           LP with those binaries fixed gives a feasible point ``z_inc`` (if feasible).
        3. If ``(z_inc - z_lp) / max(1, |z_inc|) <= mip_rel_gap`` the rounded point is optimal
           within the gap (bound from step 1): done, no branch and bound. Else the MIP is solved
           with the rounded point (or the shifted previous plan) as its start.
        The answer depends only on the instance, never on the warm start.
        """
        h, p = self.h, self.params
        self._mip_integrality = data.integrality
        tl = float(p.time_limit_s)
        budget = tl if (math.isfinite(tl) and tl > 0) else math.inf
        used = 0.0
        inc_x = None
        inc_obj = math.inf
        bound = -math.inf
        free_b = data.free_cols
        if self.lp_dive and len(free_b):
            used += self._run(budget, relaxation=True, root=True)
            ms = h.getModelStatus()
            if ms in (
                highspy.HighsModelStatus.kInfeasible,
                highspy.HighsModelStatus.kUnboundedOrInfeasible,
            ):
                return self._make(SolveStatus.INFEASIBLE, data, None, math.inf, math.inf, 0, used)
            if ms == highspy.HighsModelStatus.kOptimal:
                bound = float(h.getInfo().objective_function_value)
                x_lp = self._x()
                bv = x_lp[free_b]
                if np.all(np.minimum(bv, 1.0 - bv) <= _INT_TOL):
                    # the relaxation's optimum is integral: it is the MILP's optimum
                    return self._make(SolveStatus.OPTIMAL, data, x_lp, bound, 0.0, 0, used)
                fix_lb, fix_ub = self._round(x_lp, data)
                free_m = self._cols(free_b)
                h.changeColsBounds(len(free_b), free_m, fix_lb, fix_ub)
                used += self._run(max(budget - used, 1e-6), relaxation=True)
                if h.getModelStatus() == highspy.HighsModelStatus.kOptimal:
                    inc_obj = float(h.getInfo().objective_function_value)
                    inc_x = self._x()
                h.changeColsBounds(len(free_b), free_m, data.col_lb[free_b], data.col_ub[free_b])
                if inc_x is not None:
                    gap = (inc_obj - bound) / max(1.0, abs(inc_obj))
                    if gap <= p.mip_rel_gap:
                        return self._make(
                            SolveStatus.OPTIMAL, data, inc_x, inc_obj, max(gap, 0.0), 0, used
                        )
        n_lps = 0
        if self.lp_dive and p.max_bnb_lps > 0 and len(free_b) and math.isfinite(bound):
            done, inc_x, inc_obj, n_lps, t_bnb = self._bnb(
                data, x_lp, bound, inc_x, inc_obj, budget - used
            )
            used += t_bnb
            if done and inc_x is not None:
                gap = min(max((inc_obj - bound) / max(1.0, abs(inc_obj)), 0.0), p.mip_rel_gap)
                return self._make(SolveStatus.OPTIMAL, data, inc_x, inc_obj, gap, n_lps, used)
            if done:
                return self._make(
                    SolveStatus.INFEASIBLE, data, None, math.inf, math.inf, n_lps, used
                )
        if not len(free_b):
            # every binary fixed by pruning: P_i(t) is an LP, solved as one (see _run's clocks)
            used += self._run(max(budget - used, 1e-6), relaxation=True)
            return self._result_from_mip(data, False, used, None, math.inf, -math.inf)
        warm = False
        if inc_x is not None:
            h.setSolution(self._full_solution(inc_x))
        elif warm_start is not None and warm_start.feasible:
            warm = self._set_warm_start(warm_start, d, data)
        remaining = budget - used
        if remaining <= 0:
            if inc_x is not None:
                gap = (inc_obj - bound) / max(1.0, abs(inc_obj))
                return self._make(SolveStatus.FEASIBLE, data, inc_x, inc_obj, gap, 0, used)
            return self._make(SolveStatus.TIMEOUT, data, None, math.inf, math.inf, 0, used)
        used += self._run(remaining, relaxation=False)
        return self._result_from_mip(data, warm, used, inc_x, inc_obj, bound)

    def _bnb(
        self,
        data: _Data,
        x_root: np.ndarray,
        z_root: float,
        inc_x: np.ndarray | None,
        inc_obj: float,
        budget_s: float,
    ) -> tuple[bool, np.ndarray | None, float, int, float]:
        """Depth-first branch and bound on the disjunctions, HiGHS as the LP solver.

        A node fixes some disjunctions (pair or obstacle step) to one side; its children fix the
        most undecided free disjunction (smallest largest side value in the node LP) to each of
        its sides, best LP value first. Since exactly one side holds in every integer point the
        children partition the node. A node is pruned when its LP is infeasible or its value is
        within ``mip_rel_gap`` of the incumbent; an LP point whose free binaries are integral is
        a new incumbent. Returns (finished, x, objective, LPs solved, time); when not finished
        within ``max_bnb_lps`` LPs or the budget, the caller hands the incumbent to HiGHS MIP.
        """
        h, p = self.h, self.params
        free_b = data.free_cols
        free_m = self._cols(free_b)
        groups = data.free_groups
        lb0 = data.col_lb[free_b]
        ub0 = data.col_ub[free_b]
        gid, g_start = np.unique(groups, return_index=True)
        order = np.argsort(groups, kind="stable")
        members = np.split(order, np.searchsorted(groups[order], gid)[1:])
        tol_int = _INT_TOL
        used = 0.0
        n_lps = 0

        def cutoff() -> float:
            if inc_x is None:
                return math.inf
            return inc_obj - max(p.mip_rel_gap * abs(inc_obj), 1e-9 * max(1.0, abs(inc_obj)))

        # stack entries: (fixed member index list, parent bound)
        stack: list[tuple[tuple[int, ...], float, np.ndarray | None]] = [((), z_root, x_root)]
        heap: list = []  # best-first once an incumbent exists (search = "hybrid")
        counter = 0
        finished = True
        while stack or heap:
            if stack:
                fixed, parent_z, x_node = stack.pop()
            else:
                parent_z, _, fixed = heapq.heappop(heap)
                x_node = None
            if parent_z >= cutoff():
                continue
            if x_node is None:
                if n_lps >= p.max_bnb_lps or used >= budget_s:
                    finished = False
                    break
                lb = lb0.copy()
                ub = ub0.copy()
                for gi in fixed:  # gi indexes free_b: that side = 1, its group's others = 0
                    grp = members[np.searchsorted(gid, groups[gi])]
                    ub[grp] = 0.0
                    lb[gi] = ub[gi] = 1.0
                h.changeColsBounds(len(free_b), free_m, lb, ub)
                used += self._run(max(budget_s - used, 1e-6), relaxation=True)
                n_lps += 1
                if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
                    continue
                z = float(h.getInfo().objective_function_value)
                if z >= cutoff():
                    continue
                x_node = self._x()
            else:
                z = parent_z
            bv = x_node[free_b]
            frac = np.minimum(bv, 1.0 - bv) > tol_int
            if not frac.any():
                inc_x, inc_obj = x_node, z
                continue
            best_g, best_val = None, math.inf
            rule = p.branching
            for mem in members:
                if frac[mem].any():
                    if rule == "first":  # first fractional disjunction (pair-major, k up)
                        best_g = mem
                        break
                    if rule in ("earliest", "latest"):  # earliest (latest) step over all
                        kk = float(data.free_steps[mem[0]])
                        kk = -kk if rule == "latest" else kk
                        if kk < best_val:
                            best_g, best_val = mem, kk
                        continue
                    # "undecided": smallest largest side value; "decided": the largest
                    mx = float(bv[mem].max())
                    mx = -mx if rule == "decided" else mx
                    if mx < best_val:
                        best_g, best_val = mem, mx
            sides = best_g[np.argsort(-bv[best_g], kind="stable")]
            sides = sides[ub0[sides] > 0.5]
            if p.search == "hybrid" and inc_x is not None:
                for gi in sides:
                    counter += 1
                    heapq.heappush(heap, (z, counter, fixed + (int(gi),)))
                continue
            for gi in sides[::-1]:  # best side popped first
                stack.append((fixed + (int(gi),), z, None))
        h.changeColsBounds(len(free_b), free_m, lb0, ub0)
        return finished, inc_x, inc_obj, n_lps, used

    def _full_solution(self, x: np.ndarray) -> highspy.HighsSolution:
        sol = highspy.HighsSolution()
        sol.col_value = x[self._kc].tolist()
        sol.value_valid = True
        return sol

    def _round(self, x_lp: np.ndarray, data: _Data) -> tuple[np.ndarray, np.ndarray]:
        """Bounds fixing each free disjunction (pair or obstacle step) to its largest LP side."""
        free_b = data.free_cols
        val = np.zeros(len(free_b))
        groups = data.free_groups  # group id of each free binary (one disjunction)
        score = x_lp[free_b] + 1e-9 * np.arange(len(free_b))[::-1]
        order = np.lexsort((-score, groups))
        first = np.ones(len(order), dtype=bool)
        first[1:] = groups[order][1:] != groups[order][:-1]
        val[order[first]] = 1.0
        return val, val.copy()

    def _failed(self, status: SolveStatus, data: _Data, model_status: str) -> LocalResult:
        stats = SolverStats(
            status, 0.0, 0, math.inf, math.inf, self.st.n_binaries, data.n_free, False, model_status
        )
        return LocalResult(status, stats)

    def _result_from_mip(
        self,
        data: _Data,
        warm: bool,
        used: float,
        inc_x: np.ndarray | None,
        inc_obj: float,
        bound: float,
    ) -> LocalResult:
        h = self.h
        ms = h.getModelStatus()
        info = h.getInfo()
        has_sol = int(info.primal_solution_status) == 2
        if ms == highspy.HighsModelStatus.kOptimal and has_sol:
            status = SolveStatus.OPTIMAL
        elif ms in _STATUS_NAMES and _STATUS_NAMES[ms] is SolveStatus.INFEASIBLE:
            status = SolveStatus.INFEASIBLE
        elif ms in (
            highspy.HighsModelStatus.kTimeLimit,
            highspy.HighsModelStatus.kIterationLimit,
            highspy.HighsModelStatus.kSolutionLimit,
            highspy.HighsModelStatus.kInterrupt,
            highspy.HighsModelStatus.kObjectiveBound,
            highspy.HighsModelStatus.kObjectiveTarget,
        ):
            status = SolveStatus.FEASIBLE if has_sol else SolveStatus.TIMEOUT
        else:
            status = SolveStatus.ERROR
        if has_sol and status in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE):
            x = self._x()
            obj = float(info.objective_function_value)
            gap = float(info.mip_gap)
            if status is SolveStatus.OPTIMAL and not (math.isfinite(gap) and gap >= 0.0):
                gap = 0.0  # a pure LP (every binary fixed by pruning) solved to optimality
        elif status is SolveStatus.TIMEOUT and inc_x is not None:
            gap = max(float(info.mip_dual_bound), bound) if has_sol else bound
            gap = (inc_obj - gap) / max(1.0, abs(inc_obj)) if math.isfinite(gap) else math.inf
            status, x, obj = SolveStatus.FEASIBLE, inc_x, inc_obj
        else:
            x, obj, gap = None, math.inf, math.inf
        return self._make(
            status,
            data,
            x,
            obj,
            gap,
            max(int(info.mip_node_count), 0),  # -1 when HiGHS saw a pure LP
            used,
            warm,
            h.modelStatusToString(ms),
        )

    def _make(
        self,
        status: SolveStatus,
        data: _Data,
        x: np.ndarray | None,
        obj: float,
        gap: float,
        nodes: int,
        used_s: float,
        warm: bool = False,
        model_status: str = "",
    ) -> LocalResult:
        st = self.st
        stats = SolverStats(
            status=status,
            solve_time_s=float(used_s),
            nodes=nodes,
            mip_gap=gap,
            objective=obj,
            n_binaries=st.n_binaries,
            n_binaries_free=data.n_free,
            warm_started=warm,
            model_status=model_status or status.value,
        )
        if x is None or status not in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE):
            return LocalResult(status, stats)
        X = x[st.X]
        U = x[st.UP] - x[st.UM]
        for v, (xs, us) in data.em_states.items():  # exact values of the fixed rollouts
            X[v], U[v] = xs, us
        return LocalResult(
            status=status,
            stats=stats,
            u0=U[0, 0].copy(),
            states_self=X[0].copy(),
            inputs_self=U[0].copy(),
            states_neighbours=X[1:].copy(),
            inputs_neighbours=U[1:].copy(),
            slacks=x[st.EPS].copy(),
            binaries_pairs=np.round(x[st.BP]).astype(np.int8),
        )

    def _set_warm_start(self, prev: LocalResult, d: dict, data: _Data) -> bool:
        """Offer the shifted previous plan as a MIP start (binaries only, HiGHS completes it).

        The inputs of the previous plan shifted by one step (the last repeated) are rolled out
        from the measured states; each free pair/obstacle binary takes the side with the largest
        margin on that rollout. HiGHS checks the start; the optimum never depends on it.
        """
        st, p = self.st, self.params
        n, N = st.n, st.N
        if not len(data.free_cols):
            # Nothing to choose: every binary is fixed by pruning. Measured on HiGHS 1.16: a
            # partial MIP start on such a model makes HiGHS complete it under the time limit of
            # the run time accumulated over all runs, so after ~time_limit of solver time every
            # warm-started solve "timed out" within 0.3 ms (289 of 300 solves).
            return False
        if prev.inputs_self is None or prev.inputs_neighbours is None:
            return False
        if prev.inputs_neighbours.shape[0] != st.n_nb:
            return False
        U_prev = np.concatenate([prev.inputs_self[None], prev.inputs_neighbours])
        U_sh = np.concatenate([U_prev[:, 1:], U_prev[:, -1:]], axis=1)
        U_sh = np.clip(U_sh, -p.a_nominal_m_s2, p.a_nominal_m_s2)
        X0 = np.vstack([d["x_self"][None], d["x_neighbours"]])
        P = np.empty((st.nv, N + 1, n))
        for v in range(st.nv):
            if v in data.em_states:
                P[v] = data.em_states[v][0][:, :n]
            else:
                P[v] = p.model.rollout(X0[v], U_sh[v])[:, :n]
        idx: list[np.ndarray] = []
        val: list[np.ndarray] = []
        sides_a = np.arange(st.ns) // 2
        sides_sg = np.where(np.arange(st.ns) % 2 == 0, 1.0, -1.0)
        lb, ub = data.col_lb, data.col_ub
        for pi, (v, w) in enumerate(st.pairs):
            marg = sides_sg * (P[v, 1:][:, sides_a] - P[w, 1:][:, sides_a])  # (N, ns)
            cols = st.BP[pi]
            b = np.zeros_like(marg)
            marg = np.where(ub[cols] > 0.5, marg, -np.inf)
            b[np.arange(N), np.argmax(marg, axis=1)] = 1.0
            b = np.clip(b, lb[cols], ub[cols])
            idx.append(cols.ravel())
            val.append(b.ravel())
        if st.n_obs:
            obs = d["obstacles"]
            m = p.obstacle_margin_m
            c_obs = np.where(sides_sg > 0, obs[:, 1, sides_a] + m, -obs[:, 0, sides_a] + m)
            for v in range(st.nv):
                tol = p.neighbour_obstacle_tolerance_m if v > 0 else 0.0
                for o in range(st.n_obs):
                    cols = st.BO[v, o]
                    marg = sides_sg * P[v, 1:][:, sides_a] - c_obs[o] + tol
                    marg = np.where(ub[cols] > 0.5, marg, -np.inf)
                    b = np.zeros_like(marg)
                    b[np.arange(N), np.argmax(marg, axis=1)] = 1.0
                    b = np.clip(b, lb[cols], ub[cols])
                    idx.append(cols.ravel())
                    val.append(b.ravel())
        if not idx:
            return False
        ii = np.concatenate(idx)
        vv = np.concatenate(val)
        in_model = self._pos[ii] >= 0  # fixed columns are not in a reduced model
        ii = self._pos[ii[in_model]].astype(np.int32)
        vv = vv[in_model]
        status = self.h.setSolution(len(ii), ii, vv)
        return status != highspy.HighsStatus.kError


class LocalProblemCache:
    """One :class:`LocalProblem` per structure key ``(n_neighbours, n_obstacles)``."""

    def __init__(self, params: LocalProblemParams):
        self.params = params
        self._problems: dict[tuple[int, int], LocalProblem] = {}

    def get(self, n_neighbours: int, n_obstacles: int) -> LocalProblem:
        key = (int(n_neighbours), int(n_obstacles))
        prob = self._problems.get(key)
        if prob is None:
            prob = LocalProblem(self.params, *key)
            self._problems[key] = prob
        return prob

    def solve(self, inp: LocalInput, warm_start: LocalResult | None = None) -> LocalResult:
        """Validate shapes, pick the structure, solve. Raises ValueError on malformed input."""
        n = self.params.n_axes
        xn = np.asarray(inp.x_neighbours, dtype=float)
        obs = np.asarray(inp.obstacles, dtype=float)
        k = xn.shape[0] if xn.ndim == 2 else (0 if xn.size == 0 else -1)
        o = obs.shape[0] if obs.ndim == 3 else (0 if obs.size == 0 else -1)
        if k < 0 or o < 0 or (xn.ndim == 2 and xn.shape[1] != self.params.n_states):
            raise ValueError(
                f"x_neighbours must be (k, {self.params.n_states}), obstacles (o, 2, {n})"
            )
        ws = warm_start
        if ws is not None and (ws.states_neighbours is None or ws.states_neighbours.shape[0] != k):
            ws = None
        return self.get(k, o).solve(inp, ws)

    def __len__(self) -> int:
        return len(self._problems)
