"""Why do the emergencies of a Monte-Carlo campaign happen? (issue 10, target 1)

``python -m tools.emergency_causes --campaign configs/campaigns/default.toml --runs N [--seed S]
[--jobs J] [--json OUT]``

Flies runs of a campaign in-process (:func:`companion.team.run_team` on
:meth:`tools.campaign_spec.CampaignSpec.scenario`, the same scenarios as ``formation
montecarlo``) with a diagnostic :class:`~companion.scheme.VehicleScheme` that, at every step
where a vehicle *enters* an emergency, solves the same P_i(t) again with one ingredient changed
and names the first change that makes it feasible:

- ``timeout``: feasible with the solver time limit lifted;
- ``peer_link``: feasible when every neighbour's state is the one it broadcast this period
  (no delay, nothing lost, no dead-reckoning);
- ``neighbour``: feasible without one neighbour (named: in emergency, new this step, in a
  recovery directive), but not with a fresh link;
- ``obstacle``: feasible without the obstacles (own constraints with the neighbours kept);
- ``own``: still infeasible alone (own state outside (16c) at k = 0, a start outside Xi);
- ``bad_state``: own state not finite.

The figures are diagnostics, not a benchmark: the classification is the first of these that
helps, in this order.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

import companion.team as team_mod
from companion.local_problem import LocalProblemCache
from companion.scheme import Mode, StepReason, VehicleScheme

_BROADCAST: dict[tuple[int, int], np.ndarray] = {}  # (step, id) -> state broadcast for step
_EVENTS: list[dict] = []
_SCHEMES: list = []


def _subset(inp, keep: list[int]):
    """``inp`` with only the neighbours ``keep`` (indices)."""
    sp = inp.neighbour_x0_spread
    return replace(
        inp,
        x_neighbours=inp.x_neighbours[keep],
        neighbour_emergency=inp.neighbour_emergency[keep],
        neighbour_r_e=inp.neighbour_r_e[keep],
        neighbour_ids=tuple(inp.neighbour_ids[b] for b in keep),
        slot_neighbours_m=inp.slot_neighbours_m[keep],
        neighbour_x0_spread=None if sp is None else sp[keep],
    )


class DiagScheme(VehicleScheme):
    """VehicleScheme that classifies each emergency entry (module docstring)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        _SCHEMES.append(self)
        self._last_inp = None
        self._slow_cache: LocalProblemCache | None = None
        self._last_exit_t: float | None = None

    def local_input(self, t_s, x, peers, **kw):
        out = super().local_input(t_s, x, peers, **kw)
        self._last_inp = (out[0], out[1], kw)
        return out

    def _solve(self, inp, lift: bool = True) -> bool:
        if self._slow_cache is None:
            self._slow_cache = LocalProblemCache(replace(self.params, time_limit_s=30.0))
        return self._slow_cache.solve(inp).feasible

    def step(self, t_s, x, peers):
        before = self.mode
        self._last_inp = None
        resets0 = self.tube_resets
        res = super().step(t_s, x, peers)
        reset_now = self.tube_resets > resets0
        ts = self.design.model.period_s
        k = int(round(t_s / ts))
        if self.estimator is None:
            # the paper's design broadcasts the state it steps from (the truth on an ideal plant)
            _BROADCAST[(k, self.id)] = np.array(x, float)
        elif res.next_state is not None:
            _BROADCAST[(k + 1, self.id)] = np.array(res.next_state, float)
        if before is Mode.EMERGENCY and res.mode is Mode.NOMINAL:
            self._last_exit_t = t_s
        if not (before is Mode.NOMINAL and res.mode is Mode.EMERGENCY):
            return res
        if res.reason is StepReason.RECOVERY_HOLD:
            return res
        ev = {
            "t_s": round(t_s, 2),
            "id": self.id,
            "reason": res.reason.value,
            "since_exit_s": None
            if self._last_exit_t is None
            else round(t_s - self._last_exit_t, 2),
            "recovery": res.recovery,
            "tube_reset_now": reset_now,
        }
        ev.update(self._classify(k, peers, res))
        _EVENTS.append(ev)
        return res

    def _classify(self, k, peers, res) -> dict:
        if res.reason is StepReason.BAD_STATE or self._last_inp is None:
            return {"cause": "bad_state"}
        inp, nbrs, _kw = self._last_inp
        info: dict = {
            "n_neighbours": len(nbrs),
            "nbr_emergency": [int(p.id) for p in nbrs if p.emergency],
            "nbr_age_s": [round(float(p.age_s), 2) for p in nbrs],
            "new_nbrs": [int(i) for i in inp.neighbour_ids if i not in self._prev_nbrs_before],
            "n_obstacles": int(len(inp.obstacles)),
        }
        n = self.n_axes
        # own (16c) at k = 0
        H, h = self.params.xi_v_H, self.params.xi_v_h
        v_rest = inp.x_self[n:]
        if H.size:
            info["own_xi_ratio"] = round(float(np.max(np.abs(H @ v_rest) / h)), 4)
        if inp.x_neighbours.size and H.size:
            info["nbr_xi_ratio"] = [
                round(float(np.max(np.abs(H @ xj[n:]) / h)), 4) for xj in inp.x_neighbours
            ]
        hw = self.params.zone_half_width_m
        if len(nbrs):
            d0 = np.max(np.abs(inp.x_neighbours[:, :n] - inp.x_self[:n]), axis=1)
            info["nbr_dist0_over_2hw"] = [round(float(d / (2 * hw)), 3) for d in d0]
        if res.reason is StepReason.TIMEOUT and self._solve(inp):
            return {**info, "cause": "timeout"}
        if not self._solve(inp):
            info["infeasible_lifted"] = True
        else:
            return {**info, "cause": "timeout_or_solver"}
        # fresh link: each neighbour's broadcast for this step
        xn = inp.x_neighbours.copy()
        changed = False
        for a, p in enumerate(nbrs):
            fresh = _BROADCAST.get((k, p.id))
            if fresh is not None:
                if self.estimator is not None and len(fresh) == xn.shape[1]:
                    fresh = self.robust.stop_map @ fresh  # P_i(t)'s stop-point coordinates
                m = min(len(fresh), xn.shape[1])
                if not np.allclose(xn[a, :m], fresh[:m]):
                    xn[a, :m] = fresh[:m]
                    changed = True
        if changed and self._solve(replace(inp, x_neighbours=xn)):
            return {**info, "cause": "peer_link"}
        # one neighbour out at a time
        for a, p in enumerate(nbrs):
            sub = _subset(inp, [b for b in range(len(nbrs)) if b != a])
            if self._solve(sub):
                tag = "nominal"
                if p.emergency:
                    tag = "in_emergency"
                return {**info, "cause": "neighbour", "culprit": int(p.id), "culprit_kind": tag}
        alone = _subset(inp, [])
        if len(nbrs) and self._solve(alone):
            return {**info, "cause": "neighbours_jointly"}
        if len(inp.obstacles) and self._solve(replace(alone, obstacles=inp.obstacles[:0])):
            return {**info, "cause": "obstacle"}
        return {**info, "cause": "own"}

    @property
    def _prev_nbrs_before(self):
        return getattr(self, "_pn_before", ())

    def _solved(self, *a, **kw):
        return super()._solved(*a, **kw)


class _Tracker(DiagScheme):
    """Keeps the neighbour set of the previous step for ``new_nbrs``."""

    def step(self, t_s, x, peers):
        self._pn_before = self._prev_neighbours
        return super().step(t_s, x, peers)


def fly(args) -> dict:
    campaign, seed, k, duration, undisturbed = args
    from tools.campaign_spec import load_campaign

    spec = load_campaign(campaign, seed=seed)
    s = spec.scenario("", k)
    if undisturbed:
        s = undisturbed_scenario(s)
    _EVENTS.clear()
    _BROADCAST.clear()
    _SCHEMES.clear()
    team_mod.VehicleScheme = _Tracker
    rec = {"run": k, "seed": seed}
    rec["dist"] = {
        "tau_s": s.plant.tau_s,
        "gust": s.plant.wind_gust_m_s2,
        "pos_noise": s.plant.position_noise_m,
        "vel_noise": s.plant.velocity_noise_m_s,
        "delay": s.sim.peer_delay_steps,
        "loss": s.sim.peer_loss,
        "n_obstacles": len(s.obstacles),
    }
    t0 = time.perf_counter()
    try:
        run = team_mod.run_team(s, duration_s=duration if duration else spec.duration_s)
    except Exception as e:  # noqa: BLE001
        rec["error"] = f"{type(e).__name__}: {e}"
        return rec
    summ = team_mod.summarize(run)
    rec.update(
        events=list(_EVENTS),
        emergency_events=summ["emergency_events"],
        ttf=summ["time_to_formation_s"],
        collisions=summ["collisions"],
        min_sep=summ["min_separation_m"],
        tube_resets=sum(sc.tube_resets for sc in _SCHEMES),
        vehicle_minutes=summ["vehicles"] * summ["duration_s"] / 60.0,
        wall_s=time.perf_counter() - t0,
    )
    return rec


def undisturbed_scenario(s):
    """The same run with every disturbance off (geometry only)."""
    from companion.config import parse_scenario

    raw = {**s.raw}
    raw["model"] = {**raw.get("model", {}), "inner_loop_tau_s": 0.0}
    sim = {**raw.get("sim", {})}
    sim.update(wind_gust=0.0, position_noise=0.0, velocity_noise=0.0, peer_delay_steps=0)
    sim["peer_loss"] = 0.0
    raw["sim"] = sim
    return replace(parse_scenario(raw, s.source), name=s.name)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", default="configs/campaigns/default.toml")
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--undisturbed", action="store_true")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from tools.campaign_spec import load_campaign

    seed = a.seed if a.seed is not None else load_campaign(a.campaign).seed
    jobs = [
        (a.campaign, seed, k, a.duration, a.undisturbed) for k in range(a.first, a.first + a.runs)
    ]
    with ProcessPoolExecutor(a.jobs) as ex:
        recs = list(ex.map(fly, jobs))
    ok = [r for r in recs if "error" not in r]
    causes = Counter()
    for r in ok:
        for e in r["events"]:
            c = e["cause"]
            if c == "neighbour":
                c += "/" + e["culprit_kind"]
            causes[c] += 1
    vm = sum(r["vehicle_minutes"] for r in ok)
    ev = sum(r["emergency_events"] for r in ok)
    print(
        f"{len(ok)} runs flown ({len(recs) - len(ok)} refused/failed), {ev} emergency events, "
        f"{ev / vm if vm else 0:.2f} per vehicle-minute, completion "
        f"{sum(r['ttf'] is not None for r in ok) / max(len(ok), 1):.0%}, "
        f"collisions {sum(r['collisions'] for r in ok)}"
    )
    for c, m in causes.most_common():
        print(f"  {c:28s} {m}")
    resets = sum(r["tube_resets"] for r in ok)
    at_reset = sum(e.get("tube_reset_now", False) for r in ok for e in r["events"])
    print(f"tube re-anchors {resets}; emergencies at a re-anchor step {at_reset}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(recs, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
