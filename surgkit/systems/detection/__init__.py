"""Seed 004: a MuJoCo conveyor seen by an RGB-D camera on an RRP SCARA (eqs. 4-9).

The scene (conveyor, objects of three classes and look-alikes, the SCARA with position servos
and a suction cup), its image set (``synth conveyor``), the camera calibration (``calibrate``)
and the detector (``train detector``: torchvision's Faster R-CNN; scored by the shared
``eval --metric map``, which calls the model module's ``predict_boxes``). The arm's kinematics
are :mod:`surgkit.systems.detection.scara`; the closed loop that sorts, stacks and packs what the
detector finds (``sim conveyor``) is :mod:`surgkit.systems.detection.closed_loop`.
"""
from surgkit.models.registry import System

SYSTEM = System(
    name="detection",
    title="seed 004: conveyor images from a SCARA's RGB-D camera, SCARA kinematics, calibration, Faster R-CNN, "
          "closed-loop sort/stack/pack",
    models={"detector": "surgkit.systems.detection.models.detector"},  # torchvision Faster R-CNN, 128 px
    cli="surgkit.systems.detection.cli",
    demo=(("detection (seed 004): synth conveyor -> Faster R-CNN briefly -> mAP -> closed-loop sort (and oracle)",
           "surgkit.systems.detection.demo:demo_step"),),
)
