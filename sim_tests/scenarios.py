"""Ready scenarios for closed-loop tests and the demo: walker, car, 1 s occlusion, target gone, look-alike.

Each :class:`Scenario` carries the world, the camera rig, where the drone starts (behind the target,
facing it) and the nominal follow geometry. Occlusion times are those an ideal follower (holding
``follow_distance_m`` behind and ``follow_height_m`` above the target) would see; a real closed loop
lags a little, so tests should allow some slack. World time 0 = scenario start.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
from tqdm import tqdm

from sim_tests.fake_autopilot import FakeAutopilot
from sim_tests.world import (
    Actor,
    CameraRig,
    DronePose,
    GroundSpec,
    Intrinsics,
    Prop,
    SpeedChange,
    Stop,
    Straight,
    TargetPath,
    Turn,
    World,
    car,
    person,
    slab,
    tree,
)

log = logging.getLogger(__name__)

CAMERA = CameraRig(Intrinsics.from_hfov(1280, 720, 80.0), mount_pitch_deg=-35.0)
FOOTPATH_EAST_M = -14.0  # the default ground's footpath
RIGHT_LANE_EAST_M = 1.75  # north-bound lane of the default ground's road
DEFAULT_GROUND = GroundSpec()


@dataclass(frozen=True)
class Scenario:
    """One closed-loop set-up. ``target_class`` is "person" or "car"; ``occlusions_s`` lists (start,
    end) world times when the target is fully hidden for an ideal follower; ``gone_after_s`` is when
    the target leaves the world for good (None = never)."""

    name: str
    description: str
    world: World
    rig: CameraRig
    drone_start_ned_m: tuple[float, float, float]
    drone_start_yaw_rad: float
    duration_s: float
    target_class: str
    target_speed_m_s: float
    follow_distance_m: float
    follow_height_m: float
    occlusions_s: tuple[tuple[float, float], ...] = ()
    gone_after_s: float | None = None

    def scaled(self, factor: float) -> Scenario:
        """The same scenario rendered at ``factor`` times the camera resolution."""
        return dataclasses.replace(self, rig=self.rig.scaled(factor))

    def ideal_drone_pose(self, t_s: float) -> DronePose:
        """Where an ideal follower would be: ``follow_distance_m`` behind the target along its
        heading, ``follow_height_m`` up, facing the same way, level."""
        st = self.world.target.path.state_at(t_s)
        d = self.follow_distance_m
        return DronePose(
            (
                st.north_m - d * math.cos(st.heading_rad),
                st.east_m - d * math.sin(st.heading_rad),
                -self.follow_height_m,
            ),
            yaw_rad=st.heading_rad,
        )


def _behind(path: TargetPath, distance_m: float, height_m: float) -> tuple[float, float, float]:
    st = path.state_at(0.0)
    return (
        st.north_m - distance_m * math.cos(st.heading_rad),
        st.east_m - distance_m * math.sin(st.heading_rad),
        -height_m,
    )


def _walker_scenario(name: str, doc: str | None, path: TargetPath, world: World, **extra: Any) -> Scenario:
    """A person scenario followed from 10 m behind at 8 m height, from the path's start to its end."""
    return Scenario(
        name,
        doc or "",
        world,
        CAMERA,
        _behind(path, 10.0, 8.0),
        0.0,
        path.duration_s,
        "person",
        1.5,
        10.0,
        8.0,
        **extra,
    )


def walker(ground: GroundSpec = DEFAULT_GROUND) -> Scenario:
    """A person walking 1.5 m/s along a footpath, stopping, turning left and jogging."""
    path = TargetPath(
        (10.0, FOOTPATH_EAST_M),
        0.0,
        1.5,
        [
            Straight(10.0),
            Stop(2.0),
            Straight(5.0),
            Turn(4.0, -22.5),
            Straight(6.0),
            SpeedChange(2.0, 2.5),
            Straight(5.0),
        ],
    )
    world = World(Actor(person(), path), props=(Prop(tree(), 30.0, FOOTPATH_EAST_M + 9.0),), ground=ground)
    return _walker_scenario("walker", walker.__doc__, path, world)


CAR_SEGMENTS = (
    Straight(6.0),
    SpeedChange(3.0, 12.0),
    Straight(4.0),
    SpeedChange(3.0, 5.0),
    Turn(6.0, 15.0),
    SpeedChange(3.0, 8.0),
    Straight(4.0),
    SpeedChange(2.0, 0.0),
    Stop(3.0),
    SpeedChange(3.0, 8.0),
    Straight(4.0),
)
CAR_TURN_END = 5  # index of the segment after the right turn


def car_chase(ground: GroundSpec = DEFAULT_GROUND) -> Scenario:
    """A car at 8 m/s in the right lane, speeding up, braking, turning right into the cross road,
    stopping, going on."""
    # Start where the right turn ends in the east-bound lane of the next cross road ahead.
    probe = TargetPath((0.0, RIGHT_LANE_EAST_M), 0.0, 8.0, list(CAR_SEGMENTS[:CAR_TURN_END]))
    turn_north_m = probe.state_at(probe.duration_s).north_m
    road_north_m = ground.roads_north_m[0] + ground.extent_m * math.ceil(
        (turn_north_m - ground.roads_north_m[0]) / ground.extent_m
    )
    start_north_m = road_north_m - RIGHT_LANE_EAST_M - turn_north_m
    path = TargetPath((start_north_m, RIGHT_LANE_EAST_M), 0.0, 8.0, list(CAR_SEGMENTS))
    world = World(Actor(car(), path), ground=ground)
    return Scenario(
        "car",
        car_chase.__doc__ or "",
        world,
        CAMERA,
        _behind(path, 18.0, 12.0),
        0.0,
        path.duration_s,
        "car",
        8.0,
        18.0,
        12.0,
    )


OCCLUDER_NORTH_M = 27.0


def walker_occluded(ground: GroundSpec = DEFAULT_GROUND) -> Scenario:
    """A person walking 1.5 m/s straight under a footbridge: fully hidden for about 1 s."""
    path = TargetPath((10.0, FOOTPATH_EAST_M), 0.0, 1.5, [Straight(30.0)])
    bridge = Prop(slab(2.3, 6.0, 2.4, 0.5), OCCLUDER_NORTH_M, FOOTPATH_EAST_M)
    world = World(Actor(person(), path), props=(bridge,), ground=ground)
    # The occlusion window was measured with the ideal follower (see the scenario tests).
    hidden = ((12.5, 13.5),)
    return _walker_scenario("walker_occluded", walker_occluded.__doc__, path, world, occlusions_s=hidden)


def walker_gone(ground: GroundSpec = DEFAULT_GROUND) -> Scenario:
    """A person walking 1.5 m/s who vanishes for good after 10 s."""
    path = TargetPath((10.0, FOOTPATH_EAST_M), 0.0, 1.5, [Straight(25.0)])
    world = World(Actor(person(), path, hidden=((10.0, math.inf),)), ground=ground)
    return _walker_scenario("walker_gone", walker_gone.__doc__, path, world, gone_after_s=10.0)


def walker_with_lookalike(ground: GroundSpec = DEFAULT_GROUND) -> Scenario:
    """A person walking north while a look-alike in the same clothes walks south 1.5 m beside them."""
    path = TargetPath((10.0, FOOTPATH_EAST_M), 0.0, 1.5, [Straight(25.0)])
    twin = Actor(person(), TargetPath((40.0, FOOTPATH_EAST_M + 1.5), 180.0, 1.5, [Straight(25.0)]))
    world = World(Actor(person(), path), distractors=(twin,), ground=ground)
    return _walker_scenario("walker_lookalike", walker_with_lookalike.__doc__, path, world)


def hovering_autopilot(scenario: Scenario, personality: str = "arducopter", **kwargs: Any) -> FakeAutopilot:
    """A fake autopilot (not started yet) armed and hovering at the scenario's start, facing the
    target, in its hold mode (LOITER / AUTO.LOITER). ``kwargs`` go to :class:`FakeAutopilot`
    (``clock="stepped"``, ``port``, ...)."""
    n, e, d = scenario.drone_start_ned_m
    ap = FakeAutopilot(
        personality, start_position_ned_m=(n, e, 0.0), start_yaw_rad=scenario.drone_start_yaw_rad, **kwargs
    )
    if not (ap.set_mode(ap.personality.hold_mode) and ap.arm() and ap.takeoff(-d, teleport=True)):
        raise RuntimeError(
            f"could not put the {personality} fake in the air: mode {ap.mode}, armed {ap.armed}"
        )
    return ap


SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "walker": walker,
    "car": car_chase,
    "walker_occluded": walker_occluded,
    "walker_gone": walker_gone,
    "walker_lookalike": walker_with_lookalike,
}


def _preview(name: str, out: Path, fps: float, scale: float, seconds: float | None) -> int:
    """Render a scenario seen by the ideal follower to a video, truth box drawn (yellow = visible)."""
    sc = SCENARIOS[name]().scaled(scale)
    k = sc.rig.intrinsics
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"mp4v"), fps, (k.width_px, k.height_px))
    if not writer.isOpened():
        raise OSError(f"cannot write video {out}")
    n = round((sc.duration_s if seconds is None else seconds) * fps)
    try:
        for i in tqdm(range(n), desc=name, unit="frame"):
            frame = sc.world.render(i / fps, sc.ideal_drone_pose(i / fps), sc.rig)
            img = cv2.cvtColor(frame.image_rgb, cv2.COLOR_RGB2BGR)
            box = frame.truth.box
            if box is not None:
                colour = (0, 255, 255) if frame.truth.state == "visible" else (0, 165, 255)
                cv2.rectangle(
                    img, (round(box.x), round(box.y)), (round(box.x + box.w), round(box.y + box.h)), colour, 1
                )
            cv2.putText(
                img,
                f"{frame.t_s:5.1f} s {frame.truth.state}",
                (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5,
                (255, 255, 255),
                1,
            )
            writer.write(img)
    finally:
        writer.release()
    log.info("wrote %d frames of %s to %s", n, name, out)
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m sim_tests.scenarios", description="List or preview the scenarios."
    )
    ap.add_argument(
        "scenario", nargs="?", choices=sorted(SCENARIOS), help="scenario to render (none: list them)"
    )
    ap.add_argument("--out", type=Path, default=Path("scenario.mp4"))
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--scale", type=float, default=0.5, help="fraction of the 1280x720 camera resolution")
    ap.add_argument("--seconds", type=float, default=None, help="render only the first N seconds")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.scenario is None:
        for name, make in SCENARIOS.items():
            log.info("%-18s %s", name, (make.__doc__ or "").strip().splitlines()[0])
        return 0
    _preview(args.scenario, args.out, args.fps, args.scale, args.seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
