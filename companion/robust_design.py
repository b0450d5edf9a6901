"""The robust off-line design of a scenario: what replaces Xi, Xi_v and the margins (issue 10).

:func:`design_robust` puts :mod:`companion.robust` and :mod:`companion.estimator` together for a
scenario's belief (``Scenario.belief``: the inner loop the controller assumes and the
disturbances it must withstand) and returns every number the on-line scheme uses:

* ``model``: the n-axis belief model (1) with the inner loop's states, in the LinearModel layout
  (positions, velocities, then each further state for every axis). P_i(t) plans with it.
* ``K_emergency`` (n, nx): the emergency LQR of that model (same weights as the paper's).
* ``xi_H``, ``xi_h``: (16c)(16d) over the augmented state: rows on (velocity, further states)
  such that the true state, anywhere in the tube around the nominal one and with the stop
  reference at the estimated position, lies in the robust Xi_R. For the double integrator
  without disturbances this is exactly the paper's Xi_v.
* tightened nominal boxes: speed ``v_nominal - e_v``; plan input ``min(a_nominal,
  a_er - du)`` (the ancillary correction uses the headroom between nominal and emergency
  acceleration, so the command stays within what the vehicle can do); zone half-width
  ``w + e_p`` and obstacle margin ``m + e_p`` for nominal positions (true positions are
  within ``e_p`` of them), with ``w`` from :func:`companion.sets.protection_zone` for the
  robust speed bound and a one-step worst case that includes the disturbance.

With an ideal belief and no disturbance (``active`` False) the scheme runs the paper's design
unchanged, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.optimize import linprog

from companion.config import STOP_LEAD_MAX_S, Scenario
from companion.emergency import lqr_gain
from companion.estimator import FilterDesign, design_filter
from companion.local_problem_types import LocalInput, LocalResult
from companion.model import LinearModel
from companion.robust import (
    AxisModel,
    Disturbances,
    InnerLoop,
    RobustXi,
    TubeDesign,
    axis_model,
    design_tube,
    robust_xi,
    validate_robust_xi,
)
from companion.sets import _LP, SetComputationError, SetsDesign, _prune, protection_zone

__all__ = ["RobustDesign", "design_robust", "design_robust_cached", "full_model"]


def _nav_per_period(bel, period_s: float) -> float:
    """RMS acceleration [m/s^2] that the estimate error of the stack adds over one period:
    the std of the change over ``period_s`` of a critically damped second-order Gauss-Markov
    velocity (autocorrelation rho(T) = (1 + T / tau) exp(-T / tau), change std
    ``std sqrt(2 (1 - rho(T)))``, :mod:`companion.plant`), divided by the period."""
    std, tau = bel.nav_velocity_error_m_s, bel.nav_velocity_error_tau_s
    if std <= 0 or tau <= 0:
        return 0.0
    x = period_s / tau
    return std * math.sqrt(2.0 * (1.0 - (1.0 + x) * math.exp(-x))) / period_s


@dataclass(frozen=True)
class RobustDesign:
    """Off-line robust design (module docstring). Shapes: ``K_emergency`` (n, nx),
    ``xi_H`` (r, nx - n), ``xi_h`` (r,)."""

    active: bool
    inner: InnerLoop
    dist: Disturbances
    kappa: float
    axis: AxisModel
    model: LinearModel
    K_emergency: np.ndarray
    tube: TubeDesign
    filt: FilterDesign
    xi: RobustXi
    xi_H_half: np.ndarray  # one row of each +/- pair: -1 <= H x <= 1 (ranged rows in P_i(t))
    v_nominal_m_s: float
    a_nominal_m_s2: float
    zone_half_width_m: float
    obstacle_margin_m: float
    v_max_true_m_s: float
    peer_extra_effect_m: float = 0.0
    # the stop reference's lead [s]: r_e = p_hat + lead v_hat (choose_stop_lead); P_i(t) plans
    # in coordinates whose position is that stop point (stop_map)
    stop_lead_s: float = 0.0

    @property
    def n_axes(self) -> int:
        return self.model.n_axes

    def _shear(self, lead: float) -> np.ndarray:
        """(nx, nx): identity with ``lead`` from each velocity into its position."""
        nx, n = self.model.n_states, self.n_axes
        M = np.eye(nx)
        M[np.arange(n), n + np.arange(n)] = lead
        M.setflags(write=False)
        return M

    @cached_property
    def stop_map(self) -> np.ndarray:
        """M (nx, nx): belief state -> P_i(t)'s coordinates, each position replaced by the
        stop point ``p + lead v`` (velocities and further states unchanged). Built once: the
        control step maps every input and plan through it."""
        return self._shear(self.stop_lead_s)

    @cached_property
    def stop_map_inv(self) -> np.ndarray:
        """M^-1 (nx, nx): ``p = s - lead v``."""
        return self._shear(-self.stop_lead_s)

    @property
    def plan_model(self) -> LinearModel:
        """The belief model in stop-point coordinates, ``(M A M^-1, M B)``."""
        if self.stop_lead_s == 0.0:
            return self.model
        M, Mi = self.stop_map, self.stop_map_inv
        m = self.model
        return LinearModel(M @ m.A @ Mi, M @ m.B, m.period_s, m.n_axes, name=m.name + "_stop")

    def plan_input(self, inp: LocalInput) -> LocalInput:
        """``inp`` (belief coordinates) in P_i(t)'s stop-point coordinates: states through
        ``M``, the spread of a late neighbour's box through ``|M|``, and each reference point
        moved by the lead times the reference's own velocity (so that a formation flying at
        the reference speed keeps its slots). Emergency references already are stop points."""
        if self.stop_lead_s == 0.0:
            return inp
        M = self.stop_map
        ref = np.asarray(inp.reference_m, dtype=float)
        if len(ref) > 1:
            vel = np.diff(ref, axis=0) / self.model.period_s
            vel = np.vstack([vel, vel[-1:]])
        else:
            vel = np.asarray(inp.reference_velocity_m_s, dtype=float)[None, :]
        sp = inp.neighbour_x0_spread
        return replace(
            inp,
            x_self=M @ inp.x_self,
            x_neighbours=inp.x_neighbours @ M.T,
            neighbour_x0_spread=None if sp is None else sp @ np.abs(M).T,
            reference_m=ref + self.stop_lead_s * vel,
        )

    def physical_result(self, res: LocalResult) -> LocalResult:
        """A plan of P_i(t) back in belief coordinates (positions, not stop points)."""
        if self.stop_lead_s == 0.0 or res.states_self is None:
            return res
        Mi = self.stop_map_inv
        nb = res.states_neighbours
        return replace(
            res,
            states_self=res.states_self @ Mi.T,
            states_neighbours=None if nb is None else nb @ Mi.T,
        )

    @property
    def K_plan(self) -> np.ndarray:
        """The emergency gain on stop-point coordinates, ``K M^-1`` (n, nx)."""
        if self.stop_lead_s == 0.0:
            return self.K_emergency
        return self.K_emergency @ self.stop_map_inv

    @property
    def xi_H(self) -> np.ndarray:
        """(16c)(16d) as one-sided rows ``xi_H x <= xi_h`` (both halves of each pair)."""
        return np.vstack([self.xi_H_half, -self.xi_H_half])

    @property
    def xi_h(self) -> np.ndarray:
        return np.ones(2 * self.xi_H_half.shape[0])

    def nominal_speed_at_rest_m_s(self, axis: int = 0) -> float:
        """The largest nominal speed along ``axis`` the (16c) rows allow with every further
        state at 0 (a vehicle cruising without acceleration)."""
        hv = np.abs(self.xi_H_half[:, axis])
        return float(np.min(1.0 / hv[hv > 0]))

    def peer_states(
        self,
        x: np.ndarray,
        age_s: np.ndarray,
        emergency: np.ndarray,
        r_e: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Neighbours' states now, from what the link delivered, and how well they are known.

        A peer broadcasts its nominal state (in emergency: its predicted estimate). One that
        arrives ``m = round(age / Ts)`` periods late (a peer delay, lost messages) was
        dead-reckoned by constant velocity over its age by whoever received it. Since then:

        * a nominal peer has flown ``m`` inputs of its own plan, each within the plan's input
          box ``a_nominal``: its nominal state now is exactly in
          ``A^m x_sent + sum_j A^j B [-a_nom, a_nom]``. The centre is the free response of the
          belief model (which also carries the lag and buffered commands forward), the box
          half-width ``sum_{j<m} |A^j B| a_nom`` per state; P_i(t) takes the neighbour's x_0
          within it (:class:`companion.local_problem_types.LocalInput`).
        * a peer in emergency flies ``u = -K (x - r_e)`` with the broadcast ``r_e``: it is
          rolled out with that law, exactly, and stays a point.

        Shapes: ``x`` (k, nx) as received and dead-reckoned, ``age_s`` (k,), ``emergency``
        (k,) bool, ``r_e`` (k, nx). Returns (states (k, nx), spread (k, nx)); a peer of age 0
        (less than half a period) is returned as it is with spread 0.
        """
        x = np.array(x, dtype=float)
        k, nx = x.shape
        spread = np.zeros((k, nx))
        n = self.n_axes
        ts = self.model.period_s
        A, B = self.model.A, self.model.B
        for a in range(k):
            m = int(round(float(age_s[a]) / ts))
            if m <= 0:
                continue
            xs = x[a].copy()
            xs[:n] -= xs[n : 2 * n] * float(age_s[a])  # undo the constant-velocity guess
            if emergency[a]:
                for _ in range(m):
                    xs = A @ xs - B @ (self.K_emergency @ (xs - r_e[a]))
                x[a] = xs
                continue
            w = np.zeros(nx)
            Aj = np.eye(nx)
            for _ in range(m):
                w += np.abs(Aj @ B).sum(axis=1) * self.a_nominal_m_s2
                xs = A @ xs
                Aj = A @ Aj
            x[a] = xs
            spread[a] = w
        return x, spread

    @property
    def filter_gain(self) -> np.ndarray | None:
        return None if self.filt.passthrough else self.filt.L

    def validate(self, scenario: Scenario, n_samples: int = 1000, seed: int = 0):
        """Worst-case and random disturbance runs of the emergency stop from Xi_R."""
        lim = scenario.limits
        return validate_robust_xi(
            self.xi,
            self.axis,
            v_er=lim.v_emergency_m_s,
            a_er=lim.a_emergency_m_s2,
            r_er=lim.emergency_box_m,
            dist=self.dist,
            filter_gain=self.filter_gain,
            n_samples=n_samples,
            seed=seed,
        )

    def report(self) -> dict:
        """Figures for ``formation sets`` and the docs (SI)."""
        return {
            "active": self.active,
            "belief": {
                "delay_s": self.inner.delay_s,
                "tau_s": self.inner.tau_s,
                "drag_per_s": self.inner.drag_per_s,
                "states_per_axis": self.axis.dim,
            },
            "disturbances": dict(self.dist.__dict__),
            "kappa_sigma": self.kappa,
            "tube": {
                "position_m": self.tube.e_pos_m,
                "velocity_m_s": self.tube.e_vel_m_s,
                "command_m_s2": self.tube.du_m_s2,
            },
            "estimation_sigma": [float(x) for x in self.filt.error_sigma],
            "xi_rows_per_axis": int(self.xi.G.shape[0]),
            "v_max_true_m_s": self.v_max_true_m_s,
            "nominal": {
                "v_m_s": self.v_nominal_m_s,
                "a_m_s2": self.a_nominal_m_s2,
                "zone_half_width_m": self.zone_half_width_m,
                "obstacle_margin_m": self.obstacle_margin_m,
            },
            "peer_extra_effect_m": self.peer_extra_effect_m,
            "stop_lead_s": self.stop_lead_s,
        }


def full_model(ax: AxisModel, n_axes: int) -> LinearModel:
    """The per-axis belief model on ``n_axes`` identical axes, LinearModel layout."""
    eye = np.eye(n_axes)
    A = np.kron(ax.A, eye)
    B = np.kron(ax.B[:, None], eye)
    name = "double_integrator" if ax.dim == 2 else f"belief_{ax.dim}x{n_axes}"
    return LinearModel(A, B, ax.period_s, n_axes, name=name)


def _expand_rows(Gax: np.ndarray, n: int, D: int) -> np.ndarray:
    """Per-axis rows on (v, extras) (r, D - 1) to rows on the n-axis non-position states
    (r n, (D - 1) n) in LinearModel layout."""
    r = Gax.shape[0]
    H = np.zeros((r * n, (D - 1) * n))
    for a in range(n):
        for s in range(D - 1):
            H[a * r : (a + 1) * r, s * n + a] = Gax[:, s]
    return H


LEAD_GRID_S = 0.05  # the stop lead's resolution
# how much slower than the undisturbed design's a robust team may catch up with its formation
# (issue 10: formation within 1.3 x the ideal plant's time)
CATCH_UP_RATIO = 1.3


def choose_stop_lead(s: Scenario, design: SetsDesign, rows_for, zone_for) -> float:
    """The stop reference's lead [s] (docs/ROBUST.md, "A stop point ahead").

    A lead buys nominal speed with room: the stop may end up to ``lead v`` farther along, so
    zones grow and a vehicle needs more room before obstacles. So the lead is the smallest (on
    a 0.05 s grid) whose nominal speed at rest lets the team catch up with its formation at
    least ``1 / CATCH_UP_RATIO`` as fast as the paper's undisturbed design does, ``v_f + (v_paper
    - v_f) / 1.3`` with ``v_f`` the formation's speed on its fastest axis, among the leads whose
    zones fit the formation (twice the half-width within the closest two slots' separation,
    so the formation stays reachable); when none reaches it, the fitting lead with the largest
    speed at rest. 0 when the design already allows that speed. ``rows_for(lead)`` gives the
    per-axis (16c) rows (or None), ``zone_for(rows, lead)`` the (true speed, zone half-width)."""
    n = s.model.dimensions
    H, h = np.asarray(design.xi_v.H), np.asarray(design.xi_v.h)
    pos = H[:, 0] > 1e-12
    v_paper = float(np.min(h[pos] / H[pos, 0])) if pos.any() else math.inf
    v_f = float(np.max(np.abs(s.formation.reference_velocity_m_s[:n])))
    target = v_f + (v_paper - v_f) / CATCH_UP_RATIO if v_paper > v_f else v_paper
    slots = np.asarray(s.formation.slots_m, dtype=float)[:, :n]
    cap = math.inf
    if len(slots) > 1:
        d = np.max(np.abs(slots[:, None, :] - slots[None, :, :]), axis=2)
        cap = 0.5 * float(np.min(d[np.triu_indices(len(slots), 1)]))
    best, best_v = 0.0, -math.inf
    for k in range(int(round(STOP_LEAD_MAX_S / LEAD_GRID_S)) + 1):
        lead = round(k * LEAD_GRID_S, 10)
        Gn = rows_for(lead)
        if Gn is None:
            continue
        gv = np.abs(Gn[:, 0])
        v_rest = float(np.min(1.0 / gv[gv > 0])) if np.any(gv > 0) else math.inf
        if zone_for(Gn, lead)[1] > cap:
            break  # zones only grow with the lead
        if v_rest >= target:
            return lead
        if v_rest > best_v + 1e-9:
            best, best_v = lead, v_rest
    return best


def design_robust(scenario: Scenario, design: SetsDesign) -> RobustDesign:
    """Robust design of ``scenario`` (its ``belief``) on top of the paper's ``design``.

    Raises
    ------
    companion.sets.SetComputationError
        When no robust Xi exists for the stated disturbances (the message says which bound),
        or the tightened constraints leave no nominal speed.
    """
    s = scenario
    bel = s.belief
    inner = InnerLoop(bel.delay_s, bel.tau_s, bel.drag_per_s)
    dist = Disturbances(
        gust_std_m_s2=bel.wind_gust_m_s2,
        gust_tau_s=bel.wind_tau_s,
        position_std_m=bel.position_noise_m,
        velocity_std_m_s=bel.velocity_noise_m_s,
        # what the stack's estimate error moves the velocity in one period (companion.plant,
        # "navigation error"), white per period, independent of the dynamics' model error
        model_error_m_s2=math.hypot(bel.model_error_m_s2, _nav_per_period(bel, s.model.period_s)),
    )
    kappa = bel.kappa_sigma
    n = s.model.dimensions
    lim = s.limits
    ax = axis_model(s.model.period_s, inner)
    filt = design_filter(
        ax,
        dist.position_std_m,
        dist.velocity_std_m_s,
        dist.gust_std_m_s2,
        dist.model_error_m_s2 / kappa,  # the bound as kappa sigma of process noise
    )
    gain = None if filt.passthrough else filt.L
    model = full_model(ax, n)
    K_ax = lqr_gain(LinearModel(ax.A, ax.B[:, None], ax.period_s, 1), s.emergency).ravel()
    K_full = np.kron(K_ax[None, :], np.eye(n))
    tube = design_tube(
        ax,
        dist,
        v_max_m_s=lim.v_nominal_m_s,
        a_nominal_m_s2=lim.a_nominal_m_s2,
        filter_gain=gain,
        kappa=kappa,
    )
    a_plan = min(lim.a_nominal_m_s2, lim.a_emergency_m_s2 - tube.du_m_s2)
    if a_plan <= 0:
        raise SetComputationError(
            f"the ancillary correction needs {tube.du_m_s2:.3f} m/s^2, more than the emergency "
            f"limit {lim.a_emergency_m_s2:.3f} m/s^2 allows: the disturbances are too large"
        )
    ext = np.full(len(ax.extra), a_plan + tube.du_m_s2)
    xi = robust_xi(
        ax,
        K_ax,
        v_er=lim.v_emergency_m_s,
        a_er=lim.a_emergency_m_s2,
        r_er=lim.emergency_box_m,
        dist=dist,
        filter_gain=gain,
        extra_bounds=ext,
        kappa=kappa,
    )
    active = not (inner.ideal and dist.zero)
    D = ax.dim
    e_rest = np.concatenate([[tube.e_vel_m_s], tube.e_extra])
    bounds = [(None, None)] + [(-b, b) for b in ext]
    v_nom = lim.v_nominal_m_s - tube.e_vel_m_s
    if v_nom <= 0:
        raise SetComputationError("the tube leaves no nominal speed inside the speed box (2)")
    # a neighbour's worst step also includes the disturbance's acceleration
    extra_step = 0.5 * (dist.model_error_m_s2 + kappa * dist.gust_std_m_s2) * s.model.period_s**2
    # the largest change of a true speed in one period, over Ts: what moves a stop point
    dv_step = (lim.a_emergency_m_s2 + dist.model_error_m_s2 + kappa * dist.gust_std_m_s2) * (
        s.model.period_s
    )

    def rows_for(lead: float) -> np.ndarray | None:
        """(16c)(16d) per axis on the nominal (v, extras), normalized to 1, for a stop
        reference ``lead`` s ahead of the estimate: the true error at the stop's start is
        ``e = [-lead v - (eps_p + lead eps_v), v, x]``, so every row reads
        ``|(g_v - lead g_p)(v + e_v) + g_x (x + e_x)| + |g_p| off <= 1``."""
        G = xi.G.copy()
        G[:, ax.V] = xi.G[:, ax.V] - lead * xi.G[:, ax.P]
        c = xi.estimate_cov_pv
        off = xi.position_offset_m
        if lead > 0 and c is not None:
            off = kappa * math.sqrt(max(c[0, 0] + 2 * lead * c[0, 1] + lead**2 * c[1, 1], 0.0))
        rhs = 1.0 - np.abs(G[:, ax.P]) * off - np.abs(G[:, 1:]) @ e_rest
        if np.any(rhs <= 0):
            return None
        Gn = G[:, 1:] / rhs[:, None]
        return Gn[np.linalg.norm(Gn, axis=1) > 1e-14]

    def zone_for(Gn: np.ndarray, lead: float) -> tuple[float, float]:
        """(largest true speed, zone half-width of the nominal stop point) for rows ``Gn``."""
        H_ax = np.vstack([Gn, -Gn])
        res = linprog(
            np.r_[-1.0, np.zeros(D - 2)],
            A_ub=H_ax,
            b_ub=np.ones(len(H_ax)),
            bounds=bounds,
            method="highs",
        )
        v_rows = float(-res.fun) if res.status == 0 else lim.v_nominal_m_s
        v_true = min(v_nom, v_rows) + tube.e_vel_m_s
        zone = protection_zone(v_true, s.model.period_s, lim, s.protection)
        # the zone is centred on the stop point p + lead v, which a period moves by the step of
        # p plus lead times the step of v; true stop points are within e_p + lead e_v of it
        hw = zone.half_width_m + extra_step + lead * dv_step
        return v_true, hw + tube.e_pos_m + lead * tube.e_vel_m_s

    lead = choose_stop_lead(s, design, rows_for, zone_for) if active else 0.0
    if bel.stop_lead_s is not None:
        lead = float(bel.stop_lead_s)
    Gn = rows_for(lead)
    if Gn is None:
        raise SetComputationError("the tube leaves no nominal speed inside the robust Xi")
    # rows implied by the others in the (v, further states) section: each would be one LP row
    # per vehicle and step of P_i(t)
    Gn = _prune(Gn, _LP())
    v_true, hw_total = zone_for(Gn, lead)
    margin = lim.emergency_box_m + 0.5 * s.protection.collision_distance_m
    # a peer's further states (achieved acceleration, commands in force) are not broadcast and
    # are predicted as 0: over the horizon that moves its predicted stop point by at most this
    peer_effect = 0.0
    if len(ax.extra):
        Ak = np.eye(D)
        for _k in range(s.rhc.horizon + 1):
            row = Ak[ax.P, list(ax.extra)] + lead * Ak[ax.V, list(ax.extra)]
            peer_effect = max(peer_effect, float(np.abs(row) @ ext))
            Ak = ax.A @ Ak
    H_half = _expand_rows(Gn, n, D)
    for arr in (H_half, K_full):
        arr.setflags(write=False)
    return RobustDesign(
        active=active,
        inner=inner,
        dist=dist,
        kappa=kappa,
        axis=ax,
        model=model,
        K_emergency=K_full,
        tube=tube,
        filt=filt,
        xi=xi,
        xi_H_half=H_half,
        v_nominal_m_s=v_nom,
        a_nominal_m_s2=a_plan,
        zone_half_width_m=hw_total,
        obstacle_margin_m=margin + tube.e_pos_m + lead * tube.e_vel_m_s,
        v_max_true_m_s=v_true,
        peer_extra_effect_m=peer_effect,
        stop_lead_s=lead,
    )


_CACHE: dict[tuple, RobustDesign] = {}


def design_robust_cached(scenario: Scenario, design: SetsDesign) -> RobustDesign:
    """:func:`design_robust`, cached in-process on everything it depends on."""
    s = scenario
    key = (
        s.model.period_s,
        s.model.dimensions,
        s.limits,
        s.protection,
        s.emergency,
        s.belief,
        s.rhc.horizon,  # the peers' further-state effect is over the horizon
        design.controller.K.tobytes(),
    )
    hit = _CACHE.get(key)
    if hit is None:
        hit = _CACHE[key] = design_robust(s, design)
    return hit
