"""The status file of a companion (:class:`RuntimeStatus`, a base of
:class:`companion.runtime.CompanionRuntime`): phase, readiness, step and lateness statistics,
keep-alive, boot clock, peers and link counters as one JSON object, rewritten atomically
(``os.replace``) at every phase change and milestone (``formation launch`` and the benchmarks
read it).
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field

import numpy as np

__all__ = ["RuntimeStatus"]

_HEAVY_MODULES = ("cvxpy", "matplotlib", "tqdm", "hypothesis", "pytest")


def _vm_rss_kb() -> int | None:
    try:
        with open(f"/proc/{os.getpid()}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


@dataclass
class _Stats:
    late_ms: list[float] = field(default_factory=list)
    first_heartbeat_wall: float | None = None
    first_setpoint_wall: float | None = None
    steps: int = 0
    late_commands: int = 0  # commands sent after their state time (the solve ran late)
    exit_reason: str = ""


class RuntimeStatus:
    """:meth:`status` and :meth:`write_status` of :class:`CompanionRuntime` (its ``stats``,
    ``ap``, ``core``, ``keeper``, links and ``o.status_path``)."""

    def status(self) -> dict:
        lat = np.array(self.stats.late_ms) if self.stats.late_ms else np.zeros(0)
        c = self.ap.counters()
        fs = None
        if self.stats.first_setpoint_wall is not None and self.stats.first_heartbeat_wall:
            fs = self.stats.first_setpoint_wall - self.stats.first_heartbeat_wall
        return {
            "vehicle": self.id,
            "pid": os.getpid(),
            "phase": self.phase.value,
            "ready": self.ready,
            "exit_reason": self.stats.exit_reason,
            "t0_s": self.t0,
            "steps": self.stats.steps,
            "late_commands": self.stats.late_commands,
            "lead_s": self.lead_s,
            "late_ms": {
                "p50": float(np.percentile(lat, 50)) if lat.size else None,
                "p99": float(np.percentile(lat, 99)) if lat.size else None,
                "max": float(lat.max()) if lat.size else None,
            },
            "first_setpoint_after_heartbeat_s": fs,
            "bad_state_steps": self.core.bad_state_steps,
            "setpoint_mode": self.setpoint_mode,
            "keepalive": {
                "sends": self.keeper.sends,
                "brakes": self.keeper.brakes,
                "errors": self.keeper.errors,
                "realtime": self.keeper.realtime,
                "max_gap_s": self.keeper.p.max_gap_s,
            },
            "priority": self.priority,
            "boot_clock": {
                "rate": self.core.boot_clock.rate,
                "timesync": self.core.boot_clock.using_timesync,
                "resets": self.core.boot_clock.resets,
            },
            "velocity_projections": self.core.velocity_projections,
            "heavy_modules": sorted(m for m in _HEAVY_MODULES if m in sys.modules),
            "vm_rss_kb": _vm_rss_kb(),
            "autopilot": c.__dict__,
            "team_link": self.team_link.counters().__dict__,
            "autopilot_link": self.ap_link.counters().__dict__,
            "peers": self.core.peers.counters().counts,
            "stale_transitions": self.core.peers.counters().stale_transitions,
            "scheme": {r.value: n for r, n in self.core.scheme.counters.items()},
        }

    def write_status(self) -> None:
        if not self.o.status_path:
            return
        tmp = self.o.status_path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(self.status(), fh)
        os.replace(tmp, self.o.status_path)

    def write_status_ready(self) -> None:
        self.ready = True
        self._note("ready")
        self.write_status()
        print(f"companion {self.id}: ready", flush=True)
