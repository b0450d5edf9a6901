"""LQR emergency controller g(x, r_e) of Section III, equations (4) and (5).

The emergency manoeuvre brings a vehicle back to the position it had when the manoeuvre started,
at zero speed::

    u_k = g(x_k, r_e) = -K (x_k - r_e),   r_e = [x_{t_e,pos}; 0]                  (4)
    x_{k+1} = A x_k + B g(x_k, r_e) = (A - B K) x_k + B K r_e                     (5)

``K`` is the infinite-horizon discrete LQR gain of (A, B) with
``Q = diag(q_pos I, q_vel I, eps I)`` (positions, velocities, any further states such as a lag
model's achieved acceleration) and ``R = r I``, from :func:`scipy.linalg.solve_discrete_are`.
Saturation is never relied on: the invariant set Xi of :mod:`companion.sets` guarantees
``|K (x - r_e)| <= a_er`` along every stop that starts inside it.

A pair (A, B) that is not stabilizable is refused with :class:`NotStabilizableError` by a
Popov-Belevitch-Hautus rank test on the modes with ``|lambda| >= 1`` *before* the Riccati solver
runs, so the caller gets a named error instead of a Riccati traceback.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from companion.config import EmergencyWeights, Scenario
from companion.model import LinearModel, double_integrator

__all__ = [
    "NotStabilizableError",
    "RiccatiError",
    "EmergencyController",
    "lqr_gain",
    "weight_matrices",
    "design_emergency",
    "uncontrollable_modes",
    "EXTRA_STATE_WEIGHT",
]

EXTRA_STATE_WEIGHT = 1e-6  # Q weight on states beyond positions and velocities (e.g. lag)


class NotStabilizableError(ValueError):
    """(A, B) has an unstable or marginal mode that the input cannot reach (PBH test)."""


class RiccatiError(ValueError):
    """The discrete algebraic Riccati equation has no stabilizing solution for these weights."""


def uncontrollable_modes(A: np.ndarray, B: np.ndarray, *, rtol: float = 1e-9) -> list[complex]:
    """Eigenvalues of A with ``|lambda| >= 1 - rtol`` that fail the PBH rank test.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    rtol : float
        Relative tolerance of the rank decision and of the stability margin.

    Returns
    -------
    list of complex
        Unstable or marginal modes for which ``rank [A - lambda I, B] < n``; empty when (A, B)
        is stabilizable.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    scale = max(1.0, float(np.linalg.norm(A, 2)), float(np.linalg.norm(B, 2)))
    bad = []
    for lam in np.linalg.eigvals(A):
        if abs(lam) < 1.0 - rtol:
            continue
        M = np.hstack([A - lam * np.eye(n), B.astype(complex)])
        s = np.linalg.svd(M, compute_uv=False)
        if s[-1] <= rtol * scale:  # M is n x (n + m): n singular values
            bad.append(complex(lam))
    return bad


def weight_matrices(model: LinearModel, weights: EmergencyWeights) -> tuple[np.ndarray, np.ndarray]:
    """LQR weights of (4).

    Returns
    -------
    Q : ndarray, shape (n, n)
        ``diag(q_pos per position, q_vel per velocity, EXTRA_STATE_WEIGHT per further state)``.
    R : ndarray, shape (m, m)
        ``r I``.
    """
    q = np.full(model.n_states, EXTRA_STATE_WEIGHT)
    q[model.pos] = weights.q_pos
    q[model.vel] = weights.q_vel
    return np.diag(q), weights.r * np.eye(model.n_inputs)


def lqr_gain(model: LinearModel, weights: EmergencyWeights) -> np.ndarray:
    """Infinite-horizon discrete LQR gain of the emergency controller (4).

    ``K = (R + B' P B)^{-1} B' P A`` with P the stabilizing solution of the discrete algebraic
    Riccati equation ``P = A' P A - A' P B (R + B' P B)^{-1} B' P A + Q``.

    Parameters
    ----------
    model : LinearModel
        (A, B), shapes (n, n) and (n, m).
    weights : EmergencyWeights
        q_pos, q_vel, r (see :func:`weight_matrices`).

    Returns
    -------
    ndarray, shape (m, n)

    Raises
    ------
    NotStabilizableError
        If (A, B) fails the PBH test on a mode with ``|lambda| >= 1`` (checked before Riccati).
    RiccatiError
        If the solver fails or its gain does not stabilize (e.g. an unobservable marginal mode
        with zero weight).
    """
    bad = uncontrollable_modes(model.A, model.B)
    if bad:
        modes = ", ".join(f"{complex(z):.6g}" for z in bad)
        raise NotStabilizableError(
            f"model {model.name!r}: (A, B) is not stabilizable; uncontrollable modes with "
            f"|lambda| >= 1: {modes}"
        )
    Q, R = weight_matrices(model, weights)
    A, B = model.A, model.B
    try:
        P = solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise RiccatiError(f"model {model.name!r}: Riccati solver failed: {e}") from None
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    rho = float(np.max(np.abs(np.linalg.eigvals(A - B @ K))))
    if not np.all(np.isfinite(K)) or rho >= 1.0:
        raise RiccatiError(
            f"model {model.name!r}: LQR gain does not stabilize (spectral radius {rho:.6g})"
        )
    K.setflags(write=False)
    return K


@dataclass(frozen=True)
class EmergencyController:
    """The emergency stop g(x, r_e) = -K (x - r_e) of (4).

    Parameters
    ----------
    model : LinearModel
        (A, B), shapes (n, n), (n, m).
    K : ndarray, shape (m, n)
        State-feedback gain (from :func:`lqr_gain`).
    """

    model: LinearModel
    K: np.ndarray

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=float)
        if K.shape != (self.model.n_inputs, self.model.n_states):
            raise ValueError(
                f"K must have shape {(self.model.n_inputs, self.model.n_states)}, got {K.shape}"
            )
        K.setflags(write=False)
        object.__setattr__(self, "K", K)

    def reference(self, x: np.ndarray) -> np.ndarray:
        """Stop reference r_e = [x_pos; 0] of (4) for a manoeuvre starting at state x.

        Parameters
        ----------
        x : ndarray, shape (n,) (or (k, n))

        Returns
        -------
        ndarray, shape (n,) (or (k, n))
            Position of x, zero velocity and zero further states.
        """
        x = np.asarray(x, dtype=float)
        r = np.zeros(x.shape)
        r[..., self.model.pos] = x[..., self.model.pos]
        return r

    def u(self, x: np.ndarray, r_e: np.ndarray) -> np.ndarray:
        """Emergency input (4): ``-K (x - r_e)``; x, r_e shape (n,) -> (m,), or (k, n) -> (k, m)."""
        e = np.asarray(x, dtype=float) - np.asarray(r_e, dtype=float)
        return -(e @ self.K.T)

    @property
    def closed_loop_A(self) -> np.ndarray:
        """A - B K, shape (n, n): the error dynamics of (5)."""
        return self.model.A - self.model.B @ self.K

    @property
    def spectral_radius(self) -> float:
        """max |eig(A - B K)| (< 1)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.closed_loop_A))))

    def settling_steps(self, fraction: float = 0.02) -> int:
        """Steps until ``rho^k <= fraction`` with rho the closed-loop spectral radius."""
        rho = self.spectral_radius
        if rho <= 0.0:
            return 1
        return max(1, int(np.ceil(np.log(fraction) / np.log(rho))))

    def simulate(self, x0: np.ndarray, r_e: np.ndarray, steps: int) -> np.ndarray:
        """Closed loop (5) from x0 towards r_e.

        Parameters
        ----------
        x0, r_e : ndarray, shape (n,) (or (k, n) for k stops at once)
        steps : int

        Returns
        -------
        ndarray, shape (steps + 1, n) (or (steps + 1, k, n))
        """
        x = np.asarray(x0, dtype=float)
        r = np.asarray(r_e, dtype=float)
        # x+ = A x - B K (x - r_e) = (A - B K) x + B K r_e   (5)
        A_cl_T = self.closed_loop_A.T
        drive = r @ (self.model.B @ self.K).T
        out = np.empty((steps + 1,) + x.shape)
        out[0] = x
        for k in range(steps):
            x = x @ A_cl_T + drive
            out[k + 1] = x
        return out


def design_emergency(
    scenario: Scenario, weights: EmergencyWeights | None = None
) -> EmergencyController:
    """Emergency controller of a scenario: double integrator (1) for its period and axes.

    Parameters
    ----------
    scenario : Scenario
    weights : EmergencyWeights, optional
        Overrides ``scenario.emergency`` (used by tuning).
    """
    model = double_integrator(scenario.model.period_s, scenario.model.dimensions)
    K = lqr_gain(model, scenario.emergency if weights is None else weights)
    return EmergencyController(model, K)
