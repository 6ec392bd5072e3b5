"""ECM kinematics: FK/IK round trip within limits, the saw JSON reader, MuJoCo agreeing with FK."""
import numpy as np
import pytest

from surgkit.core.errors import SurgkitError
from surgkit.sim.ecm import EcmKinematics, classic_links, load_ecm, read_saw_json, tip_to_camera


def _random_q(ecm, rng, n):
    return rng.uniform(ecm.qmin, ecm.qmax, size=(n, 4))


def test_fk_ik_round_trip_within_limits():
    ecm = EcmKinematics()
    rng = np.random.default_rng(0)
    for q in _random_q(ecm, rng, 200):
        res = ecm.ik(ecm.fk(q))
        assert not res.clamped
        assert ecm.within_limits(res.q)
        np.testing.assert_allclose(res.q, q, atol=1e-9)
        # and the pose itself comes back
        np.testing.assert_allclose(ecm.fk(res.q), ecm.fk(q), atol=1e-12)


def test_tip_on_shaft_ray_through_rcm():
    # the RCM invariant of the kinematics: the tip is on the +z axis of its own frame through the base origin
    ecm = EcmKinematics()
    for q in _random_q(ecm, np.random.default_rng(1), 50):
        T = ecm.fk(q)
        p, z = T[:3, 3], T[:3, 2]
        np.testing.assert_allclose(np.cross(p, z), 0.0, atol=1e-12)
        assert p @ z > 0
        assert np.linalg.norm(p) == pytest.approx(q[2] + ecm.insertion_offset_m, abs=1e-12)


def test_ik_clamps_unreachable_pose_into_limits():
    ecm = EcmKinematics()
    # beyond the insertion range, and a pitch beyond its +65 deg limit
    q_far = np.array([0.2, 1.5, 0.4, 2.0])
    T = ecm.fk(q_far)
    res = ecm.ik(T)
    assert res.clamped
    assert ecm.within_limits(res.q)
    np.testing.assert_allclose(res.q_unclamped, q_far, atol=1e-9)
    np.testing.assert_allclose(res.q, np.clip(q_far, ecm.qmin, ecm.qmax))


def test_default_table_matches_readme_values():
    links = classic_links()
    names = [ln.name for ln in links]
    assert names == ["yaw", "pitch", "insertion", "roll"]
    ins = links[2]
    assert (ins.kind, ins.qmin, ins.qmax, ins.offset) == ("prismatic", 0.0, 0.255, -0.3822)
    assert links[3].D == 0.3829
    assert (links[0].alpha, links[0].offset, links[1].alpha, links[1].offset) == (1.5708, 1.5708, -1.5708, -1.5708)
    assert (links[0].qmin, links[0].qmax, links[3].qmin, links[3].qmax) == (-1.5708, 1.5708, -1.552, 1.552)
    assert (round(links[1].qmin, 3), round(links[1].qmax, 3)) == (-0.768, 1.134)
    # tip 0.7 mm beyond the RCM at zero insertion
    assert EcmKinematics().insertion_offset_m == pytest.approx(0.3829 - 0.3822, abs=1e-12)


SAW_LIKE = """/* header comment */
{
    // a comment
    "DH": {
        "convention": "modified",
        "links": [
            {"name": "yaw", "alpha": 1.5708, "A": 0.0, "theta": 0.0, "D": 0.0, "type": "revolute",
             "offset": 1.5708, "qmin": -1.0, "qmax": 1.0},  // narrower limits than the real arm
            {"name": "pitch", "alpha": -1.5708, "A": 0.0, "theta": 0.0, "D": 0.0, "type": "revolute",
             "offset": -1.5708, "qmin": -0.5, "qmax": 0.5},
            {"name": "insertion", "alpha": 1.5708, "A": 0.0, "theta": 0.0, "D": 0.0, "type": "prismatic",
             "offset": -0.3822, "qmin": 0.0, "qmax": 0.2},
            {"name": "roll", "alpha": 0.0, "A": 0.0, "theta": 0.0, "D": 0.3829, "type": "revolute",
             "offset": 0.0, "qmin": -1.5, "qmax": 1.5}
        ]
    }
}
"""


def test_reads_commented_saw_json(tmp_path):
    f = tmp_path / "ECM.json"
    f.write_text(SAW_LIKE)
    ecm = load_ecm(f)
    assert ecm.source == str(f)
    np.testing.assert_allclose(ecm.qmax, [1.0, 0.5, 0.2, 1.5])
    # same geometry as the built-in table: FK agrees
    q = np.array([0.3, -0.2, 0.1, 0.4])
    np.testing.assert_allclose(ecm.fk(q), EcmKinematics().fk(q), atol=1e-12)


@pytest.mark.parametrize("damage, field", [
    ("{ not json", None),
    ("[1, 2]", "DH"),
    ('{"DH": {"convention": "standard", "links": []}}', "DH.convention"),
    (SAW_LIKE.replace(', "qmin": 0.0, "qmax": 0.2', ', "qmax": 0.2'), "DH.links[2].qmin"),
    (SAW_LIKE.replace('"D": 0.3829', '"D": "0.38"'), "DH.links[3].D"),
    (SAW_LIKE.replace('"prismatic"', '"revolute"'), "DH.links[2].type"),
    (SAW_LIKE.replace('"qmin": -1.5, "qmax": 1.5', '"qmin": 1.5, "qmax": -1.5'), "DH.links[3].qmax"),
    (SAW_LIKE.replace('"alpha": 0.0', '"alpha": NaN'), "DH.links[3].alpha"),
])
def test_damaged_saw_json_is_one_line_naming_file_and_field(tmp_path, damage, field):
    f = tmp_path / "ECM.json"
    f.write_text(damage)
    with pytest.raises(SurgkitError) as e:
        load_ecm(f)  # an explicit file is never replaced by the packaged table
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(f))
    if field:
        assert msg.startswith(f"{f}: {field}:")


def test_offset_may_be_left_out(tmp_path):
    f = tmp_path / "ECM.json"
    f.write_text(SAW_LIKE.replace('"offset": 0.0, ', ""))
    assert read_saw_json(f)[3].offset == 0.0


def test_damaged_ecm_json_from_the_cli_is_exit_2(tmp_path):
    from conftest import run_cli

    f = tmp_path / "ECM.json"
    f.write_text(SAW_LIKE.replace('"D": 0.3829', '"D": null'))
    code, _, err = run_cli("sim", "camera", "--controller", "static", "--data", tmp_path / "none.h5",
                           "--json-out", tmp_path / "o.json", "--ecm-json", f)
    assert code == 2 and len(err.strip().splitlines()) == 1 and f"{f}: DH.links[3].D:" in err


def test_packaged_table_ships_in_the_wheel_and_loads_from_it(tmp_path):
    """Built as a wheel and unpacked away from the source tree, the table comes from package data."""
    import shutil
    import subprocess
    import sys
    import zipfile
    from pathlib import Path

    pytest.importorskip("setuptools")
    repo = Path(__file__).resolve().parents[1]
    src = tmp_path / "src"  # a copy, so the build leaves nothing in the checkout
    shutil.copytree(repo / "surgkit", src / "surgkit", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(repo / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "whl"), str(src)], check=True, capture_output=True)
    wheel = next((tmp_path / "whl").glob("surgkit-*.whl"))
    assert "surgkit/sim/data/ecm_classic.json" in zipfile.ZipFile(wheel).namelist()
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = ("import surgkit, surgkit.sim.ecm as e; k = e.load_ecm(); "
            "print(surgkit.__file__); print(k.source); print(k.qmax.tolist())")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={"PYTHONPATH": str(site), "PATH": ""}, check=True).stdout.splitlines()
    assert out[0].startswith(str(site))
    assert out[1] == "surgkit.sim:data/ecm_classic.json"
    assert out[2] == "[1.5708, 1.1344, 0.255, 1.552]"


@pytest.mark.parametrize("scope", [0.0, 30.0, -30.0])
def test_scope_tilts_optical_axis(scope):
    R = tip_to_camera(scope)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    # angle between the optical axis and the shaft (tip +z) is the scope angle
    angle = np.degrees(np.arccos(np.clip(R[:, 2] @ [0.0, 0.0, 1.0], -1, 1)))
    assert angle == pytest.approx(abs(scope), abs=1e-9)
    if scope:
        # "down" (+30) tilts the axis towards the image bottom (+y of the straight camera)
        straight = tip_to_camera(0.0)
        toward_bottom = R[:, 2] @ straight[:, 1]
        assert np.sign(toward_bottom) == np.sign(scope)


def test_mujoco_chain_matches_fk():
    import mujoco

    from surgkit.sim.mjcf import CV_TO_MJ, build_scene

    sc = build_scene()
    d = mujoco.MjData(sc.model)
    for q in _random_q(sc.ecm, np.random.default_rng(3), 5):
        d.qpos[sc.joint_qpos] = q
        mujoco.mj_forward(sc.model, d)
        T = sc.base_T @ sc.ecm.fk(q)
        np.testing.assert_allclose(d.site_xpos[sc.tip_site], T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(d.site_xmat[sc.tip_site].reshape(3, 3), T[:3, :3], atol=1e-9)
        R_wc = d.cam_xmat[sc.camera_id].reshape(3, 3) @ CV_TO_MJ
        np.testing.assert_allclose(R_wc, T[:3, :3] @ tip_to_camera(0.0), atol=1e-9)
        np.testing.assert_allclose(d.cam_xpos[sc.camera_id], T[:3, 3], atol=1e-9)
    # joint limits in the model are the table's
    np.testing.assert_allclose(sc.model.jnt_range[:4], np.stack([sc.ecm.qmin, sc.ecm.qmax], 1))
    # the MuJoCo camera has the shared camera model's vertical field of view
    assert sc.model.cam_fovy[sc.camera_id] == pytest.approx(sc.cfg.camera.fovy_deg)


def test_zero_pose_looks_down_with_operator_right_on_image_right():
    from surgkit.sim.mjcf import build_scene

    sc = build_scene()
    T = sc.base_T @ sc.ecm.fk(np.array([0.0, 0.0, 0.1, 0.0]))
    R_wc = T[:3, :3] @ tip_to_camera(0.0)
    np.testing.assert_allclose(R_wc[:, 2], [0, 0, -1], atol=1e-12)  # optical axis down
    np.testing.assert_allclose(R_wc[:, 0], [1, 0, 0], atol=1e-12)  # image right = scene +x
