"""Seed 000: a dense net and a GRU that place the endoscope (ECM) from the two tool tips.

Its teacher (the rule-based autocamera), the joystick operator and the SCAN baseline are
streaming policies here too; the closed loop in MuJoCo (``sim camera``) drives every registered
camera controller.
"""
from surgkit.models.registry import System

SYSTEM = System(
    name="camera",
    title="seed 000: dense net and GRU place the ECM from the two tool tips",
    models={"dense": "surgkit.systems.camera.models.dense", "gru": "surgkit.systems.camera.models.gru"},
    metrics={"euclid": "surgkit.systems.camera.eval:evaluate"},
    controllers={
        "static": "surgkit.systems.camera.policies.static:make",
        "autocamera": "surgkit.systems.camera.policies.autocamera:make",
        "scan": "surgkit.systems.camera.policies.scan:make",
        "joystick": "surgkit.systems.camera.policies.joystick:make",
        "dense": "surgkit.systems.camera.policies.learned:dense_policy",
        "gru": "surgkit.systems.camera.policies.learned:gru_policy",
    },
    cli="surgkit.systems.camera.cli",
    demo=(("camera (seed 000): synth 10 min -> train dense + GRU briefly -> euclid scores",
           "surgkit.systems.camera.eval:demo_step"),
          ("closed loop (MuJoCo): static/autocamera/scan (+dense/gru demo checkpoints) on 8 s of synthetic motion",
           "surgkit.systems.camera.sim_demo:demo_step")),
)
