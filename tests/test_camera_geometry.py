import numpy as np

from surgkit.core.geometry import DEFAULT_CAMERA, KEYHOLE_M, ecm_pose_towards, look_rotation, rodrigues_between


def test_rodrigues_maps_c_onto_g_and_is_a_rotation():
    rng = np.random.default_rng(1)
    for _ in range(50):
        c, g = rng.normal(size=3), rng.normal(size=3)
        R = rodrigues_between(c, g)
        assert np.allclose(R @ (c / np.linalg.norm(c)), g / np.linalg.norm(g), atol=1e-9)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(rodrigues_between(np.array([0, 0, 1.0]), np.array([0, 0, 2.0])), np.eye(3))
    R = rodrigues_between(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))
    assert np.allclose(R @ [0, 0, 1.0], [0, 0, -1.0])


def test_pose_keeps_optical_axis_through_keyhole():
    R_cur = look_rotation(np.array([0.0, 0.3, -1.0]))
    b = KEYHOLE_M + 0.05 * R_cur[:, 2]
    p = np.array([0.02, 0.01, 0.03])
    T = ecm_pose_towards(p, b, R_cur)
    axis = T[:3, 2]
    assert np.allclose(axis, (p - KEYHOLE_M) / np.linalg.norm(p - KEYHOLE_M), atol=1e-9)


def test_projection_hand_worked():
    cam = DEFAULT_CAMERA
    R = look_rotation(np.array([0.0, 0.0, -1.0]))  # looking straight down
    pos = np.array([0.0, 0.0, 0.1])
    uv, front = cam.project(np.array([[0.0, 0.0, 0.0]]), pos, R)
    assert front[0] and np.allclose(uv[0], [cam.cx, cam.cy])
    # a point at the top edge of the vertical FOV: tan(30 deg) * 0.1 m away along image -y
    edge = np.tan(np.deg2rad(cam.fovy_deg / 2)) * 0.1
    uv, _ = cam.project(np.array([[0.0, edge * 0.999, 0.0]]), pos, R)  # world +y is image up
    assert abs(uv[0, 1] - 0.0) < 1.0
    assert cam.in_view(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.2]]), pos, R).tolist() == [True, False]
