"""Seed 002: HNNet finds the cricothyroid membrane (CTM) in RGB-D, and a DDPG+HER policy drives a
Kinova JACO arm there through its joints, in MuJoCo.

Two halves meet in the integrated loop (``sim cricothyrotomy``): the neck renders and the keypoint
network (``synth neck``, ``train hnnet``, scored by the shared ``eval --metric pd``), and the
reaching environment and policy (``train reach``, ``eval --metric reach``). See docs/CRICOTHYROTOMY.md.
"""
from surgkit.models.registry import System

SYSTEM = System(
    name="cricothyrotomy",
    title="seed 002: neck RGB-D renders, HNNet keypoints, DDPG+HER reaching with the JACO arm",
    models={"reach_actor": "surgkit.systems.cricothyrotomy.reach_policy", "hnnet": "surgkit.systems.cricothyrotomy.models.hnnet"},
    metrics={"reach": "surgkit.systems.cricothyrotomy.reach_eval:evaluate"},
    cli="surgkit.systems.cricothyrotomy.cli",
)
