"""Seed 001: GRACE's per-arm LSTM gesture recognition and its gesture-aware camera laws."""
from surgkit.models.registry import System

SYSTEM = System(
    name="gestures",
    title="seed 001: GRACE per-arm LSTM gesture recognition and camera laws",
    models={"gesture_lstm": "surgkit.systems.gestures.models.lstm",
            "gesture_mstcn": "surgkit.systems.gestures.models.mstcn",
            "gesture_gru": "surgkit.systems.gestures.models.gru"},
    metrics={"f1": "surgkit.systems.gestures.eval:evaluate"},
    controllers={"grace": "surgkit.systems.gestures.policies:make"},
    cli="surgkit.systems.gestures.cli",
    demo=(("gestures (GRACE): synth suturing -> per-arm LSTMs, one LOUO fold -> online macro F1",
           "surgkit.systems.gestures.eval:demo_step"),),
)
