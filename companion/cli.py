"""``companion``: run the daemon, pick targets, read its status, render reports, run the demo."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from companion.config import Config, ConfigError, describe_options, load_config, uses_simulator
from control.config import ControlConfigError
from tracker.runtime.config import TrackerConfigError

log = logging.getLogger("companion")

# Every config error class the parts raise (companion, control section, tracker preset): all end in
# one `config error: ...` line and exit code 2, never a traceback.
CONFIG_ERRORS = (ConfigError, ControlConfigError, TrackerConfigError)


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise SystemExit(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise SystemExit(f"{what}: expected {n} comma-separated finite numbers, got {text!r}")
    return values


def _number_type(what: str, *, zero_ok: bool) -> Callable[[str], float]:
    """An argparse type: a finite number above 0 (or from 0, ``zero_ok``)."""

    def parse(value: str) -> float:
        try:
            x = float(value)
        except ValueError:
            x = math.nan
        if not (math.isfinite(x) and (x >= 0.0 if zero_ok else x > 0.0)):
            raise argparse.ArgumentTypeError(f"expected {what}, got {value!r}")
        return x

    return parse


def _check_normalised(what: str, *values: float, frame: tuple[int, int] | None = None) -> None:
    """Coordinates lie in the image: 0..1 normalised (the camera refuses others with a bare
    DENIED); ``frame``: they were given in pixels of this camera resolution, and are named so."""
    if not all(0.0 <= v <= 1.0 for v in values):
        if frame is not None:
            raise SystemExit(f"{what}: outside the camera's {frame[0]}x{frame[1]} frame")
        raise SystemExit(f"{what}: with --norm, coordinates are in 0..1, got {list(values)}")


def _install_signals(stop: Callable[[str], None]) -> None:
    """SIGINT/SIGTERM/SIGHUP call ``stop`` (``Daemon.request_stop``), which then logs and stops
    (SIGHUP: the terminal or SSH session of a ``companion run`` went away; its default kills the
    process at once, with no zero burst).

    The handler runs on the main thread between two bytecodes, possibly inside a ``with lock:`` of
    the simulator's loop or a log write there: so it takes no lock and writes no log itself.
    """

    def handler(signum: int, _frame: FrameType | None) -> None:
        stop(f"signal {signum}")

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:  # `nohup companion run` keeps running
        signal.signal(signal.SIGHUP, handler)


def _run_off_the_main_thread(run: Callable[[], int]) -> int:
    """``run()`` on a thread of its own, the main thread waiting for it: Python runs signal
    handlers on the main thread only, between bytecodes, so a SIGTERM that came while the daemon
    loop sat in a tracker's native call (3 s of ONNX on a stalled board, or a deadlocked driver)
    waited for it to return (systemd then killed the process at TimeoutStopSec: no Hold, logs not
    closed). An exception on that thread is raised here."""
    outcome: dict[str, Any] = {}

    def target() -> None:
        try:
            outcome["code"] = run()
        except BaseException as exc:  # raised again below, on the main thread
            outcome["error"] = exc

    thread = threading.Thread(target=target, name="daemon-main", daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(0.2)
    if "error" in outcome:
        raise outcome["error"]
    return int(outcome["code"])


def _check_parts(cfg: Config) -> None:
    """The sections other packages validate (control, the tracker preset), before anything starts."""
    from companion.app import control_config
    from companion.frames import CameraSourceError, check_source

    control_config(cfg, cfg.camera.width_px or 1280, cfg.camera.height_px or 720)
    try:
        check_source(cfg.camera.source)
    except CameraSourceError as exc:
        raise ConfigError(str(exc)) from None
    if cfg.tracker.kind == "tsiamtpn":
        from tracker.runtime.config import load_tracker_config

        load_tracker_config(cfg.tracker.preset)


def cmd_run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config, args.overrides)
        simulated = uses_simulator(cfg)
        _check_parts(cfg)
    except CONFIG_ERRORS as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    if simulated:
        from companion.demo import run_sim

        return run_sim(cfg, install_signals=_install_signals)
    if cfg.tracker.kind == "oracle":
        print(
            "config error: tracker.kind: 'oracle' reads simulator ground truth; it only runs with "
            "camera.source: sim",
            file=sys.stderr,
        )
        return 2
    from companion.app import build
    from companion.link.base import LinkError
    from companion.security import SecurityError
    from tracker.model.weights import WeightsError

    try:
        running = build(cfg, new_run=True)
    except (SecurityError, WeightsError) as exc:
        # a key or model file to mend: not worth a service restart (exit 2, as config errors)
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except (LinkError, OSError) as exc:
        print(f"cannot start: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C while waiting for the vehicle: nothing was commanded yet
        print("interrupted before the start", file=sys.stderr)
        return 130
    _install_signals(running.daemon.request_stop)
    code = _run_off_the_main_thread(running.run)
    why = running.unexpected_end()
    if code == 0 and why:
        # exit 0 would read as "stopped as asked" to a supervisor (systemd): this run failed
        log.error("%s: exiting with code 1", why)
        return 1
    return code


def cmd_demo(args: argparse.Namespace) -> int:
    from companion.demo import DemoOptions, run_demo

    summary = run_demo(
        DemoOptions(
            out_dir=Path(args.out),
            duration_s=args.duration,
            personality=args.personality,
            tracker=args.tracker,
            speed=args.speed,
            scenario=args.scenario,
            stepped=args.stepped,
            video=not args.no_video,
            overrides=list(args.overrides),
        )
    )
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary.get("completed") else 1


def _config_exit(message: str) -> SystemExit:
    """Print ``config error: message`` and give the exit to raise: status 2, that of every config
    error (an int code prints nothing more)."""
    print(f"config error: {message}", file=sys.stderr)
    stop = SystemExit(f"config error: {message}")
    stop.code = 2
    return stop


def _client(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from companion.client import OperatorClient, client_url
    from companion.security import SecurityError, signing_from_config

    try:
        cfg = load_config(args.config)
        signing = signing_from_config(cfg.security)  # the daemon's key: the CLI signs its commands too
    except (*CONFIG_ERRORS, SecurityError) as exc:
        raise _config_exit(str(exc)) from None
    url = client_url(args.url if args.url is not None else cfg.mavlink.operator_url)
    if not url:
        raise _config_exit("mavlink.operator_url is empty: no operator endpoint to talk to")
    # a system id the daemon takes commands from (security.gcs_sysids): 255 when allowed
    allowed = cfg.security.gcs_sysids
    sysid = args.sysid if args.sysid is not None else (255 if not allowed or 255 in allowed else allowed[0])
    client = OperatorClient(url, sysid=sysid, timeout_s=args.timeout, signing=signing)
    try:
        client.connect()
    except BaseException:  # no heartbeat, Ctrl-C: the socket is not left open (in-process callers)
        client.close()
        raise
    return client


def _system_id(value: str) -> int:
    """A MAVLink system id for argparse: an integer in 1..255."""
    try:
        sysid = int(value)
    except ValueError:
        sysid = 0
    if not 1 <= sysid <= 255:
        raise argparse.ArgumentTypeError(f"a MAVLink system id is an integer in 1..255, got {value!r}")
    return sysid


def _print_ack(result: int, reason: str = "") -> int:
    """The ACK's name, and for a refusal the reason the daemon gave (e.g. "DENIED: vehicle disarmed")."""
    from companion.client import RESULT_NAMES

    name = RESULT_NAMES.get(result, str(result))
    print(f"{name}: {reason}" if result != 0 and reason else name)
    return 0 if result == 0 else 1


def cmd_track(args: argparse.Namespace) -> int:
    x, y, w, h = _floats(args.box, 4, "--box")
    if not (w > 0 and h > 0):
        raise SystemExit(f"--box: width and height must be above 0, got {args.box!r}")
    client = _client(args)
    try:
        frame = None
        if not args.norm:
            frame = width, height = client.camera_resolution()
            x, y, w, h = x / width, y / height, w / width, h / height
        _check_normalised("--box", x, y, x + w, y + h, frame=frame)
        return _print_ack(client.track_rectangle(x, y, x + w, y + h), client.last_reason)
    finally:
        client.close()


def cmd_point(args: argparse.Namespace) -> int:
    x, y = _floats(args.xy, 2, "--xy")
    client = _client(args)
    try:
        radius = args.radius
        frame = None
        if not args.norm:
            frame = width, height = client.camera_resolution()
            x, y, radius = x / width, y / height, radius / width
        _check_normalised("--xy", x, y, frame=frame)
        _check_normalised("--radius", radius, frame=frame)
        return _print_ack(client.track_point(x, y, radius), client.last_reason)
    finally:
        client.close()


def cmd_stop(args: argparse.Namespace) -> int:
    client = _client(args)
    try:
        return _print_ack(client.stop(), client.last_reason)
    finally:
        client.close()


STATUS_LABELS = {0: "idle", 1: "active", 3: "active+error", 9: "active+coasting"}


def cmd_status(args: argparse.Namespace) -> int:
    client = _client(args)
    try:
        result, report = client.status()
    finally:
        client.close()
    if result != 0:
        if args.json:  # stdout stays JSON for the script reading it
            from companion.client import RESULT_NAMES

            print(json.dumps({"error": RESULT_NAMES.get(result, str(result))}))
            return 1
        return _print_ack(result)
    out = {
        "state": report.text,
        "tracking": STATUS_LABELS.get(report.tracking_status, report.tracking_status),
        "box_norm": report.box_norm,
        **report.values,
    }
    if args.json:  # strict JSON: a value not known (NaN) is null, as in frames.jsonl
        from companion.logs import clean_json

        print(json.dumps(clean_json(out), allow_nan=False))
    else:
        for k, v in out.items():
            print(f"{k:>12}: {v:.3f}" if isinstance(v, float) else f"{k:>12}: {v}")
    return 0


def cmd_snapshot(args: argparse.Namespace) -> int:
    from companion.client import RESULT_NAMES, copy_snapshot

    client = _client(args)
    try:
        result, url = client.snapshot()
    finally:
        client.close()
    if result != 0 or not url:
        print(f"snapshot failed ({RESULT_NAMES.get(result, result)}, {url!r})", file=sys.stderr)
        return 1
    copy_snapshot(url, args.out)  # refuses anything but a plain local JPEG/PNG (ClientError)
    print(args.out)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from companion.report import render_report

    log_path = Path(args.log)
    if log_path.is_dir():  # a run folder, or its `latest` link
        log_path = log_path / "frames.jsonl"
    try:
        paths = render_report(log_path, args.out)
    except ValueError as exc:  # an empty or unreadable log (file errors: main's OSError line)
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0


def cmd_benchmark(args: argparse.Namespace) -> int:
    from companion.benchmark import run_latency_benchmark

    result = run_latency_benchmark(
        frames=args.frames,
        width_px=args.width,
        height_px=args.height,
        tracker=args.tracker,
        overrides=args.overrides,
    )
    from companion.logs import clean_json

    # strict JSON (no frame timed: null, not NaN), and no success without a measurement
    text = json.dumps(clean_json(result), indent=2, allow_nan=False)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    if not result.get("frames_timed"):
        print("error: no frame was timed (was the target ever selected?)", file=sys.stderr)
        return 1
    return 0


def cmd_soak(args: argparse.Namespace) -> int:
    from companion.demo import run_soak

    result = run_soak(minutes=args.minutes, speed=args.speed, out_dir=Path(args.out), tracker=args.tracker)
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result.get("passed") else 1


def cmd_options(_args: argparse.Namespace) -> int:
    section = ""
    try:
        for name, default, doc in describe_options():
            group = name.rsplit(".", 1)[0]
            if group != section:  # a header per section (control: per sub-section)
                print(f"{chr(10) if section else ''}[{group}]")
                section = group
            print(f"{name} = {default!r}\n    {doc}")
        sys.stdout.flush()
    except BrokenPipeError:  # `companion options | head`: the reader left, nothing went wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the daemon (defaults: the simulator demo)")
    r.add_argument("--config", help="YAML file (default: configs/default.yaml)")
    r.add_argument("overrides", nargs="*", help="section.option=value")
    r.set_defaults(func=cmd_run)

    d = sub.add_parser("demo", help="closed-loop demo: fake autopilot + world + the daemon")
    d.add_argument("--out", default="demo-out")
    d.add_argument("--json", help="write the summary as JSON here")
    above_zero = _number_type("a number above 0", zero_ok=False)
    d.add_argument("--duration", type=above_zero, default=60.0, help="simulated seconds")
    d.add_argument("--personality", default="arducopter", choices=("arducopter", "px4"))
    d.add_argument("--tracker", default="tsiamtpn", choices=("tsiamtpn", "oracle"))
    d.add_argument("--scenario", default="walker", choices=("walker", "car"))
    d.add_argument("--speed", type=above_zero, default=1.0, help="simulated seconds per wall second")
    d.add_argument("--stepped", action="store_true", help="lock-step simulated time (slower, deterministic)")
    d.add_argument("--no-video", action="store_true")
    d.add_argument("overrides", nargs="*", help="daemon config overrides, e.g. tracker.weights=FILE")
    d.set_defaults(func=cmd_demo)

    def operator(name: str, help_text: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_text)
        sp.add_argument("--url", help="daemon operator endpoint (default: from the config's operator_url)")
        sp.add_argument("--config", help="config to read operator_url from")
        sp.add_argument(
            "--timeout",
            type=_number_type("a number of seconds above 0", zero_ok=False),
            default=5.0,
            help="seconds to wait for the daemon (its heartbeat is 1 Hz)",
        )
        sp.add_argument(
            "--sysid",
            type=_system_id,
            help="our MAVLink system id (default: 255 if security.gcs_sysids allows it, else its first)",
        )
        return sp

    t = operator("track", "track a box")
    t.add_argument("--box", required=True, help="x,y,w,h (pixels, or 0..1 with --norm)")
    t.add_argument("--norm", action="store_true")
    t.set_defaults(func=cmd_track)
    pt = operator("point", "track around a point")
    pt.add_argument("--xy", required=True, help="X,Y (pixels, or 0..1 with --norm)")
    pt.add_argument(
        "--radius",
        type=_number_type("a radius of 0 or more", zero_ok=True),
        default=0.0,
        help="half size (pixels, or fraction of width)",
    )
    pt.add_argument("--norm", action="store_true")
    pt.set_defaults(func=cmd_point)
    operator("stop", "stop tracking and commanding").set_defaults(func=cmd_stop)
    st = operator("status", "state, confidence, bearing, range, last setpoint, rates")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=cmd_status)
    sn = operator("snapshot", "current frame with a pixel grid")
    sn.add_argument("--out", default="frame.jpg")
    sn.set_defaults(func=cmd_snapshot)

    rp = sub.add_parser("report", help="PNG plots from a frames.jsonl (or a run folder)")
    rp.add_argument("log")
    rp.add_argument("--out", help="folder (default: beside the log)")
    rp.set_defaults(func=cmd_report)

    b = sub.add_parser("benchmark", help="capture-to-setpoint latency with the default model")
    b.add_argument("--frames", type=int, default=300)
    b.add_argument("--width", type=int, default=1280)
    b.add_argument("--height", type=int, default=720)
    b.add_argument("--tracker", default="tsiamtpn", choices=("tsiamtpn", "oracle"))
    b.add_argument("--json")
    b.add_argument("overrides", nargs="*", help="section.option=value, e.g. tracker.threads=2")
    b.set_defaults(func=cmd_benchmark)

    so = sub.add_parser("soak", help="long simulated flight: memory and latency must not grow")
    so.add_argument("--minutes", type=above_zero, default=30.0, help="simulated minutes")
    so.add_argument("--speed", type=above_zero, default=4.0, help="simulated seconds per wall second")
    so.add_argument("--out", default="runs/soak")
    so.add_argument("--tracker", default="oracle", choices=("tsiamtpn", "oracle"))
    so.add_argument("--json")
    so.set_defaults(func=cmd_soak)

    sub.add_parser("options", help="list every config option (control.* included)").set_defaults(
        func=cmd_options
    )
    return p


def _joined_negative_values(argv: list[str]) -> list[str]:
    """``--box -5,10,100,100`` as ``--box=-5,10,100,100``: argparse takes a value that starts with
    "-" (a box or point left of or above the frame's corner) for an option, and said "expected one
    argument"."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        negative = i + 1 < len(argv) and re.match(r"-[0-9.]", argv[i + 1]) is not None
        if argv[i] in ("--box", "--xy") and negative:  # not an option: "--box --norm" stays an error
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


OPERATOR_COMMANDS = ("track", "point", "stop", "status", "snapshot")


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(_joined_negative_values(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        if args.command in OPERATOR_COMMANDS:
            print("interrupted: the command may or may not have reached the daemon", file=sys.stderr)
        else:
            print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        print("error: connection closed by the other side", file=sys.stderr)  # a socket's
        return 1
    except Exception as exc:
        if args.verbose:
            raise
        # a key or model file to mend (the simulator and demo paths raise these too)
        if isinstance(exc, CONFIG_ERRORS) or exc.__class__.__name__ in ("SecurityError", "WeightsError"):
            print(f"config error: {exc}", file=sys.stderr)
            return 2
        if exc.__class__.__name__ == "LinkError":  # e.g. the simulator's UDP port already in use
            print(f"cannot start: {exc}", file=sys.stderr)
            return 1
        if exc.__class__.__name__ == "ClientError" or isinstance(exc, OSError):
            # the client's side: a snapshot into a missing folder, a refused TCP connection
            print(f"error: {exc}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
