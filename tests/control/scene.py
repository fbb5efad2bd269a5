"""A static scene for controller tests: a hovering vehicle and a person ahead of it."""

from __future__ import annotations

import math

import numpy as np

from control.bearing import BearingModel
from control.config import ControlConfig
from control.types import AttitudeSample, TargetObservation, VehicleState
from tests.control.kinematic_world import PERSON, box_corners, project_box


class Scene:
    def __init__(self, cfg: ControlConfig, distance_m: float = 10.0, height_m: float = 8.0) -> None:
        self.cfg = cfg
        self.model = BearingModel(cfg.camera)
        self.drone = np.array([0.0, 0.0, -height_m])
        self.target = np.array([distance_m, 0.0])
        self.height_m = height_m

    def attitude(self, t: float) -> AttitudeSample:
        return AttitudeSample(t, 0.0, 0.0, 0.0)

    def vehicle(self, t: float, *, follow: bool = True, armed: bool = True) -> VehicleState:
        return VehicleState(t, self.height_m, (0.0, 0.0, 0.0), follow, armed, self.attitude(t))

    def observation(self, t: float, confidence: float = 0.9, state: str = "tracking") -> TargetObservation:
        box = project_box(self.model, self.drone, (0.0, 0.0, 0.0), box_corners(self.target, 0.0, PERSON))
        assert box is not None
        x, y, w, h = box
        return TargetObservation(x, y, w, h, confidence, t, tracker_state=state, target_class="person")

    def expected_bearing_deg(self) -> tuple[float, float]:
        d = np.array([self.target[0], self.target[1], 0.0]) - self.drone
        return math.degrees(math.atan2(d[1], d[0])), math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1])))
