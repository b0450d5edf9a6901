"""The SITL world: N emulated vehicles in one process, one clock, one UDP socket per vehicle.

Clock: :meth:`World.step` advances lockstep time (tests, launchers); :meth:`World.run` runs real
time, a fixed speed-up, or as fast as possible (``speedup=math.inf``). Each physics tick:
receive -> autopilot logic -> physics -> telemetry due -> delayed packets released.

Endpoints (see sitl/README.md): vehicle i (0-based) has a well-known port, ``base + i`` in the
PX4-like scheme (base 14540) or ``base + 10 i`` in the ArduPilot-like scheme (base 5760).
``link="udpout"`` (default, like PX4's onboard link): the emulator sends to 127.0.0.1:port from
its own socket and also answers any other address that talks to that socket. ``link="udpin"``:
the emulator listens on the port and answers whoever sends to it.

Only 127.0.0.1 is ever used. Fault injection: :meth:`set_packet_faults` (drop probability,
delay), :meth:`freeze`, :meth:`kill`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.config import Scenario
from companion.plant import PlantParams, preset
from mavlink_bridge.geo import GeoOrigin

from .autopilot import ARDUPILOT, FLAVOURS, PX4, Autopilot
from .vehicle import GRAVITY_M_S2, Fleet, PhysicsParams

__all__ = [
    "World",
    "Endpoint",
    "PacketFaults",
    "DEFAULT_BASE_PORT",
    "DEFAULT_TAU_S",
    "FLAVOUR_PLANT",
    "physics_for",
]

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
LINKS = ("udpout", "udpin", "tcp")
DEFAULT_BASE_PORT = {PX4: 14540, ARDUPILOT: 5760}
PORT_STRIDE = {PX4: 1, ARDUPILOT: 10}
DEFAULT_TAU_S = 0.1  # used when the config's inner_loop_tau_s is 0 (an ideal plant)
ACCEL_LIMIT_XY = {PX4: GRAVITY_M_S2 * math.tan(math.radians(45.0)), ARDUPILOT: 5.66}
PEER_EXPIRY_S = 10.0  # wall seconds of silence after which a learned peer is forgotten
TCP_MAX_BACKLOG = 1 << 20  # bytes buffered for a slow TCP client before dropping its stream


@dataclass(frozen=True)
class Endpoint:
    """Where a client finds vehicle ``sysid``.

    ``port`` is the well-known port: for ``link == "udpout"`` the emulator sends there (the
    client listens on it); for ``"udpin"`` the emulator listens there. ``local_port`` is the
    emulator's own socket (a second client may send to it and is then answered too).
    """

    sysid: int
    index: int
    flavour: str
    link: str
    port: int
    local_port: int

    @property
    def pymavlink_url(self) -> str:
        """URL for ``mavutil.mavlink_connection``."""
        kind = {"udpout": "udpin", "udpin": "udpout", "tcp": "tcp"}[self.link]
        return f"{kind}:{HOST}:{self.port}"

    @property
    def mavsdk_url(self) -> str:
        """URL for MAVSDK 4.x ``add_any_connection``."""
        kind = {"udpout": "udpin", "udpin": "udpout", "tcp": "tcpout"}[self.link]
        return f"{kind}://{HOST}:{self.port}"

    @property
    def mavproxy_master(self) -> str:
        """``--master=`` value for MAVProxy."""
        kind = {"udpout": "udp", "udpin": "udpout", "tcp": "tcp"}[self.link]
        return f"{kind}:{HOST}:{self.port}"

    @property
    def monitor_url(self) -> str:
        """pymavlink URL of a second link that talks to the emulator's own socket."""
        if self.link == "tcp":
            return f"tcp:{HOST}:{self.port}"
        return f"udpout:{HOST}:{self.local_port}"


@dataclass
class PacketFaults:
    """Outgoing-packet faults of one vehicle."""

    drop_prob: float = 0.0
    delay_s: float = 0.0  # simulated seconds
    dropped: int = 0
    delayed: int = 0


class _Link:
    """One vehicle's UDP socket, destinations and outgoing faults."""

    def __init__(self, link: str, port: int):
        self.link = link
        self.port = port
        self.conns: dict[socket.socket, list] = {}  # tcp: connection -> [parser, out buffer]
        if link == "tcp":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((HOST, port))
            self.sock.listen(4)
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if link == "tcp":
            self.remote = None
        elif link == "udpin":
            self.sock.bind((HOST, port))
            self.remote = None
        else:
            self.sock.bind((HOST, 0))
            self.remote = (HOST, port)
        self.sock.setblocking(False)
        self.local_port = self.sock.getsockname()[1]
        self.peers: dict[tuple, float] = {}
        self.dests: list[tuple] = [self.remote] if self.remote else []
        self.faults = PacketFaults()
        self.queue: deque = deque()
        self.closed = False
        self.send_errors = 0

    def learn(self, addr: tuple, wall: float) -> None:
        if addr == self.remote:
            return
        if addr not in self.peers:
            self.peers[addr] = wall
            self._update_dests()
            log.info("udp %d: new peer %s:%d", self.local_port, *addr)
        else:
            self.peers[addr] = wall

    def expire(self, wall: float) -> None:
        old = [a for a, t in self.peers.items() if wall - t > PEER_EXPIRY_S]
        for a in old:
            del self.peers[a]
        if old:
            self._update_dests()

    def _update_dests(self) -> None:
        self.dests = ([self.remote] if self.remote else []) + list(self.peers)

    def transmit(self, data: bytes) -> None:
        if self.closed:
            return
        if self.conns:
            for conn in list(self.conns):
                self._tcp_send(conn, data)
        for d in self.dests:
            try:
                self.sock.sendto(data, d)
            except OSError:
                self.send_errors += 1

    def _tcp_send(self, conn: socket.socket, data: bytes) -> None:
        entry = self.conns.get(conn)
        if entry is None:
            return
        out = entry[1]
        out += data
        try:
            sent = conn.send(out)
            del out[:sent]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.drop_conn(conn)
            return
        if len(out) > TCP_MAX_BACKLOG:  # a client that does not read: stop buffering for it
            self.send_errors += 1
            del out[:]

    def drop_conn(self, conn: socket.socket) -> None:
        if self.conns.pop(conn, None) is not None:
            self.on_drop(conn)
            conn.close()

    def on_drop(self, conn: socket.socket) -> None:  # replaced by the world
        pass

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            for conn in list(self.conns):
                self.drop_conn(conn)
            self.sock.close()


FLAVOUR_PLANT = {PX4: "px4-sih-accel", ARDUPILOT: "arducopter-4.5"}  # default fidelity presets


def physics_for(
    scenario: Scenario,
    flavour: str,
    tau_s: float | None = None,
    dt_s: float = 0.01,
    plant: PlantParams | str | None = None,
) -> PhysicsParams:
    """Physics parameters for ``scenario`` and the flavour.

    ``plant`` (a PlantParams or a preset name of :data:`companion.plant.PRESETS`) is the truth;
    by default the flavour's identified stack (:data:`FLAVOUR_PLANT`: ArduCopter 4.5 / PX4 SIH),
    unless ``tau_s`` is given: then the legacy plant (a first-order lag ``tau_s``, the emulator as
    it was). The scenario's ``[sim]`` noise and gust are added to a preset that has none (a white
    gust held for one control period, as the in-process sim draws it).
    """
    s = scenario.sim
    if plant is None and tau_s is not None:
        return PhysicsParams(
            dt_s=dt_s,
            tau_s=float(tau_s),
            accel_limit_xy_m_s2=ACCEL_LIMIT_XY[flavour],
            wind_gust_m_s2=s.wind_gust_m_s2,
            position_noise_m=s.position_noise_m,
            velocity_noise_m_s=s.velocity_noise_m_s,
            seed=s.seed,
        )
    if plant is None:
        plant = FLAVOUR_PLANT[flavour]
    pp = preset(plant) if isinstance(plant, str) else plant
    extra = {}
    if pp.position_noise_m == 0 and pp.velocity_noise_m_s == 0:
        extra.update(position_noise_m=s.position_noise_m, velocity_noise_m_s=s.velocity_noise_m_s)
    if pp.wind_gust_m_s2 == 0 and s.wind_gust_m_s2 > 0:
        extra.update(wind_gust_m_s2=s.wind_gust_m_s2, wind_tau_s=0.0)
    if extra:
        pp = dataclasses.replace(pp, **extra)
    return PhysicsParams(
        dt_s=dt_s,
        tau_s=pp.tau_s,
        accel_limit_xy_m_s2=min(pp.accel_limit_m_s2, 1e9),
        seed=s.seed,
        plant=pp,
        gust_hold_s=scenario.model.period_s,
    )


class World:
    """N vehicles of a scenario behind emulated autopilots.

    Parameters
    ----------
    scenario : the config; vehicle k gets sysid ``scenario.vehicles[k].id``.
    flavour : "px4" or "ardupilot".
    scheme : port scheme "px4" (base + i) or "ardupilot" (base + 10 i); default = flavour.
    link : "udpout" (emulator sends to the port) or "udpin" (emulator listens on it).
    base_port : default 14540 (px4 scheme) or 5760 (ardupilot scheme).
    n_vehicles : use only the first n vehicles of the scenario.
    physics : PhysicsParams (default :func:`physics_for`); ``tau_s`` overrides its lag only.
    plant : PlantParams or preset name for :func:`physics_for` (ignored with ``physics``).
    airborne : start in the air at the config position and velocity, armed, cruising at that
        velocity until a client takes over (launcher convenience); default: landed at the
        take-off point, disarmed.
    home_alt_offset_m : the ground under every take-off point (home) this much above the team
        frame's origin altitude (uneven ground, a GPS altitude offset); default 0.
    """

    def __init__(
        self,
        scenario: Scenario,
        flavour: str = PX4,
        *,
        scheme: str | None = None,
        link: str = "udpout",
        base_port: int | None = None,
        n_vehicles: int | None = None,
        physics: PhysicsParams | None = None,
        tau_s: float | None = None,
        airborne: bool = False,
        plant: PlantParams | str | None = None,
        home_alt_offset_m: float = 0.0,
    ):
        if flavour not in FLAVOURS:
            raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")
        scheme = scheme or flavour
        if scheme not in FLAVOURS:
            raise ValueError(f"scheme must be one of {FLAVOURS}, got {scheme!r}")
        if link not in LINKS:
            raise ValueError(f"link must be one of {LINKS}, got {link!r}")
        self.scenario = scenario
        self.flavour = flavour
        vehicles = scenario.vehicles[: n_vehicles or len(scenario.vehicles)]
        n = len(vehicles)
        self.physics = physics or physics_for(scenario, flavour, tau_s, plant=plant)
        if physics is not None and tau_s is not None:
            self.physics = PhysicsParams(**{**physics.__dict__, "tau_s": tau_s})
        self.dt_s = self.physics.dt_s
        tf = scenario.team_frame
        self.team_origin = GeoOrigin(tf.lat_deg, tf.lon_deg, tf.alt_m)
        p0 = np.zeros((n, 3))
        v0 = np.zeros((n, 3))
        self.origins: list[GeoOrigin] = []
        for k, vc in enumerate(vehicles):
            lat, lon, alt = self.team_origin.to_geodetic(
                np.array([vc.position_m[0], vc.position_m[1], 0.0])
            )
            self.origins.append(GeoOrigin(lat, lon, alt + float(home_alt_offset_m)))
            if airborne:
                p0[k, 2] = min(float(vc.position_m[2]), -0.5)
                v0[k] = vc.velocity_m_s
        self.fleet = Fleet(n, self.physics, p0, v0)
        base = DEFAULT_BASE_PORT[scheme] if base_port is None else int(base_port)
        self._sel = selectors.DefaultSelector()
        self.links: list[_Link] = []
        self.autopilots: list[Autopilot] = []
        self.endpoints: list[Endpoint] = []
        self._drop_rng = np.random.default_rng(self.physics.seed + 7919)
        try:
            for k, vc in enumerate(vehicles):
                port = base + PORT_STRIDE[scheme] * k
                ln = _Link(link, port)
                ln.on_drop = self._unregister
                self.links.append(ln)
                kind = "listen" if link == "tcp" else "udp"
                self._sel.register(ln.sock, selectors.EVENT_READ, (k, kind))
                ap = Autopilot(flavour, vc.id, k, self.fleet, self.origins[k], self._sender(k))
                self.autopilots.append(ap)
                self.endpoints.append(Endpoint(vc.id, k, flavour, link, port, ln.local_port))
        except OSError:
            self.close()
            raise
        self._tick_count = 0
        self.killed = [False] * n
        self.overruns = 0
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ access
    @property
    def time_s(self) -> float:
        """Simulated time since start [s]."""
        return self._tick_count * self.dt_s

    @property
    def n(self) -> int:
        return self.fleet.n

    def index_of(self, sysid: int) -> int:
        for k, ep in enumerate(self.endpoints):
            if ep.sysid == sysid:
                return k
        raise KeyError(f"no vehicle with sysid {sysid}")

    def autopilot(self, sysid: int) -> Autopilot:
        return self.autopilots[self.index_of(sysid)]

    def state(self, sysid: int) -> tuple[np.ndarray, np.ndarray]:
        """True local (p, v) of vehicle ``sysid`` [m, m/s, NED], shapes (3,)."""
        k = self.index_of(sysid)
        return self.fleet.p[k].copy(), self.fleet.v[k].copy()

    # ------------------------------------------------------------------ faults
    def set_packet_faults(self, sysid: int, drop_prob: float = 0.0, delay_s: float = 0.0) -> None:
        """Drop outgoing packets of ``sysid`` with ``drop_prob``; delay the rest by ``delay_s``."""
        if not (0.0 <= drop_prob <= 1.0) or delay_s < 0:
            raise ValueError("drop_prob must be in [0, 1] and delay_s >= 0")
        f = self.links[self.index_of(sysid)].faults
        f.drop_prob, f.delay_s = float(drop_prob), float(delay_s)

    def freeze(self, sysid: int, frozen: bool = True) -> None:
        """Stop (or resume) physics, telemetry and command handling of ``sysid``."""
        self.fleet.frozen[self.index_of(sysid)] = bool(frozen)

    def kill(self, sysid: int) -> None:
        """Close the vehicle's socket and stop it for good."""
        k = self.index_of(sysid)
        if self.killed[k]:
            return
        self.killed[k] = True
        self.fleet.frozen[k] = True
        self._unregister(self.links[k].sock)
        self.links[k].close()

    # ------------------------------------------------------------------ clock
    def _sender(self, k: int):
        def send(data: bytes) -> None:
            ln = self.links[k]
            if ln.closed:
                return
            f = ln.faults
            if f.drop_prob > 0 and self._drop_rng.random() < f.drop_prob:
                f.dropped += 1
                return
            if f.delay_s > 0:
                f.delayed += 1
                ln.queue.append((self.time_s + f.delay_s, data))
                return
            ln.transmit(data)

        return send

    def _unregister(self, sock: socket.socket) -> None:
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass

    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle the input received (waiting up to ``timeout_s``); returns the reads done."""
        count = 0
        events = self._sel.select(timeout_s)
        if not events:
            return 0
        wall = time.monotonic()
        now = self.time_s
        for key, _ in events:
            k, kind = key.data
            ln = self.links[k]
            if ln.closed:
                continue
            if kind == "listen":
                try:
                    conn, addr = ln.sock.accept()
                except OSError:
                    continue
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                ln.conns[conn] = [self.autopilots[k].new_parser(), bytearray()]
                self._sel.register(conn, selectors.EVENT_READ, (k, conn))
                log.info("tcp %d: client %s:%d connected", ln.port, *addr)
                continue
            if kind != "udp":  # a TCP connection
                conn = kind
                try:
                    data = conn.recv(65536)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if not data:
                    ln.drop_conn(conn)
                    continue
                count += 1
                if not self.fleet.frozen[k]:
                    self.autopilots[k].handle_stream(data, now, ln.conns[conn][0])
                continue
            for _ in range(256):
                try:
                    data, addr = ln.sock.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                count += 1
                if self.fleet.frozen[k]:
                    continue
                ln.learn(addr, wall)
                self.autopilots[k].handle_datagram(data, now)
        return count

    def _tick(self) -> None:
        self.poll(0.0)
        now = self.time_s
        aps = self.autopilots
        for ap in aps:
            ap.update(now)
        self.fleet.step()
        self._tick_count += 1
        now = self.time_s
        frozen = self.fleet.frozen
        for k, ap in enumerate(aps):
            if not frozen[k]:
                ap.send_due(now)
            ln = self.links[k]
            q = ln.queue
            while q and q[0][0] <= now + 1e-9:
                ln.transmit(q.popleft()[1])

    def step(self, duration_s: float) -> None:
        """Lockstep: advance simulated time by ``duration_s`` (rounded to whole physics ticks)."""
        for _ in range(max(0, int(round(duration_s / self.dt_s)))):
            self._tick()

    def run(
        self,
        speedup: float = 1.0,
        duration_s: float | None = None,
        stop: threading.Event | None = None,
        status_path: str | None = None,
        status_period_s: float = 0.5,
    ) -> None:
        """Run against the wall clock at ``speedup`` (math.inf = as fast as possible) until
        ``stop`` is set or ``duration_s`` of simulated time has passed."""
        if not speedup > 0:
            raise ValueError("speedup must be > 0")
        end = math.inf if duration_s is None else self.time_s + duration_s
        wall0 = time.monotonic()
        t0 = self.time_s
        next_status = wall0
        next_expire = wall0 + 1.0
        dt = self.dt_s
        while (stop is None or not stop.is_set()) and self.time_s < end - 1e-9:
            wall = time.monotonic()
            if status_path and wall >= next_status:
                self.write_status(status_path)
                next_status = wall + status_period_s
            if wall >= next_expire:
                for ln in self.links:
                    ln.expire(wall)
                next_expire = wall + 1.0
            if math.isinf(speedup):
                self._tick()
                continue
            target = t0 + (wall - wall0) * speedup
            if self.time_s + dt <= target + 1e-12:
                self._tick()
                if target - self.time_s > speedup * 0.5:  # more than 0.5 s wall behind: resync
                    self.overruns += 1
                    wall0, t0 = time.monotonic(), self.time_s
            else:
                self.poll(min((self.time_s + dt - target) / speedup, 0.05))
        if status_path:
            self.write_status(status_path)

    def start(self, speedup: float = 1.0, status_path: str | None = None) -> None:
        """Run :meth:`run` in a background thread until :meth:`stop` (do not also call step)."""
        if getattr(self, "_thread", None) is not None:
            raise RuntimeError("world already running")
        self._stop_event = threading.Event()
        self._thread = threading.Thread(
            target=self.run,
            kwargs={"speedup": speedup, "stop": self._stop_event, "status_path": status_path},
            name="sitl-world",
            daemon=True,
        )
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the background thread started by :meth:`start`."""
        t = getattr(self, "_thread", None)
        if t is not None:
            self._stop_event.set()
            t.join(timeout_s)
            self._thread = None

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        """Snapshot of every vehicle (JSON-serializable)."""
        out = {
            "time_s": self.time_s,
            "flavour": self.flavour,
            "overruns": self.overruns,
            "vehicles": [],
        }
        for k, ap in enumerate(self.autopilots):
            ln = self.links[k]
            out["vehicles"].append(
                {
                    "sysid": ap.sysid,
                    "mode": ap.mode,
                    "custom_mode": ap.custom_mode,
                    "armed": ap.armed,
                    "landed": bool(self.fleet.landed[k]),
                    "control": ap.control,
                    "frozen": bool(self.fleet.frozen[k]),
                    "killed": self.killed[k],
                    "p": self.fleet.p[k].tolist(),
                    "v": self.fleet.v[k].tolist(),
                    "counters": ap.counters.as_dict(),
                    "dropped": ln.faults.dropped,
                }
            )
        return out

    def write_status(self, path: str) -> None:
        tmp = f"{path}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(self.status(), f)
        os.replace(tmp, path)

    def close(self) -> None:
        """Stop the background thread if any and close every socket."""
        self.stop()
        for ln in self.links:
            self._unregister(ln.sock)
            ln.close()
        self._sel.close()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
