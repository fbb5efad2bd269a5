"""``python -m sim_tests.fake_autopilot``: run a fake autopilot on UDP until interrupted."""

from __future__ import annotations

import argparse
import logging
import time

from sim_tests.fake_autopilot.autopilot import FakeAutopilot
from sim_tests.fake_autopilot.clock import RealTimeClock

log = logging.getLogger("sim_tests.fake_autopilot")

# Where the real SITLs send by default: ArduPilot to the GCS port, PX4 to the offboard-API port.
DEFAULT_OUT = {"arducopter": "127.0.0.1:14550", "px4": "127.0.0.1:14540"}


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return (host, int(port))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sim_tests.fake_autopilot", description=__doc__)
    ap.add_argument("--personality", choices=["arducopter", "px4"], default="arducopter")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    ap.add_argument(
        "--port", type=int, default=14555, help="UDP port to bind (default 14555; 0 = any free port)"
    )
    ap.add_argument(
        "--out",
        type=_address,
        action="append",
        help="HOST:PORT to send telemetry to from the start (repeatable; default: the SITL port "
        "14550 for arducopter, 14540 for px4); clients that send to us are answered in any case",
    )
    ap.add_argument("--no-out", action="store_true", help="send only to clients that have sent to us")
    ap.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--status-every", type=float, default=5.0, help="log the vehicle state every N s")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(message)s"
    )
    targets = [] if args.no_out else (args.out or [_address(DEFAULT_OUT[args.personality])])
    autopilot = FakeAutopilot(
        args.personality,
        port=args.port,
        host=args.host,
        targets=targets,
        clock=RealTimeClock(args.speed),
        sysid=args.sysid,
    )
    with autopilot:
        host, port = autopilot.address
        log.info("listening on %s:%d, sending to %s", host, port, targets or "clients only")
        try:
            while True:
                time.sleep(args.status_every)
                v = autopilot.vehicle
                n, e, d = v.position_ned_m
                log.info(
                    "mode %s armed %s  NED %.1f %.1f %.1f m  speed %.1f m/s  yaw %.0f deg",
                    autopilot.mode,
                    autopilot.armed,
                    n,
                    e,
                    d,
                    v.ground_speed_m_s,
                    v.yaw_rad * 57.29578,
                )
        except KeyboardInterrupt:
            log.info("stopping")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
