"""Robust design: the plant the controller believes in, its tube, and a robust Xi (issue 10).

The paper's scheme is exact for the double integrator (1). A real vehicle answers an
acceleration setpoint after a dead time, through a lag, against drag, with gusts and noisy
sensors. This module derives, off-line and from stated bounds only, what the on-line scheme
needs to stay feasible and safe on such a plant. Nothing here is tuned to a scenario.

Belief model (per axis, exact discretization)
    Continuous time ``p' = v``, ``v' = a - c v``, ``tau a' = u(t - d) - a`` (``a = u(t - d)``
    when ``tau = 0``), with the command ``u`` piecewise constant over the period Ts. The dead
    time ``d = m Ts + delta`` needs the last ``m`` (or ``m + 1`` when ``delta > 0``) commands as
    states. State ``xi = [p, v, (a), b_1 .. b_L]``, ``b_l = u_{k-l}``. With ``c = d = tau = 0``
    it is the double integrator (1) and every bound below is exactly zero.

Tube (constraint tightening, after Mayne et al. 2005 and Richards & How 2004-2006)
    P_i(t) plans with the belief model from its *nominal* state ``z`` (the previous plan's
    ``x_1``), not from the measurement. The vehicle is steered onto the nominal trajectory by
    the ancillary law ``u_k = v_k + K_t (xi_hat_k - z_k)``: ``v_k`` the plan's input,
    ``xi_hat`` the estimate (:mod:`companion.estimator`), ``K_t`` an LQR gain of the belief
    model. The error ``e = xi - z`` obeys::

        e+ = (A + B K_t) e + E d_k + G (w_k + m_k) + B K_t eps_k

    with ``d_k`` the mismatch between the belief and the plan's model (zero when P_i(t) plans
    with the belief, as the scheme does; :func:`design_tube` can also bound it for a plan on
    the double integrator, to show how wide that tube is), ``w`` the gust and ``m`` the model
    error (Gaussian accelerations) and ``eps`` the filter's estimation error. Bounded terms add
    at most the sum of the absolute impulse responses times their bounds (:func:`impulse_bound`,
    the exact worst case); Gaussian ones ``kappa`` standard deviations of their stationary
    effect, from the joint covariance of loop, filter and disturbances
    (:func:`stochastic_system`). P_i(t)'s constraints are tightened by those bounds (positions
    for zones and obstacles, velocities for the boxes and (16c), inputs for the input box), so
    the true vehicle meets the original constraints (each row with probability kappa sigma),
    and the shifted nominal plan stays feasible at t + Ts because ``z`` follows the planning
    model exactly.

Robust Xi (replaces (6) and, through it, (16c)(16d))
    The emergency stop runs on the real plant from the estimate:
    ``u = -K (xi_hat - [r_e, 0, ...])``. Xi_R is the maximal robust positively invariant set of
    ``e+ = (A - B K) e - B K eps + G (w + m)`` under (3)(8), by Gilbert-Tan on the sequence
    tightened by kappa standard deviations of what the disturbances add by each step, started
    from the filter's stationary error (:func:`robust_xi`, :func:`robust_invariant_set`).
    (16c)(16d) become rows over the nominal velocity and further states
    (:mod:`companion.robust_design`).

Pure: arrays in, arrays out; no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm, solve_discrete_are
from scipy.optimize import linprog

from companion.sets import _LP, SetComputationError, _normalize, _prune

__all__ = [
    "InnerLoop",
    "Disturbances",
    "AxisModel",
    "axis_model",
    "impulse_bound",
    "TubeDesign",
    "design_tube",
    "robust_invariant_set",
    "RobustXi",
    "robust_xi",
    "RobustValidation",
    "validate_robust_xi",
    "reanchor_nominal",
]

_TAIL = 1e-9  # impulse-response sums stop once a term and the geometric tail are below this


@dataclass(frozen=True)
class InnerLoop:
    """What the controller believes about the inner loop (one axis, all axes alike).

    ``delay_s`` dead time of the command [s]; ``tau_s`` first-order lag of the achieved
    acceleration [s]; ``drag_per_s`` linear drag ``c`` in ``v' = a - c v`` [1/s]."""

    delay_s: float = 0.0
    tau_s: float = 0.0
    drag_per_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("delay_s", "tau_s", "drag_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"InnerLoop.{name} must be finite and >= 0, got {v!r}")

    @property
    def ideal(self) -> bool:
        return self.delay_s == 0.0 and self.tau_s == 0.0 and self.drag_per_s == 0.0


@dataclass(frozen=True)
class Disturbances:
    """What the controller must withstand, per axis, SI.

    Random terms are Gaussian with the given standard deviation and enter the tightening as
    ``kappa`` standard deviations of their accumulated effect (exact for a Gauss-Markov
    source); bounded terms enter with their worst case.

    ``gust_std_m_s2``, ``gust_tau_s``: acceleration disturbance, first-order Gauss-Markov
    with correlation time ``gust_tau_s`` (0: independent from period to period);
    ``position_std_m``, ``velocity_std_m_s``: measurement noise of the autopilot's state;
    ``model_error_m_s2``: standard deviation of the acceleration the belief model gets wrong
    (the residual of the plant preset's identification, :mod:`companion.identify`), a white
    Gaussian term like a gust without correlation; ``peer_position_m``, ``peer_velocity_m_s``: bound
    of a peer's state error as received (link rounding and one period of delay)."""

    gust_std_m_s2: float = 0.0
    gust_tau_s: float = 0.0
    position_std_m: float = 0.0
    velocity_std_m_s: float = 0.0
    model_error_m_s2: float = 0.0
    peer_position_m: float = 0.0
    peer_velocity_m_s: float = 0.0

    def __post_init__(self) -> None:
        for name, v in self.__dict__.items():
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"Disturbances.{name} must be finite and >= 0, got {v!r}")

    @property
    def zero(self) -> bool:
        return all(v == 0.0 for k, v in self.__dict__.items() if k != "gust_tau_s")

    def gust_pole(self, period_s: float) -> float:
        """Per-period correlation ``phi`` of the gust (0: white)."""
        return math.exp(-period_s / self.gust_tau_s) if self.gust_tau_s > 0 else 0.0


@dataclass(frozen=True)
class AxisModel:
    """Belief model of one axis. ``A`` (D, D), ``B`` (D,), ``G`` (D,) the gust input
    (an acceleration held over the period); ``P, V`` indices of position and velocity;
    ``extra`` the indices of the further states (achieved acceleration, command buffer)."""

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    period_s: float
    inner: InnerLoop
    extra: tuple[int, ...] = field(default=())
    P: int = 0
    V: int = 1

    @property
    def dim(self) -> int:
        return int(self.A.shape[0])


def _segment(Ac: np.ndarray, bc: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow over ``t`` of ``x' = Ac x + bc u`` with ``u`` constant."""
    d = Ac.shape[0]
    M = np.zeros((d + 1, d + 1))
    M[:d, :d] = Ac
    M[:d, d] = bc
    E = expm(M * t)
    return E[:d, :d], E[:d, d]


def axis_model(period_s: float, inner: InnerLoop) -> AxisModel:
    """Exact per-axis discretization of the belief model (module docstring).

    With an ideal inner loop this is the double integrator (1): ``A = [[1, Ts], [0, 1]]``,
    ``B = [Ts^2/2, Ts]``.
    """
    Ts = float(period_s)
    c, tau, dly = inner.drag_per_s, inner.tau_s, inner.delay_s
    lag = tau > 0.0
    nc = 3 if lag else 2  # continuous states p, v, (a)
    Ac = np.zeros((nc, nc))
    bc = np.zeros(nc)
    Ac[0, 1] = 1.0
    Ac[1, 1] = -c
    if lag:
        Ac[1, 2] = 1.0
        Ac[2, 2] = -1.0 / tau
        bc[2] = 1.0 / tau
    else:
        bc[1] = 1.0
    gc = np.zeros(nc)
    gc[1] = 1.0  # the gust adds to the acceleration directly
    m = int(math.floor(dly / Ts + 1e-12))
    delta = dly - m * Ts
    if delta < 1e-12:
        delta = 0.0
    L = m + (1 if delta > 0 else 0)
    D = nc + L
    A = np.zeros((D, D))
    B = np.zeros(D)
    # physics over the period: [0, delta) driven by u_{k-m-1}, [delta, Ts) by u_{k-m}
    E2, F2 = _segment(Ac, bc, Ts - delta)
    if delta > 0:
        E1, F1 = _segment(Ac, bc, delta)
        A[:nc, :nc] = E2 @ E1
        A[:nc, nc + m] += E2 @ F1  # b_{m+1} = u_{k-m-1}
    else:
        A[:nc, :nc] = E2
    if m == 0:
        B[:nc] += F2
    else:
        A[:nc, nc + m - 1] += F2  # b_m = u_{k-m}
    # buffer shift: b_1+ = u_k, b_l+ = b_{l-1}
    if L > 0:
        B[nc] = 1.0
        for l_ in range(1, L):
            A[nc + l_, nc + l_ - 1] = 1.0
    Eg, Fg = _segment(Ac, gc, Ts)
    G = np.zeros(D)
    G[:nc] = Fg
    return AxisModel(A, B, G, Ts, inner, extra=tuple(range(2, D)))


def impulse_bound(
    A_cl: np.ndarray, inputs: np.ndarray, bounds: np.ndarray, C: np.ndarray, max_steps: int = 20000
) -> np.ndarray:
    """Worst case of ``|C e_k|`` over all k for ``e+ = A_cl e + inputs @ w``, ``e_0 = 0``,
    ``|w_i| <= bounds_i``: ``sum_j |C A_cl^j inputs| bounds`` (componentwise).

    Parameters
    ----------
    A_cl : ndarray, shape (D, D), Schur stable
    inputs : ndarray, shape (D, q)
    bounds : ndarray, shape (q,)
    C : ndarray, shape (r, D)

    Returns
    -------
    ndarray, shape (r,)
    """
    A_cl = np.asarray(A_cl, dtype=float)
    Gw = np.asarray(inputs, dtype=float) * np.asarray(bounds, dtype=float)[None, :]
    C = np.atleast_2d(np.asarray(C, dtype=float))
    total = np.zeros(C.shape[0])
    if not np.any(Gw):
        return total
    rho = float(np.max(np.abs(np.linalg.eigvals(A_cl))))
    if rho >= 1.0:
        raise ValueError(f"closed loop not Schur stable (spectral radius {rho:.4f})")
    M = Gw.copy()
    for _ in range(max_steps):
        term = np.abs(C @ M).sum(axis=1)
        total += term
        M = A_cl @ M
        norm_next = float(np.abs(M).sum())
        if norm_next * (1.0 + 1.0 / max(1e-12, 1.0 - rho)) < _TAIL:
            return total
    raise ValueError("impulse response did not decay")


def _lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: float) -> np.ndarray:
    b = B.reshape(-1, 1)
    P = solve_discrete_are(A, b, Q, np.array([[R]]))
    return -np.linalg.solve(np.array([[R]]) + b.T @ P @ b, b.T @ P @ A).ravel()


@dataclass(frozen=True)
class TubeDesign:
    """Ancillary gain and tube of one axis (all axes alike).

    ``K`` (D,) the ancillary gain on ``xi_hat - zeta``; ``e_pos_m``, ``e_vel_m_s`` bounds of
    the true position and velocity about the nominal ones; ``e_extra`` (len(extra),) bounds of
    the extra states about their nominal values; ``du_m_s2`` bound of the command's departure
    ``|u - v - c z_v|`` from the plan's input plus drag feed-forward; ``mismatch`` the
    per-step model mismatch bound used; ``zero`` True when every bound is 0 (ideal plant, no
    disturbance: the tube is the nominal trajectory itself)."""

    axis: AxisModel
    K: np.ndarray
    e_pos_m: float
    e_vel_m_s: float
    e_extra: np.ndarray
    du_m_s2: float
    mismatch: np.ndarray
    zero: bool


def _mismatch_map(ax: AxisModel) -> np.ndarray:
    """``d_k = Md @ [z_v, zeta_extra..., v_k]``: belief step minus (1) on the nominal.

    Returns the map (2, 1 + len(extra) + 1) for the (p, v) rows."""
    Ts = ax.period_s
    c = ax.inner.drag_per_s
    A, B = ax.A, ax.B
    ne = len(ax.extra)
    # unknowns: z_p, z_v, zeta_extra (ne), v ; u_ff = v + c z_v
    cols = 2 + ne + 1
    Md = np.zeros((2, cols))
    An = np.array([[1.0, Ts], [0.0, 1.0]])
    Bn = np.array([0.5 * Ts**2, Ts])
    for j in range(cols):
        s = np.zeros(cols)
        s[j] = 1.0
        zeta = np.concatenate([s[:2], s[2 : 2 + ne]])
        v = s[-1]
        u = v + c * s[1]
        nxt = A @ zeta + B * u
        nom = An @ s[:2] + Bn * v
        Md[:, j] = nxt[:2] - nom
    # z_p never matters (translation invariance): drop it
    if np.any(np.abs(Md[:, 0]) > 1e-9):
        raise AssertionError("belief model is not translation invariant")
    return Md[:, 1:]


def _measure_matrix(ax: AxisModel) -> np.ndarray:
    C = np.zeros((2, ax.dim))
    C[0, ax.P] = 1.0
    C[1, ax.V] = 1.0
    return C


def stochastic_system(
    ax: AxisModel,
    A_loop: np.ndarray,
    B_eps: np.ndarray,
    L: np.ndarray | None,
    dist: Disturbances,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint linear system of a loop's error, the estimation error and the gust.

    State ``s = [e (D), eps (D), w (1)]``::

        e+   = A_loop e + B_eps eps + G w
        eps+ = (I - L C)(A eps - G w) + L n          (a-posteriori error of the filter)
        w+   = phi w + sqrt(1 - phi^2) s_w xi

    driven by white ``xi`` and measurement noise ``n ~ N(0, diag(s_p^2, s_v^2))``. ``L`` is the
    filter's gain (None: exact measurement, no estimation error).

    Returns
    -------
    As : ndarray, shape (2 D + 1, 2 D + 1)
    Qs : ndarray, shape (2 D + 1, 2 D + 1)
        Covariance of the driving noise per period.
    X0 : ndarray, shape (2 D + 1, 2 D + 1)
        Stationary covariance of (eps, w) with ``e = 0``: the state in which a loop starts.
    """
    from scipy.linalg import solve_discrete_lyapunov

    D = ax.dim
    phi = dist.gust_pole(ax.period_s)
    As = np.zeros((2 * D + 1, 2 * D + 1))
    As[:D, :D] = A_loop
    As[:D, D : 2 * D] = B_eps
    As[:D, 2 * D] = ax.G
    Cm = _measure_matrix(ax)
    if L is None:
        IL = np.zeros((D, D))
        Ln = np.zeros((D, 2))
    else:
        IL = np.eye(D) - np.asarray(L, dtype=float) @ Cm
        Ln = np.asarray(L, dtype=float) * np.array([dist.position_std_m, dist.velocity_std_m_s])
    As[D : 2 * D, D : 2 * D] = IL @ ax.A
    As[D : 2 * D, 2 * D] = -IL @ ax.G
    As[2 * D, 2 * D] = phi
    q = np.zeros((2 * D + 1, 4))
    q[2 * D, 0] = dist.gust_std_m_s2 * math.sqrt(max(0.0, 1.0 - phi**2))
    q[D : 2 * D, 1:3] = Ln
    # the model error: white, acting on the true state like a gust (the filter predicts
    # without it, so its error sees it too)
    q[:D, 3] = ax.G * dist.model_error_m_s2
    q[D : 2 * D, 3] = -IL @ ax.G * dist.model_error_m_s2
    Qs = q @ q.T
    sub = slice(D, 2 * D + 1)
    X0 = np.zeros_like(As)
    if np.any(Qs):
        X0[sub, sub] = solve_discrete_lyapunov(As[sub, sub], Qs[sub, sub])
    return As, Qs, X0


def _row_std(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    return np.sqrt(np.clip(np.einsum("ij,jk,ik->i", C, X, C), 0.0, None))


def stationary_std(As: np.ndarray, Qs: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Stationary standard deviation of ``C s`` of :func:`stochastic_system`."""
    from scipy.linalg import solve_discrete_lyapunov

    if not np.any(Qs):
        return np.zeros(np.atleast_2d(C).shape[0])
    return _row_std(solve_discrete_lyapunov(As, Qs), np.atleast_2d(C))


def estimation_std(ax: AxisModel, L: np.ndarray | None, dist: Disturbances) -> np.ndarray:
    """Stationary standard deviation of the estimation error of every belief state (D,)."""
    D = ax.dim
    As, Qs, X0 = stochastic_system(ax, np.zeros((D, D)), np.zeros((D, D)), L, dist)
    return np.sqrt(np.clip(np.diag(X0)[D : 2 * D], 0.0, None))


def design_tube(
    ax: AxisModel,
    dist: Disturbances,
    *,
    v_max_m_s: float,
    a_nominal_m_s2: float,
    filter_gain: np.ndarray | None = None,
    kappa: float = 3.0,
    nominal_is_belief: bool = True,
    q_pos: float = 10.0,
    q_vel: float = 1.0,
    r_input: float = 1.0,
) -> TubeDesign:
    """Ancillary LQR gain and the tube bounds of one axis.

    Parameters
    ----------
    ax : AxisModel
    dist : Disturbances
    v_max_m_s : float
        Largest nominal speed (bounds the drag term of the mismatch).
    a_nominal_m_s2 : float
        Nominal input bound of the plan.
    filter_gain : ndarray, shape (D, 2), optional
        Gain of the state estimator (:mod:`companion.estimator`); None = exact measurement.
    kappa : float
        Standard deviations of the Gaussian terms' accumulated effect that the tube covers.
    nominal_is_belief : bool
        True when P_i(t) plans with the belief model itself (the augmented model): no
        model mismatch between plan and belief. False: the plan is the double integrator (1)
        and the belief's lag, dead time and drag are a bounded mismatch (much larger tubes).
    q_pos, q_vel, r_input : float
        Weights of the ancillary LQR (on the position and velocity error; extra states get a
        small weight). They shape the tube, not its validity.
    """
    D = ax.dim
    Q = np.eye(D) * 1e-3
    Q[ax.P, ax.P] = q_pos
    Q[ax.V, ax.V] = q_vel
    K = _lqr(ax.A, ax.B, Q, r_input)
    A_cl = ax.A + np.outer(ax.B, K)
    ne = len(ax.extra)
    if nominal_is_belief:
        mism = np.zeros(2)
    else:
        Md = _mismatch_map(ax)
        # bounds of the mismatch's arguments: |z_v| <= v_max, nominal extras within the
        # command range (they hold past commands or their lagged value), |v| <= a_nom
        u_ff_max = a_nominal_m_s2 + ax.inner.drag_per_s * v_max_m_s
        arg = np.concatenate([[v_max_m_s], np.full(ne, u_ff_max), [a_nominal_m_s2]])
        mism = np.abs(Md) @ arg  # (2,) per-step bound on the (p, v) rows
    E = np.zeros((D, 2))
    E[ax.P, 0] = 1.0
    E[ax.V, 1] = 1.0
    inputs = np.column_stack([E, ax.G])  # mismatch (2), model error (1): bounded
    bounds = np.concatenate([mism, [0.0]])  # the model error is a Gaussian term (below)
    As, Qs, _ = stochastic_system(ax, A_cl, np.outer(ax.B, K), filter_gain, dist)
    Ce = np.hstack([np.eye(D), np.zeros((D, D + 1))])
    Cu = np.concatenate([K, K, [0.0]])[None, :]  # u - v - c z_v = K e + K eps
    eb = impulse_bound(A_cl, inputs, bounds, np.eye(D)) + kappa * stationary_std(As, Qs, Ce)
    du = float(
        impulse_bound(A_cl, inputs, bounds, K[None, :])[0] + kappa * stationary_std(As, Qs, Cu)[0]
    )
    zero = not np.any(eb) and du == 0.0
    return TubeDesign(
        axis=ax,
        K=K,
        e_pos_m=float(eb[ax.P]),
        e_vel_m_s=float(eb[ax.V]),
        e_extra=eb[list(ax.extra)] if ne else np.zeros(0),
        du_m_s2=du,
        mismatch=mism,
        zero=zero,
    )


def robust_invariant_set(
    A_cl: np.ndarray,
    Y: np.ndarray,
    y: np.ndarray,
    tightening,
    *,
    max_iterations: int = 2000,
    tol: float = 1e-9,
) -> np.ndarray:
    """Maximal robust positively invariant set ``{e : |Y A_cl^k e| <= y - t_k, k >= 0}``.

    ``tightening(k)`` returns ``t_k`` (q,), non-decreasing in k: what the disturbances can add
    to each constraint row by step k (bounded terms in the worst case, Gaussian ones as kappa
    standard deviations). Gilbert-Tan: stops at the first k whose rows are all redundant;
    since ``t_k`` is non-decreasing the set is then determined.

    Returns
    -------
    G : ndarray, shape (r, D)
        Rows of ``{e : |G e| <= 1}`` (symmetric).

    Raises
    ------
    SetComputationError
        If the tightened bounds become non-positive (the disturbance is too large for the
        limits: no robust invariant set exists) or the iteration does not terminate.
    """
    A_cl = np.asarray(A_cl, dtype=float)
    Y = np.asarray(Y, dtype=float)
    y = np.asarray(y, dtype=float)
    lp = _LP()
    Yk = Y.copy()
    rhs = y - tightening(0)
    if np.any(rhs <= 0):
        raise SetComputationError("disturbance bounds exceed the emergency limits at k = 0")
    G = list(_normalize(Yk, rhs))
    for k in range(1, max_iterations + 1):
        Yk = Yk @ A_cl
        rhs = y - tightening(k)
        if np.any(rhs <= 0):
            raise SetComputationError(
                f"disturbance bounds exceed the emergency limits after {k} steps: no robust "
                "invariant set"
            )
        rows = _normalize(Yk, rhs)
        added = False
        Gm = np.array(G)
        for g in rows:
            if np.linalg.norm(g) <= 1e-14:
                continue
            val, _ = lp.maximize(g, Gm)
            if val > 1.0 + tol:
                G.append(g)
                Gm = np.array(G)
                added = True
        if not added:
            return _prune(np.array(G), lp, tol)
    raise SetComputationError("robust Gilbert-Tan iteration did not terminate")


@dataclass(frozen=True)
class RobustXi:
    """Robust emergency set of one axis and the nominal speed box it allows.

    ``G`` (r, D) rows of Xi_R in error coordinates ``e = xi - [r_e, 0, ...]``;
    ``K_axis`` (D,) the emergency gain on the belief state estimate;
    ``v_max_true_m_s`` the largest true speed from which a stop stays in Xi_R (position within
    ``position_offset_m`` of r_e, extra states anywhere in ``extra_bounds``)."""

    G: np.ndarray
    K_axis: np.ndarray
    v_max_true_m_s: float
    extra_bounds: np.ndarray
    position_offset_m: float
    # stationary covariance (2, 2) of the estimate's (position, velocity) error: the offset of
    # a stop reference placed ahead of the estimate (companion.robust_design, stop lead)
    estimate_cov_pv: np.ndarray | None = None


def robust_xi(
    ax: AxisModel,
    K_axis: np.ndarray,
    *,
    v_er: float,
    a_er: float,
    r_er: float,
    dist: Disturbances,
    filter_gain: np.ndarray | None,
    extra_bounds: np.ndarray,
    kappa: float = 3.0,
) -> RobustXi:
    """Xi_R of one axis for the emergency gain ``K_axis`` (D,) (or ``[k_p, k_v]``) acting on
    the estimate: ``u = -K (xi_hat - [r_e, 0, ...])``.

    Constraints (3)(8) on the true state: ``|v| <= v_er``, ``|p - r_e| <= r_er``, and the
    command ``|K (e + eps)| <= a_er``. The model error is bounded (worst case); gust and
    estimation error are Gaussian, started stationary at the emergency (kappa sigma).
    """
    D = ax.dim
    Kf = np.zeros(D)
    K_axis = np.asarray(K_axis, dtype=float).ravel()
    if K_axis.size == 2:
        Kf[ax.P], Kf[ax.V] = K_axis
    else:
        Kf[:] = K_axis
    A_cl = ax.A - np.outer(ax.B, Kf)
    Y = np.zeros((3, D))
    Y[0, ax.V] = 1.0
    Y[1] = Kf
    Y[2, ax.P] = 1.0
    y = np.array([v_er, a_er, r_er])
    As, Qs, X0 = stochastic_system(ax, A_cl, -np.outer(ax.B, Kf), filter_gain, dist)
    Cs = np.zeros((3, 2 * D + 1))
    Cs[:, :D] = Y
    Cs[1, D : 2 * D] = Kf  # the command row sees the estimation error directly
    Wd = ax.G[:, None] * 0.0  # no bounded term left: the model error is Gaussian
    cache_det = [np.zeros(3)]
    cache_sto = [kappa * _row_std(X0, Cs)]
    state = {"M": Wd.copy(), "X": X0.copy()}

    def tightening(k: int) -> np.ndarray:
        while len(cache_det) <= k:
            cache_det.append(cache_det[-1] + np.abs(Y @ state["M"]).sum(axis=1))
            state["M"] = A_cl @ state["M"]
            state["X"] = As @ state["X"] @ As.T + Qs
            cache_sto.append(np.maximum(cache_sto[-1], kappa * _row_std(state["X"], Cs)))
        return cache_det[k] + cache_sto[k]

    G = robust_invariant_set(A_cl, Y, y, tightening)
    # largest true speed: for every row, |g_v v| + |g_p| off + |g_extra| extra <= 1
    off = kappa * float(np.sqrt(max(X0[D + ax.P, D + ax.P], 0.0)))
    ext = np.asarray(extra_bounds, dtype=float)
    gv = np.abs(G[:, ax.V])
    slack = 1.0 - np.abs(G[:, ax.P]) * off
    if len(ax.extra):
        slack = slack - np.abs(G[:, list(ax.extra)]) @ ext
    if np.any(slack <= 0):
        raise SetComputationError(
            "robust Xi admits no speed: the estimation error or the inner-loop states are too "
            "large for the emergency region"
        )
    with np.errstate(divide="ignore"):
        vmax = float(np.min(np.where(gv > 0, slack / np.where(gv > 0, gv, 1.0), np.inf)))
    iv = [D + ax.P, D + ax.V]
    return RobustXi(G, Kf, vmax, ext, off, X0[np.ix_(iv, iv)].copy())


@dataclass(frozen=True)
class RobustValidation:
    """Monte-Carlo and worst-case check of a robust set (``formation sets``).

    ``states`` starting states checked (vertices first); ``sequences`` disturbance sequences
    per state (worst-case sign patterns and random ones within the bounds); ``violations``
    trajectories that left a limit or the set; ``worst`` the largest constraint ratio seen
    (``<= 1`` is inside)."""

    states: int
    sequences: int
    violations: int
    worst: float
    checks: int = 0  # (step, constraint) pairs checked
    check_violations: int = 0  # of those, violated (the chance constraints' frequency)
    stochastic: bool = False  # Gaussian terms present: rows are chance constraints

    @property
    def violation_rate(self) -> float:
        """Violated (step, constraint) checks per check."""
        return self.check_violations / self.checks if self.checks else 0.0

    def ok_at(self, kappa: float) -> bool:
        """No violation at all without disturbance; with Gaussian terms, each constraint at each
        step violated no more often than the two-sided ``kappa``-sigma tail."""
        if not self.stochastic:
            return self.violations == 0
        return self.violation_rate <= math.erfc(kappa / math.sqrt(2.0))

    @property
    def ok(self) -> bool:
        return self.ok_at(3.0)


def validate_robust_xi(
    rx: RobustXi,
    ax: AxisModel,
    *,
    v_er: float,
    a_er: float,
    r_er: float,
    dist: Disturbances,
    filter_gain: np.ndarray | None,
    n_samples: int = 1000,
    steps: int = 200,
    seed: int = 0,
) -> RobustValidation:
    """Fly the emergency loop with its estimator from ``n_samples`` states of Xi_R (its
    vertices first, then random points inside), five disturbance sequences each (model error,
    gust, measurement noise, the filter's error started in its stationary law), and count
    trajectories that leave (3)(8) (and, without disturbance, Xi_R itself). Every term is
    Gaussian, so each constraint row is a chance constraint: at each step it may be violated
    with the two-sided kappa-sigma tail's probability (:meth:`RobustValidation.ok_at`); without
    any disturbance there must be no violation."""
    from scipy.spatial import HalfspaceIntersection

    rng = np.random.default_rng(seed)
    G = rx.G
    D = ax.dim
    Hs = np.vstack([G, -G])
    verts = HalfspaceIntersection(
        np.hstack([Hs, -np.ones((len(Hs), 1))]), np.zeros(D)
    ).intersections
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    pts = [verts]
    need = max(0, n_samples - len(verts))
    got = 0
    while got < need:
        cand = rng.uniform(lo, hi, (4 * need + 16, D))
        cand = cand[np.all(np.abs(cand @ G.T) <= 1.0, axis=1)][: need - got]
        pts.append(cand)
        got += len(cand)
    X0 = np.vstack(pts)
    Kf = rx.K_axis
    A, B, Gg = ax.A, ax.B, ax.G
    Cm = _measure_matrix(ax)
    As, _, Xs = stochastic_system(ax, A - np.outer(B, Kf), -np.outer(B, Kf), filter_gain, dist)
    cov = Xs[D:, D:]  # stationary (eps, w)
    chol = np.linalg.cholesky(cov + 1e-18 * np.eye(D + 1))
    phi = dist.gust_pole(ax.period_s)
    g_drive = dist.gust_std_m_s2 * math.sqrt(max(0.0, 1.0 - phi**2))
    noise = np.array([dist.position_std_m, dist.velocity_std_m_s])
    me = dist.model_error_m_s2
    stochastic = max(dist.gust_std_m_s2, dist.position_std_m, dist.velocity_std_m_s, me) > 0
    worst = 0.0
    violations = 0
    n_seq = 0
    checks = check_bad = 0
    for _seq in range(5):
        m = len(X0)
        X = X0.copy()
        start = rng.normal(size=(m, D + 1)) @ chol.T
        Xh = X + start[:, :D]
        gust = start[:, D]
        bad = np.zeros(m, dtype=bool)
        for _k in range(steps):
            w = rng.normal(size=m) * me
            u = -(Xh @ Kf)
            rows = [np.abs(X[:, ax.V]) / v_er, np.abs(u) / a_er, np.abs(X[:, ax.P]) / r_er]
            if not stochastic:  # invariance itself is a worst-case property
                rows.append(np.max(np.abs(X @ G.T), axis=1))
            R = np.column_stack(rows)
            over = R > 1.0 + 1e-7
            checks += R.size
            check_bad += int(over.sum())
            worst = max(worst, float(R.max()))
            bad |= over.any(axis=1)
            X = X @ A.T + np.outer(u, B) + np.outer(w + gust, Gg)
            gust = phi * gust + rng.normal(size=m) * g_drive
            pred = Xh @ A.T + np.outer(u, B)
            if filter_gain is None:
                Xh = X.copy()
            else:
                y = X @ Cm.T + rng.normal(size=(m, 2)) * noise
                Xh = pred + (y - pred @ Cm.T) @ np.asarray(filter_gain).T
        violations += int(bad.sum())
        n_seq += m
    return RobustValidation(len(X0), n_seq, violations, worst, checks, check_bad, stochastic)


def reanchor_nominal(
    z: np.ndarray, xh: np.ndarray, band: np.ndarray, H_rest: np.ndarray, n_axes: int
) -> tuple[np.ndarray, bool]:
    """The nominal state to plan from when the estimate has left its tube.

    The tube argument needs two things of the nominal state ``z`` P_i(t) plans from: the true
    state lies in the tube around it (the estimate within ``band``, the tube plus ``kappa``
    sigma of the estimation error, per state), and it is an admissible initial state of
    P_i(t): the robust (16c) rows ``|H_rest z[n:]| <= 1`` (velocity and further states), which
    put every true state of its tube inside Xi_R. While the estimate stays in its band, the
    previous plan's ``x_1`` has both. When it leaves it, the nearest point of the band is not
    enough: a plan rides the (16c) boundary, and the point the band reaches is then outside
    it, P_i(t) infeasible at k = 0 and an emergency for a disturbance the design covers.

    This returns the point of ``{z' : |z' - xh| <= band, |H_rest z'[n:]| <= 1}`` closest to
    ``z`` (sum of ``|z' - z| / band``; componentwise clipping when that is already
    admissible), and True. When the set is empty, no admissible nominal state is consistent
    with the estimate: the true state may be outside Xi_R, and the clipped point is returned
    with False (P_i(t) then decides: the emergency stop).

    Shapes: ``z``, ``xh``, ``band`` (nx,) in LinearModel layout; ``H_rest`` (r, nx - n).
    """
    z = np.asarray(z, dtype=float)
    xh = np.asarray(xh, dtype=float)
    band = np.asarray(band, dtype=float)
    clipped = xh + np.clip(z - xh, -band, band)
    H = np.asarray(H_rest, dtype=float)
    n = int(n_axes)
    if H.size == 0 or np.all(np.abs(H @ clipped[n:]) <= 1.0):
        return clipped, True
    nx = z.size
    w = 1.0 / np.maximum(band, 1e-9)
    # variables [z' (nx), t (nx)]: t >= |z' - z|
    c = np.concatenate([np.zeros(nx), w])
    eye = np.eye(nx)
    Hf = np.zeros((H.shape[0], nx))
    Hf[:, n:] = H
    A_ub = np.block(
        [
            [eye, -eye],
            [-eye, -eye],
            [Hf, np.zeros_like(Hf)],
            [-Hf, np.zeros_like(Hf)],
        ]
    )
    one = np.ones(H.shape[0]) * (1.0 - 1e-9)
    b_ub = np.concatenate([z, -z, one, one])
    bounds = [(lo, hi) for lo, hi in zip(xh - band, xh + band, strict=True)] + [(0, None)] * nx
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    if res.status != 0:
        return clipped, False
    return np.asarray(res.x[:nx], dtype=float), True
