"""Fleet files (``formation launch --fleet``): the shipped examples load, and every mistake is
refused with the file, the key and what was expected."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import ConfigError, load_scenario
from tools.fleet import LinkAddress, load_fleet, parse_fleet, parse_link_url

REPO = Path(__file__).resolve().parents[1]
THREE = load_scenario(REPO / "configs" / "launch_three.toml")


def _fleet(*rows: dict, **top) -> dict:
    return {"vehicles": list(rows), **top}


def _v(vid: int, url: str | None = None, flavour: str = "px4", **kw) -> dict:
    return {"id": vid, "url": url or f"udpin:127.0.0.1:{14539 + vid}", "flavour": flavour, **kw}


def test_shipped_fleet_files_load_with_their_stack_conventions():
    px4 = load_fleet(REPO / "configs/fleets/px4_sitl_three.toml", THREE)
    assert [(v.id, v.url, v.sysid, v.flavour) for v in px4.vehicles] == [
        (i + 1, f"udpin:127.0.0.1:{14540 + i}", i + 1, "px4") for i in range(3)
    ]
    ap = load_fleet(REPO / "configs/fleets/ardupilot_sitl_three.toml", THREE)
    assert [v.link for v in ap.vehicles] == [
        LinkAddress("tcp", "127.0.0.1", 5760 + 10 * i) for i in range(3)
    ]
    hw = load_fleet(REPO / "configs/fleets/hardware_three.toml", THREE)
    assert {v.link.scheme for v in hw.vehicles} == {"serial"}
    assert hw.vehicle(2).link == LinkAddress("serial", "/dev/ttyUSB1", 921600)
    assert hw.vehicle(3).flavour == "ardupilot" and hw.vehicle(3).sysid == 3  # default: the id
    assert hw.max_start_offset_m == 1.5


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ({}, r"f\.toml: vehicles: missing \(required\)"),
        (_fleet(_v(1), _v(2)),
         r"vehicles: expected an autopilot for every vehicle .* missing \[3\]"),
        (_fleet(_v(1), _v(2), _v(3), _v(4)), r"vehicles\[3\]\.id: expected a vehicle id of .*"
         r"launch_three\.toml \(one of \[1, 2, 3\]\), got 4"),
        (_fleet(_v(1), _v(2), _v(2, "udpin:127.0.0.1:15000")),
         r"vehicles\[2\]\.id: expected each vehicle id once, got 2"),
        (_fleet(_v(1), _v(2), _v(3, "udpin:127.0.0.1:14541")),
         r"vehicles\[2\]\.url: expected a link of its own \(vehicle 2 already uses "
         r"'udpin:127.0.0.1:14541'\)"),
        (_fleet(_v(1, "udpin:0.0.0.0:14540"), _v(2, "udpin:127.0.0.1:14540"), _v(3)),
         r"vehicles\[1\]\.url: expected a link of its own \(vehicle 1"),
        (_fleet(_v(1, "/dev/ttyUSB0,921600"), _v(2, "/dev/ttyUSB0,57600"), _v(3)),
         r"vehicles\[1\]\.url: expected a link of its own"),
        (_fleet(_v(1, "tcp:127.0.0.1:5760"), _v(2, "tcp:127.0.0.1:5760"), _v(3)),
         r"vehicles\[1\]\.url: expected a link of its own"),
        (_fleet(_v(1), _v(2, "udp://127.0.0.1:14541"), _v(3)),
         r"vehicles\[1\]\.url: expected a pymavlink URL.*got 'udp://127\.0\.0\.1:14541'"),
        (_fleet(_v(1), _v(2, "udpin:127.0.0.1:70000"), _v(3)),
         r"vehicles\[1\]\.url: .*the port must be an integer in \[1, 65535\]"),
        (_fleet(_v(1), _v(2, "/dev/ttyUSB0,fast"), _v(3)),
         r"vehicles\[1\]\.url: .*the baud rate must be a positive integer"),
        (_fleet(_v(1), _v(2, "run.tlog"), _v(3)), r"vehicles\[1\]\.url: .*a log file cannot fly"),
        (_fleet(_v(1), _v(2, flavour="inav"), _v(3)),
         r"vehicles\[1\]\.flavour: expected one of 'px4', 'ardupilot', got 'inav'"),
        (_fleet(_v(1), _v(2), {"id": 3, "url": "udpin:127.0.0.1:14542"}),
         r"vehicles\[2\]\.flavour: missing \(required\)"),
        (_fleet(_v(1), _v(2, sysid=0), _v(3)),
         r"vehicles\[1\]\.sysid: expected an integer in \[1, 255\], got 0"),
        (_fleet(_v(1, sysid=7), _v(2, sysid=7), _v(3)),
         r"vehicles\[1\]\.sysid: expected a sysid of its own \(vehicle 1 has it\), got 7"),
        (_fleet(_v(1), _v(2, port=14541), _v(3)), r"vehicles\[1\]\.port: unknown key"),
        (_fleet(_v(1), _v(2), _v(3), preflight={"max_start_offset_m": -1}),
         r"preflight\.max_start_offset_m: expected a number > 0, got -1"),
        (_fleet(_v(1), _v(2), _v(3), preflight={"max_offset": 1}),
         r"preflight\.max_offset: unknown key"),
        (_fleet(_v(1), _v(2), _v(3), speed=2), r"f\.toml: speed: unknown key"),
        ({"vehicles": {"id": 1}}, r"vehicles: expected a non-empty array of tables"),
    ],
)  # fmt: skip
def test_bad_fleet_files_name_file_key_and_expectation(doc, match):
    with pytest.raises(ConfigError, match=match):
        parse_fleet(doc, THREE, "f.toml")


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read file"):
        load_fleet(tmp_path / "nope.toml", THREE)
    bad = tmp_path / "bad.toml"
    bad.write_text("[[vehicles]]\nid = \n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_fleet(bad, THREE)


def test_link_urls_that_may_share_a_fleet():
    # the same port number over UDP and TCP, or two udpout targets: separate links
    a, b = parse_link_url("udpin:0.0.0.0:5760"), parse_link_url("tcpin:0.0.0.0:5760")
    assert not a.clashes_with(b)
    c, d = parse_link_url("udpout:10.0.0.2:14550"), parse_link_url("udpout:10.0.0.3:14550")
    assert not c.clashes_with(d)
    assert parse_link_url("udpin:0.0.0.0:14540").clashes_with(parse_link_url("udp::14540"))
    assert parse_link_url("COM3,57600") == LinkAddress("serial", "COM3", 57600)
    with pytest.raises(ValueError, match="serial device path without ':'"):
        parse_link_url("/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0,921600")
    with pytest.raises(ValueError, match="unknown scheme 'udpinn'"):
        parse_link_url("udpinn:127.0.0.1:14540")
    for bad in ("", " udpin:127.0.0.1:14540", "udpin:127.0.0.1", "ttyUSB0,57600", "/dev/x"):
        with pytest.raises(ValueError, match="pymavlink URL"):
            parse_link_url(bad)
