"""Simulator-only: scenes built on ``sim_tests.world`` (textured ground, person/car, props)."""

from __future__ import annotations

import numpy as np

from sim_tests.fake_autopilot import VehicleSnapshot
from sim_tests.world import (
    Actor,
    CameraRig,
    DronePose,
    Intrinsics,
    Prop,
    Stop,
    Straight,
    TargetPath,
    TruthState,
    Turn,
    World,
    car,
    person,
    tree,
)
from sim_tests.world.paths import Segment
from tracker.types import Box


class WorldScene:
    """Renders ``world`` through ``rig`` from the fake autopilot's vehicle pose.

    The truth box handed on (what the oracle tracker reports) is the whole target's, or with
    ``visible_truth`` the part of it in view while it is partly hidden: the box a real tracker
    draws around a person whose legs a wall hides.
    """

    def __init__(self, world: World, rig: CameraRig, visible_truth: bool = False) -> None:
        # the daemon is configured with the field of view and the mount pitch only (sim_config): a
        # mount yawed 10° had rendered a target the daemon placed 10° off, without a word
        if rig.mount_yaw_deg or rig.mount_roll_deg or rig.stabilized or any(rig.offset_body_m):
            raise ValueError(
                "WorldScene: the daemon is told the camera's field of view and mount pitch only; "
                "a rig with mount yaw or roll, stabilization or an offset is not one it can be told"
            )
        self.world = world
        self.rig = rig
        self.visible_truth = visible_truth
        self.hfov_deg = rig.intrinsics.hfov_deg
        self.mount_pitch_deg = rig.mount_pitch_deg
        self.image_size = (rig.intrinsics.width_px, rig.intrinsics.height_px)
        self.last_truth_state = ""

    def render(self, t_s: float, vehicle: VehicleSnapshot) -> tuple[np.ndarray, Box | None]:
        frame = self.world.render(t_s, DronePose.from_vehicle(vehicle), self.rig)
        truth = frame.truth
        self.last_truth_state = truth.state.value
        if self.visible_truth and truth.state is TruthState.PARTIAL:
            return frame.image_rgb, truth.visible_box
        return frame.image_rgb, truth.box

    def target_position_ned_m(self, t_s: float) -> tuple[float, float, float]:
        p = self.world.target.placement(t_s)
        return (p.north_m, p.east_m, 0.0)


def demo_scene(
    kind: str = "walker",
    width_px: int = 1280,
    height_px: int = 720,
    hidden: tuple[tuple[float, float], ...] = (),
    hfov_deg: float = 80.0,
    mount_pitch_deg: float = -35.0,
) -> WorldScene:
    """About a minute of a person walking (or a car driving) a loop with turns and a stop, 12 m ahead
    of the drone at the start, with trees near the path, seen by a camera of ``hfov_deg`` pitched
    ``mount_pitch_deg``."""
    if kind == "car":
        path = TargetPath(
            (12.0, 0.0),
            heading_deg=0.0,
            speed_m_s=0.0,
            start_time_s=3.0,
            segments=[
                Straight(4.0, speed_m_s=8.0),
                Straight(6.0),
                Turn(9.0, rate_deg_s=10.0),
                Straight(10.0),
                Turn(9.0, rate_deg_s=-10.0),
                Straight(30.0),
            ],
        )
        body = car()
    else:
        path = TargetPath(
            (12.0, 0.0),
            heading_deg=0.0,
            speed_m_s=1.5,
            start_time_s=3.0,
            segments=[
                Straight(15.0),
                Turn(6.0, rate_deg_s=15.0),
                Straight(10.0),
                Stop(4.0),
                Straight(8.0),
                Turn(6.0, rate_deg_s=-15.0),
                Straight(30.0),
            ],
        )
        body = person()
    props = (Prop(tree(), 30.0, -9.0), Prop(tree(), 45.0, 10.0), Prop(tree(), 20.0, 14.0))
    world = World(Actor(body, path, hidden=hidden), props=props)
    rig = CameraRig(Intrinsics.from_hfov(width_px, height_px, hfov_deg), mount_pitch_deg=mount_pitch_deg)
    return WorldScene(world, rig)


def loop_scene(duration_s: float, width_px: int = 640, height_px: int = 360) -> WorldScene:
    """A person walking an oval (20 m legs, 180° turns) for ``duration_s``: the soak's endless target."""
    lap: list[Segment] = [
        Straight(14.0),
        Turn(12.0, rate_deg_s=15.0),
        Straight(14.0),
        Turn(12.0, rate_deg_s=15.0),
    ]
    laps = int(duration_s // 52.0) + 1
    path = TargetPath((12.0, 0.0), heading_deg=0.0, speed_m_s=1.5, start_time_s=3.0, segments=lap * laps)
    world = World(Actor(person(), path))
    rig = CameraRig(Intrinsics.from_hfov(width_px, height_px, 80.0), mount_pitch_deg=-35.0)
    return WorldScene(world, rig)
