"""T-SiamTPN single-object tracker: model, runtime, training and evaluation.

This package knows images and boxes only; nothing here knows about drones or MAVLink.
"""
