"""Fit EKF2's transient velocity under-read on real PX4 SIH flights (docs/notes/px4_ekf_drift.md).

    python3 -m tools.real_sitl.underread_fit OUT.png FLIGHT.npz...

Each FLIGHT.npz is ``tools.real_sitl.ekf_drift --npz`` of one flight. The law of
:mod:`companion.plant` (``nav_accel_underread_s``, ``nav_accel_underread_tau_s``): the north
error (reported - true velocity) is ``-K (g * a)``, ``a`` the true north acceleration and ``g``
the unit-area Erlang kernel of order 3 and scale tau. Fits K and tau to the mean time course
over the vehicle-flights (t0 - 30 .. t0 + 55 s; the mean averages out the velocity loop's
answer to the random error, which a per-flight fit also picks up), and per flight; prints both
and the RMS of model - measured over 2 s bins; plots the mean and the law for north and east.
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.optimize import least_squares

from tools.real_sitl.ekf_ensemble import load

ORDER = 3
DT = 0.05  # the npz grid


def response(v: np.ndarray, gain: float, tau: float, order: int = ORDER) -> np.ndarray:
    """``-gain (g * dv/dt)`` of velocities ``v`` (n, T) on the 0.05 s grid (cascaded lags)."""
    a = np.gradient(v, DT, axis=1)
    x = np.zeros((order, a.shape[0]))
    out = np.zeros_like(a)
    f = np.exp(-DT / tau)
    for j in range(a.shape[1]):
        u = a[:, j]
        for q in range(order):
            x[q] = f * x[q] + (1 - f) * u
            u = x[q]
        out[:, j] = -gain * u
    return out


def bins(t, e, lo=-30.0, hi=55.0, w=2.0):
    edges = np.arange(lo, hi + 1e-9, w)
    c = 0.5 * (edges[1:] + edges[:-1])
    sel = [(t >= a) & (t < b) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    mean = np.array([e[:, m].mean() for m in sel])
    se = np.array([e[:, m].mean(1).std() / np.sqrt(e.shape[0]) for m in sel])
    return c, mean, se, sel


def main(argv: list[str]) -> int:
    png, paths = argv[0], argv[1:]
    d = load(paths)
    t = d["t"]
    fit = (t >= -30) & (t < 55)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 10), sharex=True)
    for row, (ek, vk, lab) in enumerate(
        (("verr_n", "true_vx", "north"), ("verr_e", "true_vy", "east"))
    ):
        e, v = np.nan_to_num(d[ek]), np.nan_to_num(d[vk])
        em, vm = e.mean(0, keepdims=True), v.mean(0, keepdims=True)
        r = least_squares(
            lambda p, vm=vm, em=em: (response(vm, p[0], p[1])[0] - em[0])[fit],
            [1.0, 3.0],
            bounds=([0.0, 0.2], [20.0, 30.0]),
        )
        rf = least_squares(
            lambda p, v=v, e=e: (response(v, p[0], p[1])[:, fit] - e[:, fit]).ravel(),
            r.x,
            bounds=([0.0, 0.2], [20.0, 30.0]),
        )
        model = response(v, *r.x)
        c, bm, bse, sel = bins(t, e)
        pm = np.array([model[:, m].mean() for m in sel])
        r0, r1 = np.sqrt(np.mean(bm**2)), np.sqrt(np.mean((bm - pm) ** 2))
        vexp = 1 - np.mean((e[:, fit] - model[:, fit]) ** 2) / np.mean(e[:, fit] ** 2)
        print(
            f"{lab}: mean fit K = {r.x[0]:.3f} s, tau = {r.x[1]:.2f} s; per-flight fit K = "
            f"{rf.x[0]:.3f} s, tau = {rf.x[1]:.2f} s; 2 s bins: RMS of the measured mean {r0:.3f},"
            f" model - measured {r1:.3f} m/s (bin s.e. {np.sqrt(np.mean(bse**2)):.3f}); "
            f"per-flight variance explained {vexp:.3f} ({e.shape[0]} vehicle-flights)"
        )
        ax[row].errorbar(
            c,
            bm,
            yerr=2 * bse,
            fmt="o",
            ms=4,
            label=f"real PX4 SIH, mean of {e.shape[0]} vehicle-flights, 2 s bins, ±2 s.e.",
        )
        ax[row].plot(
            t,
            model.mean(0),
            "C3",
            lw=2,
            label=f"-{r.x[0]:.2f} s x (Erlang(3, {r.x[1]:.2f} s) * true accel), same flights",
        )
        ax[row].axhline(0, color="k", lw=0.5)
        ax[row].set_ylabel(f"{lab} error [m/s]")
        ax[row].set_title(f"{lab}: RMS of the mean {r0:.3f} -> {r1:.3f} m/s", fontsize=9)
        ax[row].grid(True)
        ax[row].legend(fontsize=8)
    ax[2].plot(t, d["true_vx"].mean(0), label="true north velocity, mean")
    ax[2].plot(t, d["true_vy"].mean(0), label="true east velocity, mean")
    ax[2].set_ylabel("[m/s]")
    ax[2].set_xlabel("t - t0 [s]")
    ax[2].set_xlim(-30, 55)
    ax[2].grid(True)
    ax[2].legend(fontsize=8)
    plt.tight_layout()
    plt.savefig(png, dpi=75)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
