"""Seed 004's RRP SCARA: FK/IK round trips, both elbows, joint limits, H and back-projection."""
from __future__ import annotations

import math

import numpy as np
import pytest

from surgkit.core.errors import SurgkitError
from surgkit.data.camera_model import CameraGeometry
from surgkit.systems.detection.scara import Scara, backproject, rigid_inverse

ARM = Scara()


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    lims = np.array([ARM.theta1_range, ARM.theta2_range, ARM.d_range])
    return rng.uniform(lims[:, 0], lims[:, 1], size=(n, 3))


def test_fk_ik_round_trip_both_elbows():
    rng = np.random.default_rng(0)
    worst, n_two = 0.0, 0
    for q in _random_q(rng, 2000):
        p = ARM.fk(q)
        sols = ARM.ik_all(p)
        assert sols, f"no IK for a point FK reached from {q}"
        # the solution of q's own elbow is q itself (theta1 up to a full turn)
        own = ARM.ik(p, elbow=1 if q[1] >= 0 else -1)
        assert np.allclose(np.angle(np.exp(1j * (own[:2] - q[:2]))), 0, atol=1e-7) and abs(own[2] - q[2]) < 1e-12
        for s in sols:
            assert ARM.within_limits(s)
            worst = max(worst, float(np.max(np.abs(ARM.fk(s) - p))))
        if len(sols) == 2:
            n_two += 1
            assert np.sign(sols[0][1]) != np.sign(sols[1][1])
    assert worst < 1e-9, worst
    assert n_two > 1000  # most reachable points have both elbows within the limits


def test_ik_cartesian_points_and_hand_worked_case():
    # q = 0: link 1 and link 2 along +x, tool at (a + l, 0, b - h)
    assert np.allclose(ARM.fk([0, 0, 0]), [ARM.a + ARM.l, 0, ARM.b - ARM.h])
    # theta2 = 90 deg: tool at (a, l, ...)
    assert np.allclose(ARM.fk([0, math.pi / 2, 0.1]), [ARM.a, ARM.l, ARM.b - ARM.h - 0.1])
    rng = np.random.default_rng(1)
    for _ in range(500):
        r = rng.uniform(0.2, ARM.a + ARM.l - 1e-6)
        phi = rng.uniform(-math.pi * 0.8, math.pi * 0.8)
        p = np.array([r * math.cos(phi), r * math.sin(phi), rng.uniform(0.11, 0.35)])
        for s in ARM.ik_all(p):
            assert np.max(np.abs(ARM.fk(s) - p)) < 1e-9


def test_limits_refused_with_a_clear_error():
    with pytest.raises(SurgkitError, match="out of reach"):
        ARM.ik([1.0, 0.0, 0.2])
    with pytest.raises(SurgkitError, match="out of reach"):
        ARM.ik([0.01, 0.0, 0.2])
    with pytest.raises(SurgkitError, match=r"needs d = .* outside its limits"):
        ARM.ik([0.5, 0.0, 0.5])  # above the retracted tool
    with pytest.raises(SurgkitError, match=r"needs d = .* outside its limits"):
        ARM.ik([0.5, 0.0, -0.1])  # below the quill's stroke
    # theta2 near +-180 deg (link 2 folded back) is beyond theta2's +-150 deg
    p_folded = ARM.fk([0.0, math.radians(170), 0.1])
    assert ARM.ik_all(p_folded) == []
    with pytest.raises(SurgkitError, match="theta2"):
        ARM.ik(p_folded, elbow=1)
    with pytest.raises(SurgkitError, match="elbow"):
        ARM.ik([0.5, 0.0, 0.2], elbow=0)


def test_camera_transform_matches_eqs_7_to_9():
    q = np.array([0.3, -0.8, 0.05])
    T = ARM.camera_pose(q)
    # eq. 7: T1 T2 = H^-1; eq. 9 ends in Rx(pi), so the optical axis points straight down
    assert np.allclose(T[:3, 2], [0, 0, -1])
    ang = q[0] + q[1]
    centre = [ARM.a * math.cos(q[0]) + ARM.c * math.cos(ang), ARM.a * math.sin(q[0]) + ARM.c * math.sin(ang),
              ARM.b - ARM.e]
    assert np.allclose(T[:3, 3], centre)
    assert np.allclose(ARM.H(q) @ T, np.eye(4), atol=1e-12)
    assert np.allclose(rigid_inverse(ARM.H(q)), T)
    # the camera's optical centre placed by ik_camera
    qc = ARM.ik_camera([0.42, 0.1], elbow=-1)
    assert np.allclose(ARM.camera_pose(qc)[:2, 3], [0.42, 0.1])


def test_backproject_eq5_and_to_base():
    geom = CameraGeometry.from_fovy(59.5, 128, 128)
    q = np.array([0.2, 0.9, 0.0])
    rng = np.random.default_rng(2)
    p_base = np.column_stack([rng.uniform(0.2, 0.5, 50), rng.uniform(-0.2, 0.2, 50), rng.uniform(0.1, 0.2, 50)])
    p_cam = ARM.base_to_camera(q, p_base)
    uv = geom.project(p_cam)
    back = backproject(geom, uv[:, 0], uv[:, 1], p_cam[:, 2], q=q)
    assert np.max(np.abs(back - p_base)) < 1e-12
    # eq. 5 by hand: the principal point at depth Z is on the optical axis
    assert np.allclose(backproject(geom, geom.cx, geom.cy, 0.3), [0, 0, 0.3])
