"""Data types of the local problem P_i(t) (:mod:`companion.local_problem`): its parameters, one
instance's input, the solver statistics and the result. Shapes and units in each docstring.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from companion.model import LinearModel

__all__ = ["SolveStatus", "LocalProblemParams", "LocalInput", "SolverStats", "LocalResult"]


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
    branching: str = "undecided"  # disjunction choice in the B&B: first|earliest|undecided|decided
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
    # the slack each free pair side needs (d_safe eps >= sum (c - U_s)+ b_s), a valid row
    eps_strengthening: bool = True
    # braking terminal set X_f of vehicle i next to obstacles (docs/LIVENESS.md, section 4;
    # companion/local_problem_terminal.py): a stop point r, x_N - (r, 0) in the nominal
    # invariant set of the emergency gain and the closed-loop stop clear of every obstacle.
    # Built only with obstacles, for the double integrator with a box Xi_v (else ignored).
    terminal_set: bool = False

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
    ``neighbour_x0_spread`` (k, nx) or None: half-widths of the box a nominal neighbour's state
    at k = 0 is known within (a peer state that is periods old: the neighbour has flown some
    admissible input since, :meth:`companion.robust_design.RobustDesign.peer_states`); its
    x_0 is then a decision of P_i(t) within ``x_neighbours -+ spread``. None or 0: exact.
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
    neighbour_x0_spread: np.ndarray | None = None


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
