"""Two mechanisms of the robust scheme found by classifying the default Monte-Carlo campaign's
emergencies (tools/emergency_causes.py, docs/ROBUST.md "What made the remaining emergencies"):

* the tube re-anchor keeps the nominal state an admissible start of P_i(t) (inside the robust
  (16c) rows), instead of the nearest point of the estimate's band, which lies outside them
  whenever the plan rode the boundary;
* a peer state that arrives periods late is propagated with the belief model and known within
  the reach of the peer's input box: the neighbour's x_0 is a decision of P_i(t) in that box.

Each test fails without its mechanism.
"""

import numpy as np

from companion.local_problem import LocalInput, LocalProblemCache
from companion.robust import reanchor_nominal
from companion.robust_design import design_robust
from companion.scheme import VehicleScheme, local_params
from companion.sets import design_sets
from tests.scenarios import base_dict, parse_scenario


def _scenario(obstacles=()):
    d = base_dict()
    d["name"] = "robust_link"
    d["model"]["inner_loop_tau_s"] = 0.1
    d["sim"].update(position_noise=0.03, velocity_noise=0.01)
    d["formation"] = {
        "reference_start": [0.0, 0.0],
        "reference_velocity": [0.0, 0.0],
        "slots": [[0.0, 0.0], [0.0, 8.0]],
    }
    d["vehicles"] = [
        {"id": 1, "position": [0.0, 0.0], "velocity": [0.0, 0.0]},
        {"id": 2, "position": [0.0, 8.0], "velocity": [0.0, 0.0]},
    ]
    d["obstacles"] = [{"min": list(lo), "max": list(hi)} for lo, hi in obstacles]
    d["rhc"]["time_limit_s"] = 10.0
    return parse_scenario(d, "<robust_link>")


def _input(scheme, x_self, x_nb, spread=None, obstacles=None):
    n = scheme.n_axes
    nx = scheme.params.n_states
    k = len(x_nb)
    return LocalInput(
        x_self=x_self,
        x_neighbours=np.array(x_nb, dtype=float).reshape(k, nx),
        neighbour_emergency=np.zeros(k, dtype=bool),
        neighbour_r_e=np.zeros((k, nx)),
        self_id=1,
        neighbour_ids=tuple(range(2, 2 + k)),
        slot_self_m=np.zeros(n),
        slot_neighbours_m=np.array([[0.0, 8.0]] * k).reshape(k, n),
        reference_m=np.zeros((scheme.params.horizon + 1, n)),
        reference_velocity_m_s=np.zeros(n),
        obstacles=np.zeros((0, 2, n)) if obstacles is None else obstacles,
        neighbour_x0_spread=spread,
    )


def test_a_tube_re_anchor_stays_inside_the_robust_rows_and_keeps_p_i_feasible():
    s = _scenario()
    sc = VehicleScheme(s, 0)
    rb = sc.robust
    assert rb.active and rb.axis.dim == 3  # p, v, achieved acceleration per axis
    n, nx = sc.n_axes, rb.model.n_states
    # a nominal state that rides the (16c) boundary: cruising north at the largest speed
    z = np.zeros(nx)
    z[n] = rb.nominal_speed_at_rest_m_s(0) * (1 - 1e-9)
    H = sc.params.xi_v_H
    assert np.max(np.abs(H @ z[n:])) <= 1.0
    # the estimate left the tube: the vehicle accelerates north more than the band allows
    tb = rb.tube
    band = np.repeat(
        np.concatenate([[tb.e_pos_m, tb.e_vel_m_s], tb.e_extra])
        + rb.kappa * rb.filt.error_sigma
        + 1e-6,
        n,
    )
    xh = z.copy()
    xh[2 * n] += 1.5 * band[2 * n]
    clipped = xh + np.clip(z - xh, -band, band)  # the former re-anchor
    assert np.max(np.abs(H @ clipped[n:])) > 1.0 + 1e-6  # outside (16c): P_i(t) infeasible
    cache = LocalProblemCache(sc.params)
    assert not cache.solve(_input(sc, clipped, [])).feasible
    z_new, ok = reanchor_nominal(z, xh, band, H, n)
    assert ok
    assert np.all(np.abs(z_new - xh) <= band + 1e-9)  # still a tube around the estimate
    assert np.max(np.abs(H @ z_new[n:])) <= 1.0
    assert cache.solve(_input(sc, z_new, [])).feasible
    # the scheme uses it (its filter converged: the band is the steady-state one)
    for _k in range(300):
        sc.estimator.update(np.zeros(2 * n))
        sc.estimator.predict(np.zeros(n))
    assert np.max(np.abs(H @ sc._into_tube(z, xh)[n:])) <= 1.0
    assert sc.tube_resets == 1


def test_peer_states_box_holds_every_admissible_flight_and_rolls_out_an_emergency():
    s = _scenario()
    sc = VehicleScheme(s, 0)
    rb = sc.robust
    n, nx = sc.n_axes, rb.model.n_states
    A, B = rb.model.A, rb.model.B
    rng = np.random.default_rng(4)
    ts = rb.model.period_s
    for _ in range(200):
        x0 = rng.normal(size=nx) * np.repeat([3.0, 0.5, 0.3], n)
        m = int(rng.integers(1, 4))
        truth = x0.copy()
        for _k in range(m):
            truth = A @ truth + B @ rng.uniform(-rb.a_nominal_m_s2, rb.a_nominal_m_s2, n)
        rx = x0.copy()
        rx[:n] += rx[n : 2 * n] * m * ts  # what the receiver dead-reckons
        c, w = rb.peer_states(rx[None], np.array([m * ts]), np.zeros(1, bool), np.zeros((1, nx)))
        assert np.all(np.abs(truth - c[0]) <= w[0] + 1e-12)
    # emergency: the peer's own law, exactly
    r_e = np.zeros(nx)
    r_e[:n] = [1.0, -2.0]
    x0 = np.zeros(nx)
    x0[n : 2 * n] = [0.5, 0.2]
    truth = x0.copy()
    for _k in range(2):
        truth = A @ truth - B @ (rb.K_emergency @ (truth - r_e))
    rx = x0.copy()
    rx[:n] += rx[n : 2 * n] * 2 * ts
    c, w = rb.peer_states(rx[None], np.array([2 * ts]), np.ones(1, bool), r_e[None])
    assert np.allclose(c[0], truth) and not np.any(w)
    # a fresh peer is untouched
    c, w = rb.peer_states(rx[None], np.array([0.01]), np.zeros(1, bool), r_e[None])
    assert np.array_equal(c[0], rx) and not np.any(w)


def test_a_late_neighbour_braking_before_an_obstacle_keeps_p_i_feasible():
    # neighbour 2 flies north towards a wide wall and brakes at the last moment; vehicle 1
    # hears it one period late. Dead-reckoned, the neighbour has not braked yet and cannot
    # stop before the wall: P_i(t) was infeasible (the campaign's peer-link emergencies). The
    # neighbour's x_0 within the reach of its input box contains where it really is.
    s0 = _scenario()
    sc0 = VehicleScheme(s0, 0)
    rb = sc0.robust
    n, nx = sc0.n_axes, rb.model.n_states
    A, B = rb.model.A, rb.model.B
    ts = rb.model.period_s
    a = rb.a_nominal_m_s2
    x_sent = np.zeros(nx)
    x_sent[:n] = [0.0, 8.0]
    x_sent[n] = 0.8 * rb.nominal_speed_at_rest_m_s(0)
    truth = A @ x_sent + B @ np.array([-a, 0.0])  # it braked over the last period
    p_max, x = truth[0], truth.copy()
    for _k in range(sc0.params.horizon):  # full braking from now on: the farthest point
        x = A @ x + B @ np.array([-a if x[n] > 0 else 0.0, 0.0])
        p_max = max(p_max, x[0])
    p = sc0.params
    face = p_max + p.obstacle_margin_m - p.neighbour_obstacle_tolerance_m + 1e-3
    wall = ([face, -50.0], [face + 5.0, 50.0])
    s = _scenario(obstacles=[wall])
    sc = VehicleScheme(s, 0, design=design_sets(s), robust=design_robust(s, design_sets(s)))
    cache = LocalProblemCache(sc.params)
    obst = np.array([[wall[0], wall[1]]], dtype=float)
    x_self = np.zeros(nx)
    # the receiver's dead-reckoned state (the link of team.py and of the companions' peers)
    rx = x_sent.copy()
    rx[:n] += rx[n : 2 * n] * ts
    assert not cache.solve(_input(sc, x_self, [rx], obstacles=obst)).feasible
    c, w = sc.robust.peer_states(rx[None], np.array([ts]), np.zeros(1, bool), np.zeros((1, nx)))
    assert np.all(np.abs(truth - c[0]) <= w[0])
    assert cache.solve(_input(sc, x_self, [c[0]], spread=w, obstacles=obst)).feasible
    # and the scheme builds that instance from a PeerInfo of age Ts
    from companion.scheme import PeerInfo

    inp, _, _ = sc.local_input(0.0, x_self, [PeerInfo(id=2, x=rx, age_s=ts)])
    assert inp.neighbour_x0_spread is not None
    assert np.allclose(inp.neighbour_x0_spread, w) and np.allclose(inp.x_neighbours, c)
    assert local_params(s, sc.design, robust=sc.robust).n_states == nx
