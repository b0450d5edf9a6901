"""P_i(t) as HiGHS holds it (:class:`HighsModel`): the structure's model, updated in place, and
the reduced LP of an instance with free binaries (:mod:`companion.local_problem` states the
method).

One HiGHS object holds the structure's whole model (:class:`companion.local_problem_formulation
.Structure`), whose column bounds, row bounds, costs and big-M coefficients change per instance;
a second one holds the reduced LP (our own exact presolve: fixed columns substituted, dead rows
checked and dropped), updated in place when its columns and rows repeat, else rebuilt and
started from the previous basis mapped onto it. Also here: switching integrality between the
LP runs and the MIP, and one HiGHS run under its two clocks (:meth:`HighsModel._run`). The
search over these models (LP dive, branch and bound, HiGHS MIP) is
:class:`companion.local_problem_solver.LocalProblem`, a subclass.

Pure: the solver time limit is the only clock (inside HiGHS).
"""

from __future__ import annotations

import math
import os
import sys

import highspy
import numpy as np

from companion.local_problem_formulation import InstanceData, Structure
from companion.local_problem_types import LocalProblemParams

__all__ = ["HighsModel"]

_INF = highspy.kHighsInf
_BASIS_KINDS = (
    highspy.HighsBasisStatus.kLower,
    highspy.HighsBasisStatus.kBasic,
    highspy.HighsBasisStatus.kUpper,
    highspy.HighsBasisStatus.kZero,
)
_BASIS_KIND_BY_INT = {int(k): k for k in highspy.HighsBasisStatus.__members__.values()}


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


class HighsModel:
    """The HiGHS objects of one structure and the maps between their columns and the structure's.

    ``h`` is the active HiGHS object: the structure's full model (pure LPs, hot-started from the
    previous step) or, with ``params.reduced_lp``, the reduced model of an instance with free
    binaries (:meth:`_use` switches). Column vectors outside this class are always over the full
    structure; :meth:`_cols` and :meth:`_x` map them onto the active model.
    """

    def __init__(self, params: LocalProblemParams, st: Structure):
        self.params = params
        self.st = st
        self.h = _new_highs()
        self._set_options()
        self._pass_model()
        self._last_cost = self.st.cost.copy()
        self._last_integ = self.st.integrality.copy()
        self._mip_integrality = self._last_integ
        self._continuous = np.zeros_like(self._last_integ)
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

    # -------------------------------------------------------------------------- loading an instance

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

    # ----------------------------------------------------------------------------------------- runs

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

    def _full_solution(self, x: np.ndarray) -> highspy.HighsSolution:
        sol = highspy.HighsSolution()
        sol.col_value = x[self._kc].tolist()
        sol.value_valid = True
        return sol
