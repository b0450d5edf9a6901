"""Team-link radio for SITL runs: a UDP hub on 127.0.0.1 that relays every datagram from one
vehicle's port to every other vehicle (like a broadcast mesh radio), with a loss and latency
model and fault control.

Vehicle row i talks to ``127.0.0.1:base+i`` (``udpout:`` in the companion). A datagram arriving on
port i from address A makes A a member of port i; it is forwarded to every member of the other
ports, each copy independently lost with probability ``loss`` and delivered ``delay_s`` (scaled
by the clock speed-up) later. Control: JSON datagrams on ``control_port`` (loopback):
``{"loss": 0.2, "delay_s": 0.1}``, ``{"silence": [2]}`` (drop everything from row 2),
``{"silence": []}``. ``python -m tools.radio --vehicles N --base-port P [--control-port C]``.
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import selectors
import signal
import socket
import sys
import time

import numpy as np

log = logging.getLogger(__name__)

HOST = "127.0.0.1"


class RadioHub:
    """The relay (single-threaded; :meth:`run` until :meth:`stop`)."""

    def __init__(
        self,
        n: int,
        base_port: int,
        *,
        loss: float = 0.0,
        delay_s: float = 0.0,
        speedup: float = 1.0,
        seed: int = 0,
        control_port: int | None = None,
    ) -> None:
        self.n = n
        self.loss = float(loss)
        self.delay_s = float(delay_s)
        self.speedup = float(speedup)
        self.rng = np.random.default_rng(seed)
        self.silenced: set[int] = set()
        self.sel = selectors.DefaultSelector()
        self.socks: list[socket.socket] = []
        self.members: list[set[tuple]] = [set() for _ in range(n)]
        self.queue: list[tuple[float, int, int, bytes, tuple]] = []
        self._seq = 0
        self.counts = {"rx": 0, "tx": 0, "lost": 0, "silenced": 0}
        self._running = True
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((HOST, base_port + i))
            s.setblocking(False)
            self.socks.append(s)
            self.sel.register(s, selectors.EVENT_READ, i)
        self.ctrl = None
        if control_port is not None:
            self.ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.ctrl.bind((HOST, control_port))
            self.ctrl.setblocking(False)
            self.sel.register(self.ctrl, selectors.EVENT_READ, -1)

    def stop(self) -> None:
        self._running = False

    def _control(self, data: bytes) -> None:
        try:
            cmd = json.loads(data.decode())
        except (ValueError, UnicodeDecodeError):
            return
        if "loss" in cmd:
            self.loss = float(cmd["loss"])
        if "delay_s" in cmd:
            self.delay_s = float(cmd["delay_s"])
        if "silence" in cmd:
            self.silenced = {int(i) for i in cmd["silence"]}
        log.warning(
            "radio: loss %.2f delay %.3f s silenced rows %s",
            self.loss,
            self.delay_s,
            sorted(self.silenced),
        )

    def _relay(self, i: int, data: bytes) -> None:
        self.counts["rx"] += 1
        if i in self.silenced:
            self.counts["silenced"] += 1
            return
        now = time.monotonic()
        for j in range(self.n):
            if j == i:
                continue
            for addr in self.members[j]:
                if self.loss > 0 and self.rng.random() < self.loss:
                    self.counts["lost"] += 1
                    continue
                if self.delay_s > 0:
                    self._seq += 1
                    heapq.heappush(
                        self.queue, (now + self.delay_s / self.speedup, self._seq, j, data, addr)
                    )
                else:
                    self._send(j, data, addr)

    def _send(self, j: int, data: bytes, addr: tuple) -> None:
        try:
            self.socks[j].sendto(data, addr)
            self.counts["tx"] += 1
        except OSError:
            pass

    def run(self, duration_s: float | None = None) -> None:
        end = None if duration_s is None else time.monotonic() + duration_s
        while self._running and (end is None or time.monotonic() < end):
            now = time.monotonic()
            while self.queue and self.queue[0][0] <= now:
                _, _, j, data, addr = heapq.heappop(self.queue)
                self._send(j, data, addr)
            timeout = 0.05 if not self.queue else max(0.0, min(0.05, self.queue[0][0] - now))
            for key, _ in self.sel.select(timeout):
                i = key.data
                for _ in range(256):
                    try:
                        data, addr = key.fileobj.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    if i < 0:
                        self._control(data)
                        continue
                    self.members[i].add(addr)
                    self._relay(i, data)

    def close(self) -> None:
        for s in self.socks + ([self.ctrl] if self.ctrl else []):
            s.close()
        self.sel.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.radio", description=__doc__.split("\n")[0])
    p.add_argument("--vehicles", type=int, required=True)
    p.add_argument("--base-port", type=int, default=14640)
    p.add_argument("--control-port", type=int, default=None)
    p.add_argument("--loss", type=float, default=0.0)
    p.add_argument("--delay", type=float, default=0.0, help="latency [clock s]")
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s radio %(message)s")
    hub = RadioHub(
        a.vehicles,
        a.base_port,
        loss=a.loss,
        delay_s=a.delay,
        speedup=a.speedup,
        seed=a.seed,
        control_port=a.control_port,
    )
    signal.signal(signal.SIGTERM, lambda *_: hub.stop())
    signal.signal(signal.SIGINT, lambda *_: hub.stop())
    print("radio: ready", flush=True)
    try:
        hub.run()
    finally:
        hub.close()
        print(f"radio: stopped {hub.counts}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
