"""Solving P_i(t) with HiGHS (:mod:`companion.local_problem`, whose docstring states the method):
one HiGHS model per structure updated in place, the reduced LP of an instance with free
binaries, the LP dive, the own disjunctive branch and bound, HiGHS MIP as the fallback, and the
cache of one problem per structure.

Pure: the solver time limit is the only clock (inside HiGHS).
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import sys

import highspy
import numpy as np

from companion.local_problem_bounds import speed_boxes
from companion.local_problem_formulation import (
    InstanceData,
    Structure,
    build_data,
    validate_input,
    warm_start_binaries,
)
from companion.local_problem_types import (
    LocalInput,
    LocalProblemParams,
    LocalResult,
    SolverStats,
    SolveStatus,
)

__all__ = ["LocalProblem", "LocalProblemCache"]

log = logging.getLogger("companion.local_problem")

_INF = highspy.kHighsInf
_INT_TOL = 1e-6  # a binary this close to 0 or 1 counts as integral (as in the B&B)
_BASIS_KINDS = (
    highspy.HighsBasisStatus.kLower,
    highspy.HighsBasisStatus.kBasic,
    highspy.HighsBasisStatus.kUpper,
    highspy.HighsBasisStatus.kZero,
)
_BASIS_KIND_BY_INT = {int(k): k for k in highspy.HighsBasisStatus.__members__.values()}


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
        self.st = Structure(params, self.n_neighbours, self.n_obstacles)
        speed_boxes(params, False)  # Xi_v extents by LP once, here rather than in solve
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
        side_rows = [st.R_pair.ravel(), st.R_obs.ravel()]
        side_cols = [st.BP.ravel(), st.BO.ravel()]
        if st.term is not None:  # the terminal set's obstacle sides
            side_rows.append(st.R_tside.ravel())
            side_cols.append(st.BT.ravel())
        side_rows = np.concatenate(side_rows)
        side_cols = np.concatenate(side_cols)
        for r, c in zip(side_rows.tolist(), side_cols.tolist(), strict=True):
            lo, hi = A.indptr[c], A.indptr[c + 1]
            big_m_pos[c] = lo + int(np.flatnonzero(A.indices[lo:hi] == r)[0])
        self._big_m_pos = big_m_pos
        kappa_pos = np.full(st.ncol, -1, dtype=np.int64)  # each pair binary in its slack row
        eps_rows = np.broadcast_to(st.R_pair_eps[..., None], st.BP.shape)
        for r, c in zip(eps_rows.ravel().tolist(), st.BP.ravel().tolist(), strict=True):
            lo, hi = A.indptr[c], A.indptr[c + 1]
            kappa_pos[c] = lo + int(np.flatnonzero(A.indices[lo:hi] == r)[0])
        self._kappa_pos = kappa_pos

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

    def _load_full(self, data: InstanceData) -> None:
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
        rows = np.concatenate([data.coeff_rows, data.kappa_rows]).tolist()
        cols = np.concatenate([data.coeff_cols, data.kappa_cols]).tolist()
        vals = np.concatenate([data.coeff_vals, data.kappa_vals]).tolist()
        for r, c, v in zip(rows, cols, vals, strict=True):
            h.changeCoeff(r, c, v)

    def _load_reduced(self, data: InstanceData) -> bool:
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
        vals[self._kappa_pos[data.kappa_cols]] = data.kappa_vals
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
            mr = self._pos_r[np.concatenate([data.coeff_rows, data.kappa_rows])].tolist()
            mc = self._pos[np.concatenate([data.coeff_cols, data.kappa_cols])].tolist()
            mv = np.concatenate([data.coeff_vals, data.kappa_vals]).tolist()
            for r, c, v in zip(mr, mc, mv, strict=True):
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

    def _start_from(self, memory: tuple, data: InstanceData) -> None:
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

    def _solve_loaded(
        self, d: dict, data: InstanceData, warm_start: LocalResult | None
    ) -> LocalResult:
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
        data: InstanceData,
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

    def _round(self, x_lp: np.ndarray, data: InstanceData) -> tuple[np.ndarray, np.ndarray]:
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

    def _failed(self, status: SolveStatus, data: InstanceData, model_status: str) -> LocalResult:
        stats = SolverStats(
            status, 0.0, 0, math.inf, math.inf, self.st.n_binaries, data.n_free, False, model_status
        )
        return LocalResult(status, stats)

    def _result_from_mip(
        self,
        data: InstanceData,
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
        data: InstanceData,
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

    def _set_warm_start(self, prev: LocalResult, d: dict, data: InstanceData) -> bool:
        """Offer the shifted previous plan as a MIP start (binaries only, HiGHS completes it).

        The inputs of the previous plan shifted by one step (the last repeated) are rolled out
        from the measured states; each free pair/obstacle binary takes the side with the largest
        margin on that rollout. HiGHS checks the start; the optimum never depends on it.
        """
        if not len(data.free_cols):
            # Nothing to choose: every binary is fixed by pruning. Measured on HiGHS 1.16: a
            # partial MIP start on such a model makes HiGHS complete it under the time limit of
            # the run time accumulated over all runs, so after ~time_limit of solver time every
            # warm-started solve "timed out" within 0.3 ms (289 of 300 solves).
            return False
        start = warm_start_binaries(self.st, self.params, prev, d, data)
        if start is None:
            return False
        ii, vv = start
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
