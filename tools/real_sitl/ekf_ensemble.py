"""Ensemble of EKF2's velocity error over real PX4 SIH flights (docs/notes/px4_ekf_drift.md).

    python3 tools/real_sitl/ekf_ensemble.py OUT.png FLIGHT.npz...

Each FLIGHT.npz is ``tools.real_sitl.ekf_drift --npz`` of one flight (three vehicles). Prints the
mean, its standard error and the RMS over vehicle-flights of the north and east error
(reported - true velocity) per window of time since t0, and of the drift of the reported
position from the integral of the reported velocity since t0; plots the mean time course.
"""

from __future__ import annotations

import sys

import numpy as np

WINDOWS = (
    (-10, -5),
    (-5, 0),
    (0, 2),
    (2, 4),
    (4, 6),
    (6, 8),
    (8, 12),
    (12, 16),
    (16, 20),
    (20, 30),
)


def load(paths: list[str]) -> dict[str, np.ndarray]:
    """Stack every vehicle-flight's series on the common grid: key -> (n_flights, n_t)."""
    rows: dict[str, list[np.ndarray]] = {}
    t = None
    for p in paths:
        d = np.load(p)
        for i in (1, 2, 3):
            if f"v{i}_t" not in d:
                continue
            tt = d[f"v{i}_t"]
            t = tt if t is None else t
            for k in (
                "verr_n",
                "verr_e",
                "true_vx",
                "true_vy",
                "est_x",
                "est_vx",
                "est_y",
                "est_vy",
            ):
                rows.setdefault(k, []).append(np.interp(t, tt, d[f"v{i}_{k}"]))
    out = {k: np.array(v) for k, v in rows.items()}
    out["t"] = t
    return out


def drift(e: dict, axis: str = "x") -> np.ndarray:
    """Reported position minus (its value at t0 + the integral of the reported velocity)."""
    t = e["t"]
    i0 = int(np.argmin(np.abs(t)))
    v = e[f"est_v{axis}"]
    dt = np.diff(t).mean()
    integ = np.cumsum(v, axis=1) * dt
    integ -= integ[:, [i0]]
    return e[f"est_{axis}"] - e[f"est_{axis}"][:, [i0]] - integ


def main(argv: list[str]) -> int:
    png, paths = argv[0], argv[1:]
    e = load(paths)
    t = e["t"]
    n = e["verr_n"].shape[0]
    dn = drift(e, "x")
    print(f"{n} vehicle-flights from {len(paths)} flights")
    print("window      north mean (se) rms     east mean (se) rms      true vN   drift N at end")
    for w0, w1 in WINDOWS:
        m = (t >= w0) & (t < w1)
        vn = np.nanmean(e["verr_n"][:, m], axis=1)
        ve = np.nanmean(e["verr_e"][:, m], axis=1)
        rn = np.sqrt(np.nanmean(e["verr_n"][:, m] ** 2))
        re = np.sqrt(np.nanmean(e["verr_e"][:, m] ** 2))
        j = np.flatnonzero(m)[-1]
        print(
            f"{w0:4d}..{w1:<4d}  {vn.mean():+.3f} ({vn.std(ddof=1) / np.sqrt(n):.3f}) {rn:.3f}"
            f"    {ve.mean():+.3f} ({ve.std(ddof=1) / np.sqrt(n):.3f}) {re:.3f}"
            f"    {np.nanmean(e['true_vx'][:, m]):+.2f}    {np.nanmean(dn[:, j]):+.2f}"
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for k, lab in (("verr_n", "north"), ("verr_e", "east")):
        mu = np.nanmean(e[k], axis=0)
        se = np.nanstd(e[k], axis=0) / np.sqrt(n)
        ax[0].plot(t, mu, label=f"{lab} error, mean of {n}")
        ax[0].fill_between(t, mu - 2 * se, mu + 2 * se, alpha=0.25)
    ax[0].axhline(0, color="k", lw=0.5)
    ax[0].set_ylabel("EKF2 - SIH truth [m/s]")
    ax[0].legend()
    ax[1].plot(t, np.nanmean(e["true_vx"], axis=0), label="true north velocity, mean")
    ax[1].plot(t, np.nanmean(e["true_vy"], axis=0), label="true east velocity, mean")
    ax[1].set_ylabel("[m/s]")
    ax[1].set_xlabel("t - t0 [s]")
    ax[1].legend()
    for a in ax:
        a.grid(True)
        a.set_xlim(-30, 40)
    plt.tight_layout()
    plt.savefig(png, dpi=80)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
