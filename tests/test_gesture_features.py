"""Gesture features: 17-d per arm, window-relative positions, online == offline, JIGSAWS mapping."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgkit.data import streams as S
from surgkit.core.errors import SurgkitError
from surgkit.systems.gestures import features as G
from surgkit.systems.gestures import synth as suturing


@pytest.fixture(scope="module")
def episode():
    return suturing.episodes(users=1, trials=1, seed=3, stitches=1)[0]


def test_grace_arm_feature_is_17_columns(episode):
    spec = G.FeatureSpec(arms=("psm1",), window=5)
    x = G.raw_features(episode.streams, spec)
    assert spec.n_features == 17 and x.shape == (episode.n, 17)
    np.testing.assert_allclose(x[:, :3], episode.streams["psm1_tip_m"], rtol=1e-6)
    np.testing.assert_allclose(x[:, -1], episode.streams["tool_distance_m"], rtol=1e-6)


def test_windows_are_causal_and_relative_to_first_sample(episode):
    spec = G.FeatureSpec(arms=("psm2",), window=5)
    x = G.raw_features(episode.streams, spec)
    w = G.windows(x, spec)
    assert w.shape == (episode.n, 5, 17)
    t = 40
    np.testing.assert_allclose(w[t, :, :3], x[t - 4:t + 1, :3] - x[t - 4, :3], atol=1e-7)
    np.testing.assert_allclose(w[t, :, 3:], x[t - 4:t + 1, 3:])  # only positions are shifted
    assert np.all(w[t, 0, :3] == 0)
    # the first frames repeat the first sample (zero motion), never look ahead
    np.testing.assert_allclose(w[1, :4, 3:], np.repeat(x[:1, 3:], 4, 0))
    np.testing.assert_allclose(w[1, 4, 3:], x[1, 3:])


def test_online_window_equals_offline_windows(episode):
    spec = G.FeatureSpec(arms=("psm1", "psm2"), window=4)
    x = G.raw_features(episode.streams, spec)
    w = G.windows(x, spec)
    G.fit_norm(w, spec)
    ref = G.normalise(w, spec)
    ow = G.OnlineWindow(spec)
    for t in range(60):
        got = ow.push({k: v[t] for k, v in episode.streams.items()})
        np.testing.assert_allclose(got, ref[t], rtol=1e-5, atol=1e-5)


def test_jigsaws_mapping_derives_quaternion_jaw_rate_and_distance():
    n = 20
    rng = np.random.default_rng(0)
    rots = Rotation.random(n, random_state=1)
    st = {}
    for arm in S.ARMS:
        st[f"{arm}_tip_m"] = rng.normal(0, 0.01, (n, 3))
        st[f"{arm}_rotmat"] = rots.as_matrix().reshape(n, 9)
        st[f"{arm}_linvel_mps"] = rng.normal(0, 0.01, (n, 3))
        st[f"{arm}_angvel_radps"] = rng.normal(0, 0.1, (n, 3))
        st[f"{arm}_jaw_rad"] = np.linspace(0, 1, n)
    spec = G.FeatureSpec(arms=S.ARMS, groups=G.detect_groups(list(st), S.ARMS), window=5)
    assert spec.groups == "jigsaws" and spec.n_features == 2 * 15 + 1
    x = G.raw_features(st, spec)
    q = x[:, 3:7]
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), rots.as_matrix(), atol=1e-6)
    np.testing.assert_allclose(x[1:, 14], (1 / (n - 1)) * 30, rtol=1e-5)  # jaw rate, causal difference
    assert x[0, 14] == 0
    np.testing.assert_allclose(x[:, -1], np.linalg.norm(st["psm1_tip_m"] - st["psm2_tip_m"], axis=1), rtol=1e-5)


def test_missing_stream_and_nan_are_one_line_errors(episode):
    spec = G.FeatureSpec(arms=("psm1",))
    st = dict(episode.streams)
    del st["psm1_jaw_effort"]
    with pytest.raises(SurgkitError, match="psm1_jaw_effort"):
        G.raw_features(st, spec, where="f.h5")
    st = dict(episode.streams)
    st["psm1_angvel_radps"] = st["psm1_angvel_radps"].copy()
    st["psm1_angvel_radps"][7, 1] = np.nan
    with pytest.raises(SurgkitError, match="row 7"):
        G.raw_features(st, spec, where="f.h5")
    st = dict(episode.streams)
    st["psm1_quat_xyzw"] = st["psm1_quat_xyzw"][:, :3]
    with pytest.raises(SurgkitError, match="expected 4"):
        G.raw_features(st, spec)
