"""The stop point ahead (docs/ROBUST.md, "A stop point ahead"): with a lagged belief the robust
design places the emergency stop's reference ``lead`` seconds ahead of the vehicle,
``r_e = p + lead v``, which lets the nominal plan fly faster inside the same emergency box, and
P_i(t) keeps zones and obstacle margins around that stop point.

Each test fails without its mechanism: the speed gain and the box (the rows are those of the
lead), the coordinates of P_i(t) and the emergency's reference.
"""

import numpy as np
import pytest

from companion.config import ConfigError
from companion.robust_design import design_robust
from companion.scheme import Mode, PeerInfo, VehicleScheme
from companion.sets import design_sets
from tests.scenarios import base_dict, parse_scenario


def _scenario(lead=None, tau=0.3, reference_velocity=(0.91, 0.0)):
    d = base_dict()
    d["name"] = "stop_lead"
    d["model"]["inner_loop_tau_s"] = tau
    if lead is not None:
        d["model"]["stop_lead_s"] = lead
    d["formation"] = {
        "reference_start": [0.0, 0.0],
        "reference_velocity": list(reference_velocity),
        "slots": [[0.0, 0.0], [0.0, 8.0]],
    }
    d["vehicles"] = [
        {"id": 1, "position": [0.0, 0.0], "velocity": [0.0, 0.0]},
        {"id": 2, "position": [0.0, 8.0], "velocity": [0.0, 0.0]},
    ]
    d["rhc"]["time_limit_s"] = 10.0
    return parse_scenario(d, "<stop_lead>")


def _axis_rows(rd):
    """The (16c) rows of axis 0 on (v, further states): (r, D - 1)."""
    n, D = rd.n_axes, rd.axis.dim
    r = rd.xi_H_half.shape[0] // n
    return rd.xi_H_half[:r][:, [k * n for k in range(D - 1)]]


def _boundary_states(rows, rng, count):
    """Points on the boundary of {|rows y| <= 1} (y = (v, further states)), v > 0."""
    out = []
    while len(out) < count:
        d = rng.normal(size=rows.shape[1])
        d[0] = abs(d[0]) + 0.5
        out.append(d / np.max(np.abs(rows @ d)))
    return np.array(out)


def _worst_stop(rd, lim, y, lead):
    """Largest ratio to (3)(8) over an emergency stop of the axis loop from (0, y) with the
    reference ``lead`` ahead of the vehicle (no disturbance: belief = plant)."""
    ax = rd.axis
    K = rd.xi.K_axis
    e = np.concatenate([[-lead * y[0]], y])  # x - r_e with r_e = p + lead v
    worst = 0.0
    for _k in range(300):
        u = -K @ e
        worst = max(
            worst,
            abs(e[ax.P]) / lim.emergency_box_m,
            abs(e[ax.V]) / lim.v_emergency_m_s,
            abs(u) / lim.a_emergency_m_s2,
        )
        e = ax.A @ e + ax.B * u
    return worst


def test_a_stop_point_ahead_allows_more_speed_and_the_stop_stays_in_its_box():
    s = _scenario()
    design = design_sets(s)
    rd = design_robust(s, design)
    rd0 = design_robust(_scenario(lead=0.0), design)
    assert rd.active and rd.stop_lead_s > 0
    # the lead buys speed: with the 0.3 s lag the box alone allows 1.26 m/s at rest
    assert rd.nominal_speed_at_rest_m_s() > rd0.nominal_speed_at_rest_m_s() + 0.05
    # and pays with room: a wider zone
    assert rd.zone_half_width_m > rd0.zone_half_width_m
    rng = np.random.default_rng(3)
    ys = _boundary_states(_axis_rows(rd), rng, 200)
    lim = s.limits
    led = [_worst_stop(rd, lim, y, rd.stop_lead_s) for y in ys]
    assert max(led) <= 1.0 + 1e-9  # every stop from the rows' boundary keeps (3)(8)
    # the same states stopped at the position they had (the paper's r_e) leave the box
    plain = [_worst_stop(rd, lim, y, 0.0) for y in ys]
    assert max(plain) > 1.0 + 1e-3


def test_the_lead_is_only_as_large_as_the_catch_up_needs():
    design = design_sets(_scenario())
    # a formation at rest: the 0.3 s lag's own speed bound already catches up fast enough
    assert design_robust(_scenario(reference_velocity=(0.0, 0.0)), design).stop_lead_s == 0.0
    # a 0.1 s lag at the paper's 0.91 m/s neither needs one
    assert design_robust(_scenario(tau=0.1), design).stop_lead_s == 0.0
    # a 0.9 s lag needs a longer one than 0.3 s does
    assert (
        design_robust(_scenario(tau=0.9), design).stop_lead_s
        > design_robust(_scenario(), design).stop_lead_s
    )


def test_p_i_plans_stop_points_and_the_emergency_stops_at_one():
    s = _scenario()
    sc = VehicleScheme(s, 0)
    rb = sc.robust
    lead = rb.stop_lead_s
    assert lead > 0
    n, nx = sc.n_axes, rb.model.n_states
    x = np.zeros(nx)
    x[:n] = [0.0, 0.0]
    x[n : 2 * n] = [0.8, 0.1]
    peer = np.zeros(nx)
    peer[:n] = [0.0, 8.0]
    peer[n : 2 * n] = [0.5, 0.0]
    inp, _, _ = sc.local_input(0.0, x, [PeerInfo(id=2, x=peer)])
    assert np.allclose(inp.x_self[:n], x[:n] + lead * x[n : 2 * n])
    assert np.allclose(inp.x_neighbours[0, :n], peer[:n] + lead * peer[n : 2 * n])
    assert np.allclose(inp.x_self[n:], x[n:])  # velocities and further states unchanged
    ref = sc._reference(0.0)
    v_ref = s.formation.reference_velocity_m_s[:n]
    assert np.allclose(inp.reference_m, ref + lead * v_ref)
    # the plan comes back in belief coordinates: x_1 is the belief model's step from x
    res = rb.physical_result(sc.cache.solve(inp))
    assert res.feasible
    assert np.allclose(res.states_self[1], rb.model.step(x, res.u0), atol=1e-9)
    # an emergency's reference is the stop point of the state it starts from
    sc._enter_emergency(x)
    assert sc.mode is Mode.EMERGENCY
    assert np.allclose(sc.r_e_pos_m, x[:n] + lead * x[n : 2 * n])


def test_stop_lead_key_is_validated_and_zero_keeps_the_former_design():
    with pytest.raises(ConfigError, match="stop_lead_s"):
        _scenario(lead=-0.1)
    with pytest.raises(ConfigError, match="stop_lead_s"):
        _scenario(lead=5.0)
    design = design_sets(_scenario())
    rd0 = design_robust(_scenario(lead=0.0), design)
    assert rd0.stop_lead_s == 0.0
    assert rd0.plan_model is rd0.model and rd0.K_plan is rd0.K_emergency
    # the paper's design (an ideal belief) never leads
    ideal = _scenario(tau=0.0)
    assert design_robust(ideal, design_sets(ideal)).stop_lead_s == 0.0


def test_formation_sets_reports_the_lead(capsys):
    import re
    from pathlib import Path

    from tools import sets_cmd

    cfg = Path(__file__).resolve().parents[1] / "configs" / "paper_six_uav_ardupilot.toml"
    assert sets_cmd.main([str(cfg)]) == 0
    out = capsys.readouterr().out
    m = re.search(r"stop lead ([0-9.]+) s: r_e = p \+ lead v", out)
    assert m and float(m.group(1)) > 0  # the ArduCopter belief's lag needs one
