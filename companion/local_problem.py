"""Local problem P_i(t) of Borrelli, Keviczky and Balas: (16) with the slacks (19)-(22), in HiGHS.

One highspy model per *structure* (horizon N, neighbour count, obstacle count, planar or 3-D) is
built once and cached (:class:`LocalProblemCache`); each step changes only column bounds, row
bounds and the big-M coefficients of the free binaries, in batches. Everything else (the logic
state of the neighbours, the hybrid speed relaxation, which pairs can meet) is expressed through
bounds, so the structure never changes with the emergency pattern.

Formulation (the only place where each constraint family lives is
:class:`companion.local_problem_formulation.Structure`):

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
  velocities plus a check of the measured one, and is written that way (no rows). Over a
  belief model's augmented state (issue 10: rows on velocity, lag and delay states, ranged
  ``-h <= H x <= h`` with ``xi_v_symmetric``) a row at k >= 1 that every input sequence in the
  box keeps is left out (``drop_implied_xi_rows``): its exact range under the input box is the
  free response plus ``a_nom`` times the absolute impulse-response sum of the row
  (:func:`reachable_outputs_linear`, the support function of the reachable set, no LP), so the
  feasible set is unchanged. On the px4-sih-accel belief every such row is implied (1500 -> 480
  LP rows), on the combined rung's a third.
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
* Pruning: with the upper value ``U_s``: a side whose ``U_s`` falls short of ``2 hw`` (of ``c``
  for obstacles) by more than HiGHS's primal feasibility tolerance 1e-7 is impossible (a plan
  braked onto a face leaves the next step's shifted plan exactly at ``U_s = c``, where rounding
  must not decide): ``b_s`` fixed to 0 and its row switched off; if some side has ``L_s >= c`` the
  pair/step is guaranteed: one such side (the right-of-way one if possible) is fixed to 1, the
  others to 0, ``eps`` to 0, the rows switched off. Only the rest are free binaries.
* Slack rows (``eps_strengthening``), one per pair/step with a free side that its reach can
  meet only with the slack (``2 hw <= U_s < c``): ``d_safe eps >= sum_s (c - U_s)+ b_s``. Every
  integer point satisfies it (the side's row with ``b_s = 1`` and ``sigma d <= U_s``), so the
  MILP is unchanged; the LP relaxation can no longer pick such a side fractionally without
  paying for its slack (root bound of the pinned px4 formation 104 -> 108 of an optimum 120).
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

Solving (``LocalProblem.solve`` in :mod:`companion.local_problem_solver`, over the HiGHS models
of :mod:`companion.local_problem_highs`): an instance whose binaries are all fixed by pruning is a
pure LP, solved on the structure's model after changing bounds, row bounds, costs and big-M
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
3. otherwise a branch and bound on the disjunctions (children = the sides of the most
   undecided fractional disjunction, the one whose largest side value is smallest: on the belief
   sets half the LPs of taking the first one; HiGHS as the LP solver, depth-first until an
   incumbent, then best-first, pruning at ``mip_rel_gap``), up to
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

Third series (issues 10 and 12, the belief model; ``python3 -m tools.bench_milp --set all``,
200 instances per set recorded once with the previous code and solved by both, random order,
min of 3 passes, time limit off, wall time with Python; 2-core Xeon under load 4-5 from other
sessions; ms p50 / p95 / max; BENCHMARKS.md, "Local MILP on the belief model", has the details):

=================================================  ============  =============  ==============
variant (cumulative)                               paper (nx 4)  combined (6)   px4 belief (8)
=================================================  ============  =============  ==============
11 as above (first fractional disjunction)         3.2/14.8/39   4.1/19.6/46    8.5/454/1167
12 + (16c)(16d) rows the input box implies: out    (no rows)     rows 936->770  rows 1500->480
13 + slack rows, most undecided disjunction first  3.2/13.9/31   4.0/12.4/30    4.3/48/108
=================================================  ============  =============  ==============

B&B LPs mean / p95 (deterministic): paper 4.5/20 -> 3.4/18, combined 2.6/18 -> 1.6/10, px4
18.2/90 -> 5.1/40. Row 12 alone cut the HiGHS p50 on px4 from 5.2 to 3.0 ms, with the same LPs.
The px4 tail (17 of 200 above 20 ms) is the join of the small triangle along the zone boundary:
two pair disjunctions undecided at about 9 steps each, and a root gap that is temporal (each step's
big-M row is already the hull of its disjunction over the reachable box).

Pure: arrays in, arrays out; the solver time limit is the only clock (inside HiGHS).
"""

from __future__ import annotations

from companion.local_problem_bounds import (
    emergency_rollout,
    reachable_intervals,
    reachable_intervals_linear,
    reachable_outputs_linear,
)
from companion.local_problem_formulation import (
    InstanceData,
    Structure,
    build_data,
    right_of_way_side,
    side_index,
    validate_input,
)
from companion.local_problem_solver import LocalProblem, LocalProblemCache
from companion.local_problem_types import (
    LocalInput,
    LocalProblemParams,
    LocalResult,
    SolverStats,
    SolveStatus,
)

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
    "reachable_outputs_linear",
    "right_of_way_side",
    "side_index",
    "validate_input",
    "build_data",
    "Structure",
    "InstanceData",
    "emergency_rollout",
    "SPEED_TABLE",
]

SPEED_TABLE = __doc__[__doc__.index("Speed techniques") :]
