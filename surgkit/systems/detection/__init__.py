"""Seed 004: a MuJoCo conveyor seen by an RGB-D camera on an RRP SCARA (eqs. 4-9).

The scene (conveyor, objects of three classes and look-alikes, the SCARA with position servos
and a suction cup), its image set (``synth conveyor``) and the camera calibration
(``calibrate``).  The arm's kinematics are :mod:`surgkit.systems.detection.scara`.
"""
from surgkit.models.registry import System

SYSTEM = System(
    name="detection",
    title="seed 004: conveyor images from a SCARA's RGB-D camera, SCARA kinematics, calibration",
    cli="surgkit.systems.detection.cli",
)
