"""Simulated world for closed-loop tests: a drone camera's view of a textured ground plane with a
moving target (person or car), look-alike distractors and occluders, plus per-frame ground truth.

Typical use::

    from sim_tests.world import CameraRig, DronePose, Intrinsics, World, Actor, TargetPath, Straight, person

    walker = TargetPath((10.0, 0.0), heading_deg=0.0, speed_m_s=1.5, segments=[Straight(20.0)])
    world = World(Actor(person(), walker))
    rig = CameraRig(Intrinsics.from_hfov(1280, 720, 80.0), mount_pitch_deg=-35.0)
    frame = world.render(t_s=1.0, drone=DronePose((0.0, 0.0, -10.0)), rig=rig)
    frame.image_rgb, frame.truth.box, frame.truth.state
"""

from sim_tests.world.camera import CameraPose, CameraRig, DronePose, Intrinsics
from sim_tests.world.objects import Actor, Body, BoxPart, Prop, car, person, slab, tree, wall
from sim_tests.world.paths import SpeedChange, Stop, Straight, TargetPath, Turn
from sim_tests.world.render import RenderedFrame, TargetTruth, TruthState, World
from sim_tests.world.textures import GroundSpec, GroundTexture, ground_texture

__all__ = [
    "Actor",
    "Body",
    "BoxPart",
    "CameraPose",
    "CameraRig",
    "DronePose",
    "GroundSpec",
    "GroundTexture",
    "Intrinsics",
    "Prop",
    "RenderedFrame",
    "SpeedChange",
    "Stop",
    "Straight",
    "TargetPath",
    "TargetTruth",
    "TruthState",
    "Turn",
    "World",
    "car",
    "ground_texture",
    "person",
    "slab",
    "tree",
    "wall",
]
