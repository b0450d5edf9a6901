"""The formulation of P_i(t) (:mod:`companion.local_problem`, whose docstring states it): the
columns and rows of one structure (:class:`Structure`, built once), the right-of-way rule, the
validation of an instance, and the bounds, right-hand sides and big-M values of one instance
(:func:`build_data`: pruning, guaranteed pairs, (16c)(16d) rows that cannot bind).

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import highspy
import numpy as np

from companion.local_problem_bounds import (
    di_position_gain,
    emergency_rollout,
    free_response_spread,
    reachable_intervals,
    reachable_intervals_linear,
    reachable_outputs_linear,
    speed_boxes,
    xi_box,
)
from companion.local_problem_terminal import TERMINAL_CLEARANCE_M, terminal_design
from companion.local_problem_types import LocalInput, LocalProblemParams, LocalResult

__all__ = [
    "Structure",
    "InstanceData",
    "build_data",
    "right_of_way_side",
    "side_index",
    "validate_input",
    "warm_start_binaries",
]

_INF = highspy.kHighsInf
_FEAS_TOL = 1e-7  # HiGHS's default primal_feasibility_tolerance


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
    if inp.neighbour_x0_spread is None:
        out["x0_spread"] = np.zeros((k, nx))
    else:
        sp = arr("neighbour_x0_spread", (k, nx))
        if np.any(sp < 0):
            raise ValueError("LocalInput.neighbour_x0_spread: half-widths must be >= 0")
        out["x0_spread"] = np.where(em[:, None], 0.0, sp)  # an emergency rollout is exact
    return out


# ------------------------------------------------------------------------------ the structure


class Structure:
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
        self.xi_box = xi_box(Hb, hb) if H.shape[1] == n else None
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
        # the slack a side needs (valid inequality, per instance): d_safe eps - sum_s kappa_s b_s
        # >= 0, kappa_s = c - U_s > 0 for a side that its reach U_s can only meet with eps > 0
        self.R_pair_eps = new_rows((npair, N))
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
                    put(self.R_pair_eps[pi, k], self.BP[pi, k, s], -1.0)  # -kappa, set per solve
                put(self.R_pair_eps[pi, k], self.EPS[pi, k], p.d_safe_m)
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
        # braking terminal set of vehicle i (local_problem_terminal): per obstacle side a
        # continuous z <= each braking row sigma (p_N + slope v_N)_a - icpt and the big-M row
        # z - M b >= c - M (one big-M row per binary, like the other sides)
        self.term = terminal_design(p) if (p.terminal_set and n_obs) else None
        if self.term is not None:
            td = self.term
            nt = len(td.slope)
            self.ZT = cols((n_obs, ns))
            self.BT = cols((n_obs, 1, ns), integer=True)
            self.R_ttail = new_rows((n_obs, ns, nt))
            self.R_tside = new_rows((n_obs, 1, ns))
            self.R_tsum = new_rows((n_obs, 1))
            for o in range(n_obs):
                for s in range(ns):
                    a, sg = s // 2, (1.0 if s % 2 == 0 else -1.0)
                    for t in range(nt):
                        row = self.R_ttail[o, s, t]
                        put(row, self.X[0, N, a], sg)
                        if td.slope[t] != 0.0:
                            put(row, self.X[0, N, n + a], sg * td.slope[t])
                        put(row, self.ZT[o, s], -1.0)
                    put(self.R_tside[o, 0, s], self.ZT[o, s], 1.0)
                    put(self.R_tside[o, 0, s], self.BT[o, 0, s], -1.0)  # -M, set per solve
                    put(self.R_tsum[o, 0], self.BT[o, 0, s], 1.0)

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
class InstanceData:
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
    # -kappa entries of the slack rows R_pair_eps of free binaries (rows active this instance)
    kappa_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    kappa_cols: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    kappa_vals: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _templates(
    st: Structure, p: LocalProblemParams, relax: bool, vbox: np.ndarray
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
    if st.term is not None:
        col_lb[st.BT] = 0.0
        col_ub[st.BT] = 0.0 if relax else 1.0  # relaxed speeds (V-A): no terminal set
    row_lb[st.R_dyn] = 0.0
    row_ub[st.R_dyn] = 0.0
    for a in (col_lb, col_ub, row_lb, row_ub):
        a.setflags(write=False)
    cache[relax] = (col_lb, col_ub, row_lb, row_ub)
    return cache[relax]


def _terminal_data(st, obs, p, lo_p, hi_p, place) -> None:
    """Big-M and pruning of the terminal set's obstacle sides (one disjunction per obstacle,
    placed at step N): each braking row's value is sigma p_N + slope sigma v_N - icpt."""
    td, N, ns = st.term, st.N, st.ns
    sides_a = np.arange(ns) // 2
    sides_sg = np.where(np.arange(ns) % 2 == 0, 1.0, -1.0)
    pos = sides_sg > 0
    sp_lo = np.where(pos, lo_p[sides_a], -hi_p[sides_a])  # (ns,) sigma p_N
    sp_hi = np.where(pos, hi_p[sides_a], -lo_p[sides_a])
    d_lo = -np.abs(td.slope) * td.v_max - td.icpt  # (t,) slope sigma v - icpt, |v| <= v_max
    d_hi = np.abs(td.slope) * td.v_max - td.icpt
    Lz = (sp_lo[:, None] + d_lo[None]).min(axis=1)  # z <= min over the rows
    Uz = (sp_hi[:, None] + d_hi[None]).min(axis=1)
    m = p.obstacle_margin_m
    c_obs = np.where(pos, obs[:, 1, sides_a] + m, -obs[:, 0, sides_a] + m)  # (o, ns)
    shape = (obs.shape[0], 1, ns)
    # the braking point keeps TERMINAL_CLEARANCE_M beyond the margin: a plan ending on its
    # braking curve puts the next step's shifted plan exactly there, and the reachable-set
    # pruning (exact comparisons) must not call that side impossible by a rounding error
    cc = c_obs.reshape(shape) + TERMINAL_CLEARANCE_M
    L = np.broadcast_to(Lz, shape)
    U = np.broadcast_to(Uz, shape)
    place(L, U, cc, cc, st.R_tside, st.BT, st.R_tsum, None, None, step0=N - 1)


def build_data(st: Structure, params: LocalProblemParams, d: dict, relax: bool) -> InstanceData:
    """Bounds, right-hand sides and big-M coefficients of one instance (see module doc)."""
    p = params
    n, N, nv = st.n, st.N, st.nv
    ns = st.ns
    em = np.concatenate([[False], d["emergency"]])
    X0 = np.vstack([d["x_self"][None], d["x_neighbours"]])
    # a neighbour's x_0 known within a box (a stale peer state): a decision of P_i(t) there
    S0 = np.vstack([np.zeros((1, X0.shape[1])), d["x0_spread"]])
    spread = bool(np.any(S0 > 0))
    vbox = speed_boxes(p, relax)
    col_lb, col_ub, row_lb, row_ub = (a.copy() for a in _templates(st, p, relax, vbox))
    cost = st.cost.copy()
    col_lb[st.X[:, 0]] = X0 - S0
    col_ub[st.X[:, 0]] = X0 + S0
    em_states = {}
    traj_lo = np.empty((nv, N + 1, n))
    traj_hi = np.empty((nv, N + 1, n))
    nom = np.flatnonzero(~em)
    b_pos = di_position_gain(p.model)
    if b_pos is not None:
        # the greedy extremes are monotone in the initial position and velocity; b_pos is the
        # stop-point form's larger input gain in the robust design (a position-only
        # Ts^2/2 here made the big-M values and the pruning too tight: false infeasibility)
        lo, _ = reachable_intervals(
            X0[nom] - S0[nom], p.model.period_s, N, p.a_nominal_m_s2, vbox[None], b_pos
        )
        _, hi = reachable_intervals(
            X0[nom] + S0[nom], p.model.period_s, N, p.a_nominal_m_s2, vbox[None], b_pos
        )
    else:
        lo, hi = reachable_intervals_linear(p.model, X0[nom], N, p.a_nominal_m_s2)
        if spread:
            w = free_response_spread(p.model, np.eye(p.n_states)[:n], S0[nom], N)
            lo, hi = lo - w, hi + w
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
            half = np.broadcast_to(half[None], c.shape)
            if spread:
                half = half + free_response_spread(p.model, st.xi_C, S0[nom], N)
            tol = 1e-9 * (1.0 + np.abs(ub_nom))
            implied = (c + half <= ub_nom - tol) & (c - half >= lb_nom + tol)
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
        sv = S0[nom, n : 2 * n]
        x0_outside = bool(np.any(v0 - sv > hi_b + _FEAS_TOL) or np.any(v0 + sv < lo_b - _FEAS_TOL))
        if spread and not x0_outside:  # a neighbour's free x_0: its velocity inside the box
            vc = st.X[nom, 0, n : 2 * n]
            col_lb[vc] = np.maximum(col_lb[vc], lo_b)
            col_ub[vc] = np.maximum(np.minimum(col_ub[vc], hi_b), col_lb[vc])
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

    kap_r: list[np.ndarray] = []
    kap_c: list[np.ndarray] = []
    kap_v: list[np.ndarray] = []

    def place(
        L,
        U,
        c_req,
        c_impossible,
        rows,
        bcols,
        sum_rows,
        pref,
        eps_cols=None,
        eps_rows=None,
        step0=0,
    ):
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
        # impossible only when even the best reachable value misses c by more than the LP's own
        # feasibility tolerance: a plan that brakes at the limit onto a face puts the next
        # step's shifted plan exactly at U = c, and an exact comparison called that (only)
        # side impossible by a rounding error (U - c = -5e-15; 6-vehicle liveness run 129: an
        # infeasible P_i(t) and a 6 s emergency stop on the margin of a box)
        impossible = U < c_impossible - _FEAS_TOL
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
        if eps_rows is not None and p.eps_strengthening and p.d_safe_m > 0:
            # A free side whose reachable upper value U_s stays below c can hold only with the
            # slack: b_s = 1 needs d_safe eps >= c - U_s. With exactly one side per step,
            # d_safe eps >= sum_s (c - U_s)+ b_s is valid for every integer point (the same
            # MILP) and cuts off fractional points that pick such a side without paying for
            # its slack (the root LP bound of the pinned px4 formation rose by about half of
            # its gap to the optimum).
            kappa = np.where(free, np.maximum(c_req - U, 0.0), 0.0)
            live = (kappa > 1e-9).any(axis=2)
            if live.any():
                row_lb[eps_rows[live]] = 0.0
                sel = free & live[..., None]
                kap_r.append(np.broadcast_to(eps_rows[..., None], L.shape)[sel])
                kap_c.append(bcols[sel])
                kap_v.append(-kappa[sel])
        grp = n_groups + np.arange(L.shape[0] * L.shape[1]).reshape(L.shape[0], L.shape[1])
        grp_c.append(np.broadcast_to(grp[..., None], L.shape)[free])
        stp = step0 + np.arange(L.shape[1])
        stp_c.append(np.broadcast_to(stp[None, :, None], L.shape)[free])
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
                st.R_pair_eps[act],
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
    if st.term is not None and not relax:
        _terminal_data(st, d["obstacles"], p, traj_lo[0, N], traj_hi[0, N], place)
        free_t = col_ub[st.BT[:, 0]] > col_lb[st.BT[:, 0]]  # (o, ns): rows of free sides
        row_lb[st.R_ttail[free_t]] = np.broadcast_to(st.term.icpt, st.R_ttail.shape)[free_t]
    coeff_rows = np.concatenate(rows_c) if rows_c else np.zeros(0, dtype=int)
    coeff_cols = np.concatenate(cols_c) if cols_c else np.zeros(0, dtype=int)
    coeff_vals = np.concatenate(vals_c) if vals_c else np.zeros(0)
    groups = np.concatenate(grp_c) if grp_c else np.zeros(0, dtype=int)
    steps = np.concatenate(stp_c) if stp_c else np.zeros(0, dtype=int)
    return InstanceData(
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
        kappa_rows=np.concatenate(kap_r) if kap_r else np.zeros(0, dtype=int),
        kappa_cols=np.concatenate(kap_c) if kap_c else np.zeros(0, dtype=int),
        kappa_vals=np.concatenate(kap_v) if kap_v else np.zeros(0),
    )


def warm_start_binaries(
    st: Structure, params: LocalProblemParams, prev: LocalResult, d: dict, data: InstanceData
) -> tuple[np.ndarray, np.ndarray] | None:
    """Binary values of the shifted previous plan (a MIP start; HiGHS completes it).

    The inputs of the previous plan shifted by one step (the last repeated) are rolled out
    from the measured states; each pair/obstacle binary takes the side with the largest margin
    on that rollout (within its bounds). Returns (structure columns, values), or None when the
    previous plan does not fit this structure.
    """
    p = params
    n, N = st.n, st.N
    if prev.inputs_self is None or prev.inputs_neighbours is None:
        return None
    if prev.inputs_neighbours.shape[0] != st.n_nb:
        return None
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
        return None
    return np.concatenate(idx), np.concatenate(val)
