"""Fleet files: which autopilot flies which vehicle of a scenario (``formation launch --fleet``).

A fleet TOML maps every vehicle id of a scenario to one autopilot, reached by a pymavlink URL::

    name = "px4_sitl_three"
    [[vehicles]]
    id = 1                              # vehicle id in the scenario ([[vehicles]] id)
    url = "udpin:127.0.0.1:14540"       # udpin/udpout/udp/udpbcast/tcp/tcpin HOST:PORT, or serial
    flavour = "px4"                     # px4 | ardupilot
    sysid = 1                           # optional: the autopilot's MAVLink sysid (default: id)

    [preflight]                         # optional
    max_start_offset_m = 1.5            # tighten the start-position check (never widen it)

Serial URLs are ``DEVICE,BAUD`` (``/dev/ttyUSB0,921600``). Validated on load into frozen
dataclasses (:class:`Fleet`, :class:`FleetVehicle`); any problem raises
:class:`companion.config.ConfigError` whose message names the file, the key and what was
expected, like scenario configs. Every vehicle of the scenario must be mapped, no id may be
unknown to it, and no two vehicles may share an autopilot link (same URL, serial device, or a
local port both would bind).
"""

from __future__ import annotations

import ipaddress
import tomllib
from dataclasses import dataclass
from pathlib import Path

from companion.config import _REQUIRED, ConfigError, Scenario, _Reader

__all__ = ["Fleet", "FleetVehicle", "LinkAddress", "load_fleet", "parse_fleet", "parse_link_url"]

FLAVOURS = ("px4", "ardupilot")
# schemes that bind a local port (a second link on that port would fail or steal datagrams)
_BIND_SCHEMES = ("udpin", "udp", "tcpin")
_NET_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")
_WILDCARD = ("0.0.0.0", "")  # binds every interface


@dataclass(frozen=True)
class LinkAddress:
    """A parsed autopilot URL: ``scheme`` is one of the network schemes or ``"serial"``."""

    scheme: str
    host: str = ""  # network: host; serial: the device path
    port: int = 0  # network: port; serial: the baud rate

    def clashes_with(self, other: LinkAddress) -> bool:
        """True if two links cannot both be opened, or would read the same autopilot."""
        if self.scheme == "serial" or other.scheme == "serial":
            return self.scheme == other.scheme and self.host == other.host
        if self.scheme in _BIND_SCHEMES and other.scheme in _BIND_SCHEMES:
            same_proto = self.scheme.startswith("tcp") == other.scheme.startswith("tcp")
            overlap = self.host == other.host or _WILDCARD[0] in (self.host, other.host)
            return same_proto and overlap and self.port == other.port
        return (self.scheme, self.host, self.port) == (other.scheme, other.host, other.port)


@dataclass(frozen=True)
class FleetVehicle:
    """One autopilot of the fleet."""

    id: int  # vehicle id in the scenario
    url: str  # pymavlink URL as written
    flavour: str  # "px4" or "ardupilot"
    sysid: int  # the autopilot's MAVLink system id (default: the vehicle id)
    link: LinkAddress


@dataclass(frozen=True)
class Fleet:
    """A validated fleet file, vehicles in the scenario's order."""

    source: str
    name: str
    description: str
    vehicles: tuple[FleetVehicle, ...]
    max_start_offset_m: float | None = None  # None: the derived limit (companion/preflight.py)

    def vehicle(self, vid: int) -> FleetVehicle:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(vid)

    @property
    def flavours(self) -> set[str]:
        return {v.flavour for v in self.vehicles}


def parse_link_url(url: str) -> LinkAddress:
    """Parse a pymavlink autopilot URL; raises ValueError with what was expected."""
    expected = (
        "a pymavlink URL: udpin:/udpout:/udp:/udpbcast:/tcp:/tcpin:HOST:PORT or serial "
        "DEVICE,BAUD (e.g. /dev/ttyUSB0,921600)"
    )
    u = url.strip()
    if not u or u != url:
        raise ValueError(expected)
    if u.lower().endswith((".tlog", ".mavlink", ".raw")):
        raise ValueError(expected + " (a log file cannot fly)")
    if u.startswith(("/dev/", "COM")):
        device, sep, baud_s = u.partition(",")
        if ":" in device:
            raise ValueError(
                f"{expected}; a serial device path without ':' (pymavlink would read it as "
                "HOST:PORT: use its /dev/serial/by-id/ link)"
            )
        if not sep or not baud_s.isdigit() or int(baud_s) <= 0:
            raise ValueError(f"{expected}; the baud rate must be a positive integer")
        return LinkAddress("serial", device, int(baud_s))
    head, sep, rest = u.partition(":")
    if sep and head in _NET_SCHEMES:
        host, sep2, port_s = rest.rpartition(":")
        if not sep2 or not port_s.isdigit() or not 1 <= int(port_s) <= 65535:
            raise ValueError(f"{expected}; the port must be an integer in [1, 65535]")
        if host not in _WILDCARD:
            try:
                ipaddress.ip_address(host)
            except ValueError:
                if not all(p.isalnum() or p == "-" for p in host.replace(".", "")):
                    raise ValueError(f"{expected}; bad host {host!r}") from None
        return LinkAddress(head, host or "0.0.0.0", int(port_s))
    if sep:  # "udpinn:..." with a colon: not a scheme we know
        raise ValueError(f"{expected}; unknown scheme {head!r}")
    raise ValueError(expected)


def load_fleet(path: str | Path, scenario: Scenario) -> Fleet:
    """Load and validate a fleet file against ``scenario`` (module doc).

    Raises
    ------
    ConfigError
        Missing or invalid file, bad key, unmapped or unknown vehicle, shared link.
    """
    src = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{src}: cannot read file ({e.strerror or e})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{src}: not valid TOML: {e}") from None
    return parse_fleet(data, scenario, src)


def parse_fleet(data: dict, scenario: Scenario, src: str = "<fleet>") -> Fleet:
    """Validate a parsed fleet TOML document against ``scenario`` (see :func:`load_fleet`)."""
    top = _Reader(src, data, "")
    name = top.string("name", Path(src).stem)
    description = top.string("description", "")
    max_offset = None
    pre = top._get("preflight", {})
    if not isinstance(pre, dict):
        raise top.fail("preflight", "a table", pre)
    rp = _Reader(src, pre, "preflight.")
    if "max_start_offset_m" in pre:
        max_offset = rp.number("max_start_offset_m", positive=True)
    rp.finish()
    raw = top._get("vehicles", _REQUIRED)
    if not isinstance(raw, list) or not raw:
        raise top.fail("vehicles", "a non-empty array of tables [[vehicles]]", raw)
    known = [v.id for v in scenario.vehicles]
    by_id: dict[int, FleetVehicle] = {}
    for k, vt in enumerate(raw):
        if not isinstance(vt, dict):
            raise top.fail(f"vehicles[{k}]", "a table", vt)
        rv = _Reader(src, vt, f"vehicles[{k}].")
        vid = rv.integer("id", _REQUIRED, lo=1, hi=250)
        if vid not in known:
            raise rv.fail("id", f"a vehicle id of {scenario.source} (one of {known})", vid)
        if vid in by_id:
            raise rv.fail("id", "each vehicle id once", vid)
        url = rv.string("url", _REQUIRED)
        try:
            link = parse_link_url(url)
        except ValueError as e:
            raise rv.fail("url", str(e), url) from None
        flavour = rv.string("flavour", _REQUIRED, choices=FLAVOURS)
        sysid = rv.integer("sysid", vid, lo=1, hi=255)
        rv.finish()
        for other in by_id.values():
            if link.clashes_with(other.link):
                raise rv.fail(
                    "url",
                    f"a link of its own (vehicle {other.id} already uses {other.url!r})",
                    url,
                )
            if sysid == other.sysid:
                raise rv.fail("sysid", f"a sysid of its own (vehicle {other.id} has it)", sysid)
        by_id[vid] = FleetVehicle(vid, url, flavour, sysid, link)
    top.finish()
    missing = [v for v in known if v not in by_id]
    if missing:
        raise ConfigError(
            f"{src}: vehicles: expected an autopilot for every vehicle of {scenario.source} "
            f"(ids {known}), missing {missing}"
        )
    return Fleet(src, name, description, tuple(by_id[v] for v in known), max_offset)
