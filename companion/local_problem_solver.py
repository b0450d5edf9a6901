"""Solving P_i(t) (:mod:`companion.local_problem`, whose docstring states the method): the LP
dive (relaxation bound, rounding incumbent), the own disjunctive branch and bound, HiGHS MIP as
the fallback, the result read back, and the cache of one problem per structure.

:class:`LocalProblem` searches over the HiGHS models of its base class
:class:`companion.local_problem_highs.HighsModel` (the structure's model updated in place, the
reduced LP, basis memory, one run under HiGHS's two clocks).

Pure: the solver time limit is the only clock (inside HiGHS).
"""

from __future__ import annotations

import heapq
import logging
import math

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
from companion.local_problem_highs import HighsModel
from companion.local_problem_types import (
    LocalInput,
    LocalProblemParams,
    LocalResult,
    SolverStats,
    SolveStatus,
)

__all__ = ["LocalProblem", "LocalProblemCache"]

log = logging.getLogger("companion.local_problem")

_INT_TOL = 1e-6  # a binary this close to 0 or 1 counts as integral (as in the B&B)

_STATUS_NAMES = {
    highspy.HighsModelStatus.kOptimal: SolveStatus.OPTIMAL,
    highspy.HighsModelStatus.kInfeasible: SolveStatus.INFEASIBLE,
    highspy.HighsModelStatus.kUnboundedOrInfeasible: SolveStatus.INFEASIBLE,
}


class LocalProblem(HighsModel):
    """P_i(t) for one structure (N, n_neighbours, n_obstacles, n_axes) as one HiGHS model.

    The model is built once in ``__init__`` (``n_builds`` counts it); :meth:`solve` only changes
    column bounds, row bounds, binary costs and big-M coefficients.
    """

    n_builds_total = 0  # class-wide counter (tests: structures are not rebuilt)

    def __init__(self, params: LocalProblemParams, n_neighbours: int, n_obstacles: int):
        self.n_neighbours = int(n_neighbours)
        self.n_obstacles = int(n_obstacles)
        st = Structure(params, self.n_neighbours, self.n_obstacles)
        speed_boxes(params, False)  # Xi_v extents by LP once, here rather than in solve
        super().__init__(params, st)  # the HiGHS model(s)
        self.n_builds = 1
        self.n_solves = 0
        LocalProblem.n_builds_total += 1
        self.lp_dive = bool(params.lp_dive)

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
