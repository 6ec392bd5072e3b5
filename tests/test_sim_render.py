"""Tools-in-view from geometry agrees with a segmentation render; the video writer works."""
import numpy as np
import pytest

from surgkit.sim.config import SceneConfig
from surgkit.sim.loop import CameraSim
from surgkit.sim.metrics import tools_in_view


@pytest.fixture(autouse=True, scope="module")
def _needs_headless_gl():
    """Skip (with the reason) on machines without an EGL/OSMesa OpenGL; the metrics never need it."""
    from surgkit.core.errors import SurgkitError
    from surgkit.sim.video import make_renderer

    try:
        make_renderer(CameraSim(SceneConfig()), 32, 24).close()
    except SurgkitError as e:
        pytest.skip(str(e))


def _tip_pixels(seg, geom_id):
    import mujoco

    mask = (seg[..., 0] == geom_id) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    ys, xs = np.nonzero(mask)
    return xs, ys


# (scope, psm1, psm2, look-at, distance): both tips in view, or one past the top, bottom, right or left edge
POSES = [
    (0.0, [0.02, 0.01, 0.02], [-0.03, -0.01, 0.01], None, 0.10),
    (30.0, [0.02, 0.01, 0.02], [-0.03, -0.01, 0.01], None, 0.10),
    (-30.0, [0.02, 0.01, 0.02], [-0.03, -0.01, 0.01], None, 0.10),
    (0.0, [0.09, 0.0, 0.02], [0.0, 0.0, 0.02], [0.0, 0.0, 0.02], 0.06),
    (0.0, [0.01, 0.0, 0.02], [-0.01, -0.09, 0.02], [0.0, 0.0, 0.02], 0.06),
]


@pytest.mark.parametrize("scope,p1,p2,target,dist", POSES)
def test_in_view_matches_segmentation(scope, p1, p2, target, dist):
    from surgkit.sim.video import make_renderer, render_views

    sim = CameraSim(SceneConfig(scope_deg=scope))
    p1, p2 = np.array(p1), np.array(p2)
    sim.set_tools(p1, p2)
    sim.reset(sim.q_looking_at(0.5 * (p1 + p2) if target is None else np.array(target), dist))
    cam_pos, R = sim.camera_pose()
    cam = sim.cfg.camera
    geo = tools_in_view(np.stack([p1, p2])[None], cam_pos[None], R[None], cam)[0]
    # the render is half size: same field of view, projections scale by 1/2
    r = make_renderer(sim, cam.width_px // 2, cam.height_px // 2)
    try:
        r.enable_segmentation_rendering()
        seg, _ = render_views(sim, r)
    finally:
        r.close()
    uv, _ = cam.project(np.stack([p1, p2]), cam_pos, R)
    for k, gid in enumerate(sim.scene.tip_geoms):
        xs, ys = _tip_pixels(seg, gid)
        # geometry keeps a margin from the image border in these poses, so no half-visible spheres
        margin = min(uv[k, 0], cam.width_px - uv[k, 0], uv[k, 1], cam.height_px - uv[k, 1])
        assert abs(margin) > 12, "pose too close to the image border to be a clean check"
        assert geo[k] == (len(xs) > 0), f"tool {k}: geometry says {geo[k]}, render shows {len(xs)} px"
        if geo[k]:
            # and it is where the intrinsics put it (sphere partly hidden by its shaft: a few px)
            assert np.hypot(xs.mean() - uv[k, 0] / 2, ys.mean() - uv[k, 1] / 2) < 5.0
    assert geo.any() and not (geo.all() and scope != 0.0)


def test_video_and_still(tmp_path):
    import cv2

    from surgkit.systems.camera.policies.static import StaticController
    from surgkit.sim.loop import run_episode
    from surgkit.sim.replay import ToolMotion
    from surgkit.sim.video import VideoRecorder

    sim = CameraSim(SceneConfig())
    n = 40
    t = np.arange(n) * 0.01
    mo = ToolMotion(t_s=t, psm1=np.tile([0.02, 0.0, 0.02], (n, 1)), psm2=np.tile([-0.02, 0.0, 0.02], (n, 1)))
    out, still = tmp_path / "v.mp4", tmp_path / "s.png"
    with VideoRecorder(sim, out, width=96, height=72, fps=25, n_ticks=n, still=still) as vr:
        run_episode(sim, StaticController(), mo, on_tick=vr.tick)
    assert vr.frames == 10  # 40 ticks at 100 Hz decimated to 25 fps
    cap = cv2.VideoCapture(str(out))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 192 and int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == 72
    cap.release()
    img = cv2.imread(str(still))
    assert img.shape == (72, 96, 3) and img.std() > 5  # a real picture, not a blank frame
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind
