import numpy as np
import pytest
import torch
from sklearn.cluster import MeanShift as SkMeanShift

from discovery.meanshift import MeanShift, drop_small


def _unit_blobs(seed: int, n: int = 240, dim: int = 16, centres: int = 5, spread: float = 0.08):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(centres, dim))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    x = c[rng.integers(0, centres, n)] + rng.normal(0, spread, (n, dim))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("seed,bandwidth", [(0, 0.4), (1, 0.6), (2, 0.9)])
def test_finds_the_clusters_scikit_learn_finds(seed, bandwidth):
    x = _unit_blobs(seed)
    ours = MeanShift(bandwidth, chunk=64, dtype=torch.float64).fit(x)
    theirs = SkMeanShift(bandwidth=bandwidth).fit(x)
    np.testing.assert_allclose(ours.centres, theirs.cluster_centers_, atol=1e-6)
    np.testing.assert_array_equal(ours.labels, theirs.labels_)


def test_seeds_climb_alone_and_a_lone_point_is_its_own_centre():
    x = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [5.0, 5.0]])
    result = MeanShift(0.5, dtype=torch.float64).fit(x)
    assert len(result.centres) == 2
    np.testing.assert_allclose(result.centres[0], [1 / 30, 1 / 30])
    assert result.strength.tolist() == [3, 1]
    assert result.labels.tolist() == [0, 0, 0, 1]


def test_rejects_a_bandwidth_that_is_not_positive():
    with pytest.raises(ValueError, match="bandwidth"):
        MeanShift(0.0)


def test_drop_small_removes_small_clusters_and_renumbers_by_size():
    labels = np.array([3, 3, 1, 1, 1, 1, 2, 0, 0, 0, 4, 4, 4])
    # Sizes 4, 3, 3 kept (ties: the lower old label first); 2 and 1 members dropped.
    assert drop_small(labels, 3).tolist() == [-1, -1, 0, 0, 0, 0, -1, 1, 1, 1, 2, 2, 2]
    # Nothing clustered (nothing chosen, or every cluster already taken): nothing to keep.
    assert drop_small(np.array([-1, -1]), 3).tolist() == [-1, -1]
    assert drop_small(np.array([], np.int64), 3).tolist() == []
