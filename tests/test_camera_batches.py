"""GRUBatches: how an epoch's segments are shared between teacher-forced and rollout batches."""
import numpy as np

from surgkit.systems.camera.batches import ClosedLoop, GRUBatches, SegmentSpec, Segments


class _Data:
    """Just enough of GRUData: starts are indices, a segment's rows carry its start."""

    def sample_starts(self, rng, n, seg, only_auto=False, start_p=0.0):
        return np.arange(n) + (10_000 if only_auto else 0)

    def segments(self, starts, seg):
        x = np.repeat(starts[:, None, None].astype(float), seg, 1).repeat(9, 2)
        return x, x[..., 6:9].copy()


class _Run:
    """A rollout source that returns its segments as one closed-loop batch (like ExpertRun)."""

    autocamera_only = True

    def sample(self, model, rng, starts):
        x, y = _Data().segments(starts, 4)
        return ClosedLoop(x, np.zeros(x.shape[:2] + (8,)), y)


class _Dagger(_Run):
    """A rollout source that returns relabelled segments (like DaggerExpert)."""

    def sample(self, model, rng, starts):
        x, y = _Data().segments(starts, 4)
        return Segments(x, y.astype(np.float32), None)


def _spec():
    return SegmentSpec(_Data(), seg=4, window=2, scale=1e-3, weighted=False)


def _draw(batches, n, epochs=1, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for ep in range(1, epochs + 1):
        out.extend(batches.epoch(None, rng, ep, n))
    return out


def test_equal_sizes_keep_the_one_size_draws():
    b = GRUBatches(_spec(), 16, _Run(), 0.5, first_rollout_epoch=1)
    assert b.p_batch == 0.5
    got = _draw(b, 100)
    assert [len(x.x) for x in got] == [16] * 6 + [4]
    # the coin is drawn once per batch, as with one batch size: replay it
    rng = np.random.default_rng(0)
    kinds = [rng.random() < 0.5 for _ in range(7)]
    assert [isinstance(x, ClosedLoop) for x in got] == kinds


def test_large_rollout_batches_keep_the_share_of_segments():
    b = GRUBatches(_spec(), 16, _Run(), 0.5, first_rollout_epoch=1, rollout_batch=64)
    got = _draw(b, 1600, epochs=20)
    roll = sum(len(x.x) for x in got if isinstance(x, ClosedLoop))
    total = sum(len(x.x) for x in got)
    assert total == 1600 * 20
    assert abs(roll / total - 0.5) < 0.04, roll / total
    assert {len(x.x) for x in got if isinstance(x, ClosedLoop)} <= set(range(1, 65))
    assert max(len(x.x) for x in got if isinstance(x, ClosedLoop)) == 64
    assert max(len(x.x) for x in got if not isinstance(x, ClosedLoop)) == 16


def test_a_large_dagger_rollout_is_fitted_in_batch_size_pieces():
    b = GRUBatches(_spec(), 16, _Dagger(), 1.0, first_rollout_epoch=1, rollout_batch=64)
    got = _draw(b, 128)
    assert [len(x.x) for x in got] == [16] * 8
    # every segment of the epoch comes once, in order, through the rollout source
    starts = np.concatenate([x.x[:, 0, 0] for x in got])
    np.testing.assert_array_equal(starts, np.arange(128))


def test_no_rollouts_before_the_first_rollout_epoch():
    b = GRUBatches(_spec(), 16, _Run(), 1.0, first_rollout_epoch=2, rollout_batch=64)
    assert not any(isinstance(x, ClosedLoop) for x in _draw(b, 64))
