import numpy as np
import pytest

from discovery.places import split_by_place


def test_a_cluster_in_two_places_becomes_two():
    rng = np.random.default_rng(0)
    here, there = np.array([1.0, 2.0, 0.5]), np.array([3.0, 2.0, 0.5])
    chain = here + np.array([[0.15 * i, 0.0, 0.0] for i in range(4)])  # links 0.15 m apart
    centres = np.concatenate([
        chain,                                # cluster 0, first place (a chain)
        there + rng.normal(0, 0.02, (5, 3)),  # cluster 0, second place
        [[6.0, 0.0, 0.0]],                    # cluster 0, a third place, alone
        [[np.nan] * 3],                       # cluster 0, its frame unposed: to the 5
        here + rng.normal(0, 0.02, (4, 3)),   # cluster 1, one place (beside cluster 0's)
        [[np.nan] * 3],                       # cluster 1, no depth
        [[1.0, 2.0, 0.5]],                    # in no cluster
        [[np.nan] * 3] * 2,                   # cluster 2, no member placed: stays whole
    ])  # fmt: skip
    labels = np.array([0] * 11 + [1] * 5 + [-1] + [2] * 2)
    split = split_by_place(labels, centres, radius_m=0.2)
    assert split.tolist() == [0] * 4 + [1] * 5 + [2] + [1] + [3] * 5 + [-1] + [4] * 2


def test_a_wide_radius_keeps_the_clusters_as_they_were():
    rng = np.random.default_rng(1)
    centres = rng.uniform(0, 1, (20, 3))
    labels = np.repeat([0, 1], 10)
    np.testing.assert_array_equal(split_by_place(labels, centres, 5.0), labels)


def test_rejects_a_radius_that_is_not_positive():
    with pytest.raises(ValueError, match="radius"):
        split_by_place(np.zeros(3, int), np.zeros((3, 3)), 0.0)
