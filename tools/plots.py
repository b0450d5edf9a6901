"""Plots shared by ``formation sim`` and ``formation report`` (matplotlib, Agg backend).

Imported only by operator tools, never on the flight path.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402


def plot_trajectories(run, path: Path) -> None:
    """Top view (east right, north up) of every vehicle's path, obstacles, final slots, and the
    places where vehicles were in emergency (red)."""
    s = run.scenario
    fig, ax = plt.subplots(figsize=(8, 8))
    for ob in s.obstacles:
        ax.add_patch(
            Rectangle(
                (ob.min_m[1], ob.min_m[0]),
                ob.max_m[1] - ob.min_m[1],
                ob.max_m[0] - ob.min_m[0],
                color="0.4",
                alpha=0.6,
            )
        )
    colors = plt.cm.tab10(np.arange(s.n_vehicles) % 10)
    for k, vid in enumerate(run.ids):
        p = run.fine_pos_m[:, k]
        ax.plot(p[:, 1], p[:, 0], color=colors[k], lw=1.2, label=f"UAV {vid}")
        ax.plot(p[0, 1], p[0, 0], "o", color=colors[k])
        em = run.mode[:, k] == 1
        if em.any():
            ax.plot(run.pos_m[em, k, 1], run.pos_m[em, k, 0], "x", color="red", ms=4)
    t_end = run.t_s[-1] if len(run.t_s) else 0.0
    ref = s.formation.reference_at(t_end)
    slots = ref[None, :] + s.formation.slots_m
    ax.plot(slots[:, 1], slots[:, 0], "k+", ms=10, label="slots at end")
    hw = run.design.zone.half_width_m
    for k in range(s.n_vehicles):
        p = run.pos_m[-1, k]
        ax.add_patch(
            Rectangle(
                (p[1] - hw, p[0] - hw), 2 * hw, 2 * hw, fill=False, ec=colors[k], ls=":", lw=0.8
            )
        )
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"{s.name}: trajectories (x = emergency, dotted = protection zones at end)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
