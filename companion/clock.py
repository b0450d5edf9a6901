"""Time for the companion: the team clock (:class:`Clock`) and the autopilot's boot clock
(:class:`BootClock`).

The team clock is injected into the runtime: :class:`MonotonicClock` on hardware,
:class:`ScaledClock` for a SITL run faster than real time, :class:`ManualClock` for a re-run from
a tlog. ``now()`` is the team time base [s, UTC-like], shared by all companions of a launch.

:class:`BootClock` maps an autopilot's ``time_boot_ms`` onto the team clock. It owns no clock:
it is fed (boot time, team time) pairs, so that a re-run from a tlog reproduces it. It follows
the autopilot clock's rate as well as its offset (a simulator whose lockstep clock runs a few
per cent slow, a crystal off by ppm), and survives a reboot or a leap of ``time_boot_ms``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = [
    "BootClock",
    "BootClockParams",
    "Clock",
    "ManualClock",
    "MonotonicClock",
    "ScaledClock",
    "quantize_time",
]


def quantize_time(t: float) -> float:
    """Team time on the tlog's 4 us grid (the stamp's low 2 bits are the link id)."""
    return (int(round(t * 1e6)) & ~3) / 1e6


# ---------------------------------------------------------------------------------------------
# team clocks
# ---------------------------------------------------------------------------------------------
class Clock(Protocol):
    """Time source of the runtime: the team time base [s]."""

    def now(self) -> float:
        """Current team time [s]."""

    def sleep_until(self, t: float) -> None:
        """Block until ``now() >= t``."""

    def wall_s(self, dt: float) -> float:
        """Real seconds that ``dt`` clock seconds take (for bounded waits)."""


class ScaledClock:
    """``now = ref_utc + (monotonic - ref_mono) * speedup``.

    All processes of a launch pass the same ``ref_mono``/``ref_utc`` (CLOCK_MONOTONIC is shared
    by the processes of one machine), so they share one team time base.
    """

    def __init__(
        self,
        speedup: float = 1.0,
        ref_mono: float | None = None,
        ref_utc: float | None = None,
        *,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not speedup > 0 or not math.isfinite(speedup):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup}")
        self.speedup = float(speedup)
        self._mono = monotonic
        self._sleep = sleep
        self.ref_mono = monotonic() if ref_mono is None else float(ref_mono)
        self.ref_utc = time.time() if ref_utc is None else float(ref_utc)

    def now(self) -> float:
        return self.ref_utc + (self._mono() - self.ref_mono) * self.speedup

    def sleep_until(self, t: float) -> None:
        while True:
            rem = t - self.now()
            if rem <= 0:
                return
            self._sleep(self.wall_s(rem))

    def wall_s(self, dt: float) -> float:
        return max(0.0, dt) / self.speedup


class MonotonicClock(ScaledClock):
    """Real time: UTC at start plus monotonic elapsed time (never jumps with NTP)."""

    def __init__(self) -> None:
        super().__init__(1.0)


class ManualClock:
    """A clock set by its user (tlog re-run, unit tests): ``sleep_until`` jumps."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = float(t)

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, float(t))

    def wall_s(self, dt: float) -> float:
        return 0.0


# ---------------------------------------------------------------------------------------------
# the autopilot's boot clock
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BootClockParams:
    """Tuning of :class:`BootClock` (all in seconds of the respective clock).

    Attributes
    ----------
    bin_s : float
        Boot-time bins: each keeps its best point (least delayed sample, tightest TIMESYNC).
    window_s : float
        Boot-time span of the fit; longer averages more, shorter follows a changing rate sooner.
    jump_s : float
        A sample that arrives this long before the current mapping says it was measured, or
        ``rise_bins`` bins in a row whose best point sits this much after it, start a new clock.
    rise_s, rise_bins : float, int
        The offset rose (autopilot clock paused, e.g. a lockstep simulator stalled): when the best
        point of the last ``rise_bins`` bins all sit more than ``rise_s`` after the mapping, the
        older bins are dropped.
    max_rate : float
        The fitted rate error is clipped to +-this (0.2 = 20 %).
    timesync_max_rtt_s : float
        TIMESYNC round trips longer than this are ignored.
    """

    bin_s: float = 0.25
    window_s: float = 20.0
    jump_s: float = 0.5
    rise_s: float = 0.03
    rise_bins: int = 4
    max_rate: float = 0.2
    timesync_max_rtt_s: float = 0.5


class BootClock:
    """Team time of an autopilot's boot clock, with offset and rate (pure: values in).

    Two kinds of evidence, both as (boot time, team time) values:

    * :meth:`add_sample` - a message stamped ``boot_s`` (e.g. LOCAL_POSITION_NED's time_boot_ms)
      read at team time ``rx_s``. It was measured no later than read, so ``rx_s - boot_s`` is an
      upper bound of the offset; queueing only adds to it. The estimate is the lower envelope of
      those bounds: per bin the least delayed one, then the line through the lower convex hull of
      the bins that is tightest on average (the linear-programming skew estimate of
      Moon, Skelly and Towsley, INFOCOM 1999), which ignores delays however long.
    * :meth:`add_timesync` - a TIMESYNC answer: the autopilot read its clock (``remote_s``)
      between our request (``sent_s``) and the answer's arrival (``rx_s``). The midpoint of the
      tightest round trip of each bin, fitted by least squares with outlier rejection. Preferred
      when there are enough such points, since it has no latency bias.

    Jumps: ``boot_s`` going backwards (a reboot) or a sample that arrives clearly before the
    mapping says it was measured starts a new clock; a lasting rise of the offset drops the older
    bins (:class:`BootClockParams`).
    """

    def __init__(self, params: BootClockParams | None = None) -> None:
        self.p = params or BootClockParams()
        self.resets = 0
        self._reset()

    def _reset(self) -> None:
        # bin index -> (boot_s, offset bound) of its least delayed sample
        self._samples: deque[tuple[int, float, float]] = deque()
        # bin index -> (boot_s, offset midpoint, half round trip) of its tightest TIMESYNC
        self._syncs: deque[tuple[int, float, float, float]] = deque()
        self._last_boot = -math.inf
        self._fit: tuple[float, float, float] | None = None  # (boot_ref, offset at ref, rate)
        self._dirty = True

    # -- input ------------------------------------------------------------------------------
    def _check_backwards(self, boot_s: float) -> None:
        # a reboot (or a wrapped / reset clock); a smaller step back is a reordered message
        if boot_s < self._last_boot - 0.5:
            self.resets += 1
            self._reset()

    def add_sample(self, boot_s: float, rx_s: float) -> None:
        """A message stamped ``boot_s`` [s, autopilot] read at ``rx_s`` [s, team]."""
        if not (math.isfinite(boot_s) and math.isfinite(rx_s)):
            return
        self._check_backwards(boot_s)
        d = rx_s - boot_s
        if self._samples or self._syncs:
            off = self.offset_at(boot_s)
            if off is not None and d < off - self.p.jump_s:  # read long before it was measured
                self.resets += 1
                self._reset()
        self._last_boot = max(self._last_boot, boot_s)
        b = int(math.floor(boot_s / self.p.bin_s))
        q = self._samples
        if q and q[-1][0] == b:
            if d < q[-1][2]:
                q[-1] = (b, boot_s, d)
                self._dirty = True
        elif not q or b > q[-1][0]:
            q.append((b, boot_s, d))
            self._dirty = True
            self._trim(q, boot_s)
            self._check_rise()
        else:  # an older bin (out of order): lower it if this bound is tighter
            for i, (bi, _, di) in enumerate(q):
                if bi == b and d < di:
                    q[i] = (b, boot_s, d)
                    self._dirty = True

    def add_timesync(self, remote_s: float, sent_s: float, rx_s: float) -> None:
        """A TIMESYNC answer: the autopilot's clock read ``remote_s`` [s] between our request at
        ``sent_s`` and the answer's arrival at ``rx_s`` [s, team]."""
        if not all(math.isfinite(v) for v in (remote_s, sent_s, rx_s)):
            return
        rtt = rx_s - sent_s
        if not 0.0 <= rtt <= self.p.timesync_max_rtt_s:
            return
        self._check_backwards(remote_s)
        mid, half = 0.5 * (sent_s + rx_s) - remote_s, 0.5 * rtt
        off = self.offset_at(remote_s)
        if off is not None and abs(mid - off) > self.p.jump_s + half:
            self.resets += 1
            self._reset()
        self._last_boot = max(self._last_boot, remote_s)
        b = int(math.floor(remote_s / self.p.bin_s))
        q = self._syncs
        if q and q[-1][0] == b:
            if half < q[-1][3]:
                q[-1] = (b, remote_s, mid, half)
                self._dirty = True
        elif not q or b > q[-1][0]:
            q.append((b, remote_s, mid, half))
            self._dirty = True
            self._trim(q, remote_s)

    def _trim(self, q: deque, boot_s: float) -> None:
        while q and q[0][1] < boot_s - self.p.window_s:
            q.popleft()

    def _check_rise(self) -> None:
        """Drop the bins before a lasting rise of the offset (the autopilot clock paused)."""
        q, k = self._samples, self.p.rise_bins
        if len(q) <= k or self._timesync_usable():
            return
        old = list(q)[:-k]
        if old[-1][1] - old[0][1] < 2.0:  # no rate known yet: a steady drift looks like a rise
            return
        ref, off0, rate = self._fit_samples(old)
        recent = list(q)[-k:]
        if all(d > off0 + rate * (t - ref) + self.p.rise_s for _, t, d in recent):
            for _ in range(len(q) - k):
                q.popleft()
            self._dirty = True

    # -- the fit ----------------------------------------------------------------------------
    def _timesync_usable(self) -> bool:
        q = self._syncs
        return len(q) >= 3 and q[-1][1] - q[0][1] >= 1.0 and q[-1][1] >= self._last_boot - 5.0

    def _clip_rate(self, r: float) -> float:
        return max(-self.p.max_rate, min(self.p.max_rate, float(r)))

    def _fit_samples(self, pts: list) -> tuple[float, float, float]:
        """Lower-envelope line through the bins' bounds: (boot_ref, offset at ref, rate)."""
        t = [p[1] for p in pts]
        d = [p[2] for p in pts]
        ref = t[-1]
        if len(t) < 2 or t[-1] - t[0] < 1.0:
            return ref, min(d), 0.0
        hull: list[int] = []  # lower convex hull (monotone chain; plain floats: runs per sample)
        for i in range(len(t)):
            while len(hull) >= 2:
                a, b = hull[-2], hull[-1]
                if (t[b] - t[a]) * (d[i] - d[a]) - (d[b] - d[a]) * (t[i] - t[a]) <= 0:
                    hull.pop()
                else:
                    break
            hull.append(i)
        # the LP optimum (least total distance above the line, every bound above it) is the
        # hull edge over the points' mean time
        tm = sum(t) / len(t)
        rate = 0.0
        for a, b in zip(hull[:-1], hull[1:], strict=True):
            if t[a] <= tm <= t[b] and t[b] > t[a]:
                rate = (d[b] - d[a]) / (t[b] - t[a])
                break
        rate = self._clip_rate(rate)
        off = min(di - rate * (ti - ref) for ti, di in zip(t, d, strict=True))  # under all
        return ref, off, rate

    def _fit_syncs(self) -> tuple[float, float, float]:
        t = np.array([p[1] for p in self._syncs])
        m = np.array([p[2] for p in self._syncs])
        ref = float(t[-1])
        keep = np.ones(t.size, bool)
        rate, off = 0.0, float(np.median(m))
        for _ in range(3):
            if keep.sum() < 2:
                break
            A = np.vstack([np.ones(int(keep.sum())), t[keep] - ref]).T
            (off, rate), *_ = np.linalg.lstsq(A, m[keep], rcond=None)
            res = m - (off + rate * (t - ref))
            mad = float(np.median(np.abs(res[keep]))) * 1.4826
            new = np.abs(res) <= max(3.0 * mad, 2e-3)
            if np.array_equal(new, keep):
                break
            keep = new
        return ref, float(off), self._clip_rate(float(rate))

    def _update(self) -> None:
        if not self._dirty:
            return
        self._dirty = False
        if self._timesync_usable():
            self._fit = self._fit_syncs()
        elif self._samples:
            self._fit = self._fit_samples(list(self._samples))
        elif self._syncs:
            _, t, mid, _ = min(self._syncs, key=lambda p: p[3])
            self._fit = (t, mid, 0.0)
        else:
            self._fit = None

    # -- output -----------------------------------------------------------------------------
    def offset_at(self, boot_s: float) -> float | None:
        """Team time minus boot time at ``boot_s`` [s] (None before any evidence)."""
        self._update()
        if self._fit is None:
            return None
        ref, off, rate = self._fit
        return off + rate * (boot_s - ref)

    def to_team(self, boot_s: float) -> float | None:
        """Team time [s] at which the autopilot's clock read ``boot_s`` (None if unknown)."""
        off = self.offset_at(boot_s)
        return None if off is None else boot_s + off

    @property
    def rate(self) -> float:
        """Fitted d(team - boot)/d(boot): +0.05 = the autopilot clock runs about 5 % slow."""
        self._update()
        return 0.0 if self._fit is None else self._fit[2]

    @property
    def using_timesync(self) -> bool:
        """True while the mapping comes from TIMESYNC round trips."""
        return self._timesync_usable()
