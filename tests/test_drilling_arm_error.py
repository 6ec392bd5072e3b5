"""The low-precision arm of seed 003 §IV-C: a slow positioning error its encoders do not see."""
import math

import numpy as np
import pytest

from conftest import run_cli
from surgkit.systems.drilling.config import DrillConfig, sample_shell
from surgkit.systems.drilling.loop import observation
from surgkit.systems.drilling.scene import DrillSim

HOME = np.array([0.0, 0.0, 1.0e-3])  # 1 mm above the apex: no contact with the shell


def _hold(cfg: DrillConfig, ticks: int):
    """True burr, encoder burr and arm error after each of ``ticks`` ticks holding HOME."""
    sim = DrillSim(cfg, sample_shell(3, cfg=cfg))
    try:
        sim.reset(HOME)
        out = []
        for i in range(ticks):
            sim.tick(HOME)
            out.append((sim.burr(), observation(sim, i, None)["burr_m"], sim.arm_error()))
        return [np.array(c) for c in zip(*out)]
    finally:
        sim.close()


def test_an_exact_stage_has_no_error_and_its_encoders_read_the_true_burr():
    true, enc, err = _hold(DrillConfig(), 20)
    assert np.all(err == 0.0)
    np.testing.assert_array_equal(enc, true)


def test_the_arm_error_moves_the_burr_where_the_encoders_do_not_see_it():
    A = 20e-6
    true, enc, err = _hold(DrillConfig(arm_error_m=A, vibration_m=(0.0, 0.0)), 120)  # 60 s
    settled = slice(10, None)  # after the 15 Hz servo settled from reset
    # the burr sits at the command plus the error (to the servo's lag of a slow sinusoid, < 1 um) ...
    np.testing.assert_allclose(true[settled] - HOME, err[settled], atol=1e-6)
    # ... while the encoders report the command
    np.testing.assert_allclose(enc[settled], np.broadcast_to(HOME, enc[settled].shape), atol=1e-6)
    assert np.abs(err).max() <= math.sqrt(2) * A + 1e-12
    assert np.abs(err).max() > 0.5 * A  # over 60 s the error does reach the amplitude's order
    # slow: at most 2 pi sqrt(2) A / 20 s per second, i.e. under 5 um per 0.5 s tick
    assert np.abs(np.diff(err, axis=0)).max() < 2 * math.pi * math.sqrt(2) * A / 20.0 * 0.5 + 1e-12


def test_cli_refuses_a_negative_arm_error(tmp_path):
    code, _, err = run_cli("sim", "drilling", "--controller", "expert", "--shells", "1", "--arm-error-um", "-1",
                           "--json-out", tmp_path / "r.json")
    assert code == 2 and "--arm-error-um" in err and not (tmp_path / "r.json").exists()
