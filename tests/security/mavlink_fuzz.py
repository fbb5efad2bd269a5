"""Seeded fuzzer for the daemon's MAVLink input path, bounded by an input count.

Each input is one datagram: a random message of any type in the dialect (random, boundary and
non-finite field values; random sender; signed with the key, a wrong key or unsigned), often mutated
(bit flips, truncation, splices, concatenation) or replaced by raw garbage. It goes through a real
pymavlink parser (with the daemon's signing policy) into the real link dispatcher
(``PymavlinkLink._dispatch``: telemetry, then the camera component's command handler, wired as in
``companion.app``) of a real :class:`companion.daemon.Daemon`, whose streamer tick then runs.
Between inputs the daemon also processes synthetic frames (oracle tracker, random boxes) and
occasionally gets random extreme control outputs, so the streamer has something to send.

Invariants checked on every input:

* nothing raises out of the parser, the dispatcher, the handler or the streamer;
* every setpoint written to the wire is finite and within the last-line clamps;
* telemetry changes only from the vehicle's own system/component;
* an operator action happens only for a command that the policy allows (configured GCS sysid,
  signed when signing is on, addressed to us) and a selected box lies inside the image.

Longer run (result in RELIABILITY.md)::

    OMP_NUM_THREADS=1 .venv/bin/python -m tests.security.mavlink_fuzz --inputs 1000000 --seed 1
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import random
import struct
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from tqdm import tqdm

import companion.link  # noqa: F401  (MAVLink 2)
from companion.app import control_config
from companion.camera_component import CameraComponent
from companion.config import load_config
from companion.daemon import Daemon, DaemonState, StreamerConfig
from companion.frames import Frame, Mailbox
from companion.link.pymavlink_link import PymavlinkLink
from companion.operator import Action, ActionKind, OperatorContext
from companion.security import CONTROL_COMMANDS, CommandPolicy, SigningSetup
from companion.trackers import OracleTracker
from control import FollowController
from control.types import FollowState, Setpoint
from tracker.types import Box

KEY = bytes(range(11, 43))
FUZZ_SIGNING_T0 = 3_000_000_000_000  # signing time at the run's start: 10 µs units, about 2015-12
WRONG_KEY = bytes(range(77, 109))
VEHICLE = (1, 1)
GCS_SYSIDS = (255, 42)
CAMERA_COMPID = 100
WIDTH_PX, HEIGHT_PX = 160, 96
MAX_H_M_S, MAX_V_M_S, MAX_YAW_RAD_S = 10.0, 2.0, math.radians(90.0)
SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e38, -1e38, 3.4e38, 1e-45, 1.0, -1.0, 0.5)
INTERESTING_COMMANDS = (2004, 2005, 2010, 2000, 511, 512, 521, 176, 400, 0, 65535)
INT_RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}
_F32 = struct.Struct("<f")


class FuzzFailureError(AssertionError):
    """An invariant broke; the message says which input (seed, index) reproduces it."""


class Sink:
    """The file a pymavlink encoder writes to: collects the bytes the daemon would have sent."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.lock = threading.Lock()

    def write(self, buf: bytes) -> None:
        with self.lock:
            self.data += buf

    def take(self) -> bytes:
        with self.lock:
            out, self.data = bytes(self.data), bytearray()
        return out


class ManualClock:
    def __init__(self) -> None:
        self.t_s = 100.0

    def now_s(self) -> float:
        return self.t_s

    def sleep(self, duration_s: float) -> None:
        pass


@dataclass
class FuzzReport:
    inputs: int = 0
    messages_parsed: int = 0
    messages_by_outcome: dict[str, int] = field(default_factory=dict)
    actions_applied: int = 0
    commands_refused: int = 0
    setpoints_checked: int = 0
    nonzero_setpoints: int = 0
    frames_stepped: int = 0
    wall_s: float = 0.0

    def count(self, outcome: str) -> None:
        self.messages_by_outcome[outcome] = self.messages_by_outcome.get(outcome, 0) + 1


# -- inputs ------------------------------------------------------------------------------------------
class Generator:
    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.classes = [mavlink.mavlink_map[k] for k in sorted(mavlink.mavlink_map)]
        self.hot = [mavlink.mavlink_map[k] for k in (0, 11, 30, 32, 33, 75, 76, 77, 132, 253)]
        self.encoders: dict[tuple[int, int, str], Any] = {}

    def _float(self) -> float:
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice(SPECIAL_FLOATS)
        if r < 0.6:
            return self.rng.uniform(-2.0, 2.0)
        # any float32 bit pattern (NaN payloads, denormals)
        value: float = _F32.unpack(self.rng.getrandbits(32).to_bytes(4, "little"))[0]
        return value

    def _scalar(self, kind: str, name: str) -> Any:
        if kind in ("float", "double"):
            return self._float()
        if kind == "char":
            return bytes(self.rng.getrandbits(8) for _ in range(1))
        lo, hi = INT_RANGES.get(kind, (0, 255))
        if name == "command":
            if self.rng.random() < 0.8:
                return self.rng.choice(INTERESTING_COMMANDS)
            return self.rng.randint(lo, hi)
        if name == "target_system":
            return self.rng.choice((0, 1, 1, 2, 255, self.rng.randint(lo, hi)))
        if name == "target_component":
            return self.rng.choice((0, CAMERA_COMPID, CAMERA_COMPID, 1, 191, self.rng.randint(lo, hi)))
        if name in ("base_mode",):
            return self.rng.choice((0, 128 | 1, 1, 129, 209, self.rng.randint(lo, hi)))
        if name in ("custom_mode",):
            return self.rng.choice((4, 0, 5, 6 << 16, self.rng.randint(lo, hi)))
        if name == "autopilot":
            return self.rng.choice((3, 12, 8, 0, self.rng.randint(lo, hi)))
        if name == "flags":
            # an estimator report (EKF_STATUS_REPORT, ESTIMATOR_STATUS) mostly says "good", as a
            # flying vehicle's does: random bits say "lost" thirteen times in sixteen, and a lost
            # estimate holds and refuses every selection until a good report (the hold itself is
            # tested in sim_tests/test_fault_matrix.py)
            return 831 if self.rng.random() < 0.9 else self.rng.randint(lo, hi)
        r = self.rng.random()
        return lo if r < 0.15 else hi if r < 0.3 else self.rng.randint(lo, hi)

    def plausible_command(self) -> Any:
        """A camera command a GCS could really send (valid boxes, our ids), fields still perturbed."""
        cmd = self.rng.choice((2004, 2005, 2010, 2000, 511, 512, 521))
        x0, x1 = sorted(self.rng.uniform(0, 1) for _ in range(2))
        y0, y1 = sorted(self.rng.uniform(0, 1) for _ in range(2))
        params = {
            2005: [x0, y0, x1, y1, 0.0, 0.0, 0.0],
            2004: [x0, y0, self.rng.uniform(0, 0.2), 0.0, 0.0, 0.0, 0.0],
            2010: [0.0] * 7,
            2000: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
            511: [275.0, self.rng.choice((0.0, -1.0, 1e4, 5e5, 1e6)), 0, 0, 0, 0, 0],
            512: [self.rng.choice((259.0, 269.0, 275.0, 0.0)), 0, 0, 0, 0, 0, 0],
            521: [0.0] * 7,
        }[cmd]
        if self.rng.random() < 0.3:
            params[self.rng.randrange(7)] = self._float()
        target = (self.rng.choice((1, 1, 0, 2)), self.rng.choice((CAMERA_COMPID, CAMERA_COMPID, 0, 101)))
        if self.rng.random() < 0.5:
            return mavlink.MAVLink_command_long_message(*target, cmd, 0, *params)
        x, y = (int(v) if math.isfinite(v) and abs(v) < 2**31 else 0 for v in params[4:6])
        return mavlink.MAVLink_command_int_message(*target, 0, cmd, 0, 0, *params[:4], x, y, params[6])

    def message(self) -> Any:
        r = self.rng.random()
        if r < 0.15:
            return self.plausible_command()
        if r < 0.25:  # ArduCopter armed in GUIDED: lets the daemon reach FOLLOWING now and then
            return mavlink.MAVLink_heartbeat_message(2, 3, 128 | 1, 4, 4, 3)
        cls = self.rng.choice(self.hot) if self.rng.random() < 0.7 else self.rng.choice(self.classes)
        args: list[Any] = []
        for name, kind, n in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths):
            if kind == "char":
                size = n or 1
                args.append(bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(0, size))))
            elif n:
                args.append([self._scalar(kind, name) for _ in range(n)])
            else:
                args.append(self._scalar(kind, name))
        return cls(*args)

    def sender(self) -> tuple[int, int]:
        r = self.rng.random()
        if r < 0.35:
            return VEHICLE
        if r < 0.7:
            return (self.rng.choice(GCS_SYSIDS), 190)
        return (self.rng.randint(0, 255), self.rng.randint(0, 255))

    def _encoder(self, src: tuple[int, int], signing: str) -> Any:
        key = (*src, signing)
        enc = self.encoders.get(key)
        if enc is None:
            enc = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
            if signing != "none":
                SigningSetup(KEY if signing == "good" else WRONG_KEY).apply_to_encoder(enc)
            self.encoders[key] = enc
        return enc

    def packet(self) -> bytes:
        r = self.rng.random()
        if r < 0.05:
            return bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(0, 300)))
        signing = self.rng.choices(("good", "none", "wrong"), (0.6, 0.3, 0.1))[0]
        msg = self.message()
        try:
            data = bytes(msg.pack(self._encoder(self.sender(), signing)))
        except (struct.error, OverflowError, ValueError, TypeError):
            return bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(1, 64)))
        return self.mutate(data) if self.rng.random() < 0.3 else data

    def mutate(self, data: bytes) -> bytes:
        b = bytearray(data)
        for _ in range(self.rng.randint(1, 4)):
            op = self.rng.random()
            if op < 0.4 and b:
                i = self.rng.randrange(len(b))
                b[i] ^= 1 << self.rng.randrange(8)
            elif op < 0.6 and b:
                del b[self.rng.randrange(len(b)) :]
            elif op < 0.8:
                i = self.rng.randrange(len(b) + 1)
                b[i:i] = bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(1, 16)))
            else:
                b += data  # two copies: a replay inside one datagram
        return bytes(b)


# -- the system under test --------------------------------------------------------------------------
class Harness:
    def __init__(self, require_signed: bool, out_dir: Path, rng: random.Random) -> None:
        self.rng = rng
        self.np_rng = np.random.default_rng(rng.getrandbits(32))
        self.clock = ManualClock()
        self.policy = CommandPolicy.of(GCS_SYSIDS, require_signed=require_signed)
        self.signing = SigningSetup(KEY, unsigned_vehicle_telemetry=True) if require_signed else None
        self.sink = Sink()
        self.link = PymavlinkLink("udpout:127.0.0.1:9", clock=self.clock, signing=self.signing)
        self.link._conn = self.sink  # encoders write here; nothing is opened
        self.link.sender = self.link.make_sender(191)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        if self.signing is not None:
            self.signing.apply_to_encoder(self.parser)
        cfg = load_config()
        self.daemon = Daemon(
            link=self.link,
            mailbox=Mailbox(),
            tracker=OracleTracker(),
            controller=FollowController(control_config(cfg, WIDTH_PX, HEIGHT_PX)),
            clock=self.clock,
            streamer=StreamerConfig(
                max_horizontal_m_s=MAX_H_M_S, max_vertical_m_s=MAX_V_M_S, max_yaw_rate_rad_s=MAX_YAW_RAD_S
            ),
            out_dir=out_dir,
        )
        self.applied: list[Action] = []

        def apply(action: Action) -> tuple[int, str]:
            self.applied.append(action)
            return self.daemon.apply_action(action)

        ctx = OperatorContext(camera_compid=CAMERA_COMPID, image_width_px=WIDTH_PX, image_height_px=HEIGHT_PX)
        self.camera = CameraComponent(
            ctx,
            apply,
            self.daemon.tracking_status,
            sysid=1,
            hfov_deg=90.0,
            policy=self.policy,
            clock=self.clock,
        )
        camera_sender = self.link.make_sender(CAMERA_COMPID)
        self.camera.attach(camera_sender)
        self.link.handlers.append(self.camera.on_message)
        self.frame_index = 0
        self.out = mavlink.MAVLink(None)
        self.out.robust_parsing = True

    def allowed(self, msg: Any) -> bool:
        """What the policy says about a received command (the reference the handler is checked by)."""
        if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
            return False
        if msg.target_system not in (0, 1) or msg.target_component not in (0, CAMERA_COMPID):
            return False
        if self.policy.require_signed and not msg.get_signed():
            return False
        return msg.command not in CONTROL_COMMANDS or msg.get_srcSystem() in GCS_SYSIDS

    def frame(self) -> None:
        """A synthetic frame: random image, random (possibly absurd) truth box for the oracle."""
        img = self.np_rng.integers(0, 256, (HEIGHT_PX, WIDTH_PX, 3), dtype=np.uint8)
        r = self.rng.random()
        if r < 0.6:
            w, h = self.rng.uniform(4, 40), self.rng.uniform(4, 40)
            box: Box | None = Box(self.rng.uniform(0, WIDTH_PX - w), self.rng.uniform(0, HEIGHT_PX - h), w, h)
        elif r < 0.8:
            box = Box(*(self.rng.choice(SPECIAL_FLOATS) * self.rng.uniform(-1e3, 1e3) for _ in range(4)))
        else:
            box = None
        self.frame_index += 1
        frame = Frame(img, self.clock.now_s(), self.frame_index, box)
        with self.daemon._lock:
            idle = self.daemon._s.state not in (DaemonState.ENGAGING, DaemonState.FOLLOWING)
        if idle and self.rng.random() < 0.2:  # re-select, as an operator would
            self.daemon.apply_action(Action(ActionKind.SELECT, box=_norm(box), tracking_mode=2))
        self.daemon._step(frame)

    def wild_setpoint(self) -> None:
        """A control output with arbitrary values: the streamer's guard must clamp or zero it."""
        values = [self.rng.choice(SPECIAL_FLOATS) * self.rng.uniform(-50, 50) for _ in range(4)]
        state = self.rng.choice(list(FollowState))
        vx, vy, vz, yaw_rate = values
        sp = Setpoint(self.clock.now_s(), vx, vy, vz, yaw_rate, state, True, "fuzz")
        self.daemon._publish(sp, self.clock.now_s())

    def check_wire(self, report: FuzzReport, where: str) -> None:
        for m in self.out.parse_buffer(self.sink.take()) or []:
            if m.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                continue
            v = (m.vx, m.vy, m.vz, m.yaw_rate)
            report.setpoints_checked += 1
            report.nonzero_setpoints += int(any(v))
            if not all(math.isfinite(x) for x in v):
                raise FuzzFailureError(f"{where}: non-finite setpoint on the wire {v}")
            if math.hypot(v[0], v[1]) > MAX_H_M_S + 1e-4 or abs(v[2]) > MAX_V_M_S + 1e-4:
                raise FuzzFailureError(f"{where}: setpoint beyond the speed limits {v}")
            if abs(v[3]) > MAX_YAW_RAD_S + 1e-4:
                raise FuzzFailureError(f"{where}: yaw rate beyond the limit {v}")

    def feed(self, data: bytes, report: FuzzReport, where: str) -> None:
        msgs = self.parser.parse_buffer(data) or []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                report.count("bad_data")
                continue
            report.messages_parsed += 1
            before = self.link.telemetry()
            n_applied = len(self.applied)
            refused_before = self.camera.commands_refused
            interval_before = self.camera._endpoints[0].status_interval_s
            self.link._dispatch(msg)
            if self.camera._endpoints[0].status_interval_s != interval_before and not self.allowed(msg):
                raise FuzzFailureError(f"{where}: {msg} changed the status stream rate")
            from_vehicle = (msg.get_srcSystem(), msg.get_srcComponent()) == VEHICLE
            if not from_vehicle and self.link.telemetry() is not before:
                raise FuzzFailureError(f"{where}: telemetry changed by {msg.get_type()} from a non-vehicle")
            new = self.applied[n_applied:]
            if new and not self.allowed(msg):
                raise FuzzFailureError(f"{where}: {msg} caused {new} although it must be refused")
            for action in new:
                b = action.box
                if action.kind == ActionKind.SELECT and (
                    b is None or not (0 <= b.x0 < b.x1 <= 1 and 0 <= b.y0 < b.y1 <= 1)
                ):
                    raise FuzzFailureError(f"{where}: selected an invalid box {b}")
            report.actions_applied += len(new)
            report.commands_refused += self.camera.commands_refused - refused_before
            kind = msg.get_type()
            report.count("acted" if new else "unknown id" if kind.startswith("UNKNOWN_") else kind)


def _norm(box: Box | None) -> Any:
    from companion.operator import NormBox

    if box is None or not all(math.isfinite(v) for v in box.as_tuple()) or box.w <= 0 or box.h <= 0:
        return NormBox(0.4, 0.4, 0.6, 0.6)
    x0 = min(max(box.x / WIDTH_PX, 0.0), 0.9)
    y0 = min(max(box.y / HEIGHT_PX, 0.0), 0.9)
    return NormBox(
        x0, y0, min(1.0, x0 + max(box.w / WIDTH_PX, 0.05)), min(1.0, y0 + max(box.h / HEIGHT_PX, 0.05))
    )


def run_fuzz(inputs: int, seed: int = 0, require_signed: bool = True, progress: bool = False) -> FuzzReport:
    """Drive ``inputs`` datagrams through the harness; raises FuzzFailureError on a broken invariant."""
    rng = random.Random(seed)
    gen = Generator(rng)
    report = FuzzReport()
    t0 = time.perf_counter()
    # the handlers log every refusal and odd input: keep them quiet for a bounded run
    quiet = [logging.getLogger(n) for n in ("companion", "control", "pymavlink")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.CRITICAL)
    try:
        with contextlib.ExitStack() as stack:
            tmp = stack.enter_context(tempfile.TemporaryDirectory())
            h = Harness(require_signed, Path(tmp), rng)
            # signing timestamps (sent, and checked on receipt) on the harness's clock: on the wall
            # clock every run signed other bytes, the mutations hit others, and the count drifted
            stack.enter_context(
                mock.patch(
                    "companion.security.signing_timestamp_now",
                    lambda: FUZZ_SIGNING_T0 + round(h.clock.t_s * 100_000),
                )
            )
            h.frame()
            for i in tqdm(range(inputs), disable=not progress, mininterval=2.0, desc="fuzz"):
                where = f"seed {seed} input {i}"
                h.clock.t_s += 0.01
                try:
                    h.feed(gen.packet(), report, where)
                    if i % 20 == 0:
                        h.frame()
                        report.frames_stepped += 1
                    if i % 25 == 7:
                        h.wild_setpoint()
                    if i % 5 == 0:  # 0.01 s per input: the streamer's 20 Hz
                        h.daemon._stream_tick(h.clock.now_s())
                        h.check_wire(report, where)
                except FuzzFailureError:
                    raise
                except Exception as exc:
                    raise FuzzFailureError(f"{where}: {type(exc).__name__}: {exc}") from exc
                report.inputs += 1
    finally:
        for q, level in zip(quiet, levels):
            q.setLevel(level)
    report.wall_s = time.perf_counter() - t0
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--inputs", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--unsigned", action="store_true", help="signing off (sysid authorization only)")
    args = p.parse_args(argv)
    try:
        report = run_fuzz(args.inputs, args.seed, not args.unsigned, progress=True)
    except FuzzFailureError as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    print(report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
