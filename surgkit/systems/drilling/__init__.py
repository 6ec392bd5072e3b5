"""Seed 003: eggshell drilling in MuJoCo, a cranial window cut by a 1 mm burr seen by a side camera.

The simulator (shell depth map eroded by the burr, seeded disturbances, exact success criteria),
the scripted expert and its demonstrations (``synth drilling``), and the closed loop on seeded
test shells (``sim drilling``).  Its controllers are its own table
(:data:`surgkit.systems.drilling.closed_loop.CONTROLLERS`), not the shared registry's, whose
controllers drive the endoscope in ``sim camera``.  See docs/DRILLING.md.
"""
from surgkit.models.registry import System

SYSTEM = System(
    name="drilling",
    title="seed 003: eggshell drilling simulator, expert demonstrations, HECO and the VAE, CLC",
    models={"heco": "surgkit.systems.drilling.models.heco", "vae": "surgkit.systems.drilling.models.vae"},
    metrics={"jerk": "surgkit.systems.drilling.evaluate:evaluate_jerk",
             "latent-tsne": "surgkit.systems.drilling.evaluate:evaluate_tsne"},
    cli="surgkit.systems.drilling.cli",
    demo=(("drilling (seed 003): synth drilling -> HECO briefly -> jerk -> closed loop (expert, CLC, HECO)",
           "surgkit.systems.drilling.demo:demo_step"),),
)
