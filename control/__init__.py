"""Tracked box + vehicle state → filtered bearing and range → safe body-frame velocity setpoints.

Knows geometry, time and limits; nothing of MAVLink or torch. The daemon calls
``FollowController.update`` every tick; see ``control/types.py`` for the plain data in and out.
"""

from control.config import ControlConfig, ControlConfigError
from control.controller import FollowController
from control.types import AttitudeSample, FollowState, Setpoint, TargetObservation, VehicleState

__all__ = [
    "AttitudeSample",
    "ControlConfig",
    "ControlConfigError",
    "FollowController",
    "FollowState",
    "Setpoint",
    "TargetObservation",
    "VehicleState",
]
