import numpy as np
import pytest

from discovery.places import joined_fragments, split_by_place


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


def _blob(rng, n, centre_m, look, noise_m=0.02):
    """n proposals standing at ``centre_m`` (3,) that look like ``look`` (D,)."""
    return centre_m + rng.normal(0, noise_m, (n, 3)), look + rng.normal(0, 0.01, (n, len(look)))


def test_fragments_of_one_place_and_look_join_and_no_others():
    rng = np.random.default_rng(2)
    shelf, table = np.array([1.0, 0.5, 1.2]), np.array([4.0, 0.5, 0.8])
    mug, box = np.eye(4)[0], np.eye(4)[1]
    parts = [
        _blob(rng, 5, shelf, mug),                               # 0: a mug seen from the left
        _blob(rng, 4, shelf + [0.1, 0, 0], mug + [0, 0.1, 0, 0]),  # 1: and from the right
        _blob(rng, 5, table, mug),                               # 2: a look-alike elsewhere
        _blob(rng, 5, shelf, box),                               # 3: its neighbour, other look
        _blob(rng, 9, shelf, mug),                               # 4: kept already: left alone
        _blob(rng, 3, shelf, mug),                               # 5: no member has a place
    ]  # fmt: skip
    centres = np.concatenate([p[0] for p in parts])
    centres[-3:] = np.nan
    vectors = np.concatenate([p[1] for p in parts])
    labels = np.repeat([3, 1, 0, 2, 4, 5], [len(p[0]) for p in parts])
    labels = np.concatenate([labels, [-1]])  # a proposal in no cluster stays in none
    centres, vectors = np.vstack([centres, shelf]), np.vstack([vectors, mug])
    joined = joined_fragments(labels, vectors, centres, 8, radius_m=0.2, max_distance=0.3)
    expected = np.repeat([1, 1, 0, 2, 4, 5], [len(p[0]) for p in parts]).tolist() + [-1]
    assert joined.tolist() == expected


def test_fragments_chain_through_a_middle_one_and_stop_at_the_distances():
    rng = np.random.default_rng(3)
    look = np.eye(3)[2]
    parts = [_blob(rng, 3, np.array([0.15 * i, 0.0, 1.0]), look, 0.001) for i in range(3)]
    centres = np.concatenate([p[0] for p in parts])
    vectors = np.concatenate([p[1] for p in parts])
    labels = np.repeat([2, 0, 1], 3)
    chained = joined_fragments(labels, vectors, centres, 8, radius_m=0.2, max_distance=0.2)
    assert chained.tolist() == [0] * 9  # 0.3 m end to end, 0.15 m a link
    apart = joined_fragments(labels, vectors, centres, 8, radius_m=0.1, max_distance=0.2)
    np.testing.assert_array_equal(apart, labels)
    unlike = joined_fragments(labels, vectors, centres, 8, radius_m=0.2, max_distance=0.01)
    np.testing.assert_array_equal(unlike, labels)
