import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.association import Pairs
from perception.sampler import TripletSampler
from perception.table import ProposalTable


def random_table(rng: np.random.Generator, frames: int, per_frame: int) -> ProposalTable:
    n = frames * per_frame
    xy = rng.uniform(0, 300, (n, 2))
    wh = rng.uniform(20, 120, (n, 2))
    return ProposalTable(
        np.repeat(np.arange(frames), per_frame),
        np.array([""] * n, dtype=object),
        np.concatenate([xy, xy + wh], axis=1).astype(np.float32),
        np.ones(n, np.float32),
        np.zeros(n, np.int64),
        frames,
    )


def random_pairs(rng, table: ProposalTable, frame_pairs: np.ndarray, count: int) -> Pairs:
    rows = []
    for _ in range(count):
        k, l = frame_pairs[rng.integers(len(frame_pairs))]
        rows.append((rng.choice(table.ids_of(k)), rng.choice(table.ids_of(l)), k, l))
    a, b, fa, fb = (np.array(c, np.int64) for c in zip(*rows))
    return Pairs(a, b, fa, fb, np.ones(len(rows), np.float32))


def random_sampler(rng, per_frame: int, max_triplets: int = 64):
    """(table, pairs, sampler) of ten frames, each paired with the next two; the sampler None
    where no box of a paired frame is apart from another."""
    table = random_table(rng, 10, per_frame)
    frame_pairs = np.array([(k, l) for k in range(10) for l in range(k + 1, min(10, k + 3))])
    pairs = random_pairs(rng, table, frame_pairs, 40)
    try:
        return table, pairs, TripletSampler(table, pairs, frame_pairs, 4, 8, max_triplets)
    except ValueError:
        return table, pairs, None


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), per_frame=st.integers(2, 12), most=st.sampled_from([5, 64]))
def test_negatives_never_overlap_their_anchor_and_in_step_misses_none(seed, per_frame, most):
    rng = np.random.default_rng(seed)
    table, pairs, sampler = random_sampler(rng, per_frame, max_triplets=most)
    if sampler is None:
        return  # no box of any paired frame is apart from another: nothing to sample
    for _ in range(5):
        t = sampler.sample(rng)
        assert len(t) > 0
        a, n = table.boxes_xyxy_px[t.anchor], table.boxes_xyxy_px[t.negative]
        overlap_w = np.minimum(a[:, 2], n[:, 2]) - np.maximum(a[:, 0], n[:, 0])
        overlap_h = np.minimum(a[:, 3], n[:, 3]) - np.maximum(a[:, 1], n[:, 1])
        assert ((overlap_w <= 0) | (overlap_h <= 0)).all()
        assert (table.frame[t.negative] == table.frame[t.anchor]).all()
        # Each positive is the anchor's associated box, in the step's frames.
        linked = set(zip(pairs.a, pairs.b)) | set(zip(pairs.b, pairs.a))
        assert all((x, y) in linked for x, y in zip(t.anchor, t.positive))
        assert set(table.frame[t.positive]) <= set(t.frames)
        check_every_negative(table, sampler, t)


def check_every_negative(table: ProposalTable, sampler: TripletSampler, drawn) -> None:
    """``with_every_negative`` keeps the step's crops and pairs, and gives each pair every crop
    of its anchor's frame apart from the anchor, once."""
    every = sampler.with_every_negative(drawn)
    np.testing.assert_array_equal(every.ids, drawn.ids)
    np.testing.assert_array_equal(every.frames, drawn.frames)
    assert set(zip(every.anchor, every.positive)) == set(zip(drawn.anchor, drawn.positive))
    assert set(zip(drawn.anchor, drawn.positive, drawn.negative)) <= set(
        zip(every.anchor, every.positive, every.negative)
    )
    boxes = table.boxes_xyxy_px
    expected = set()
    for a, p in set(zip(drawn.anchor, drawn.positive)):
        for c in drawn.ids:
            w = min(boxes[a, 2], boxes[c, 2]) - max(boxes[a, 0], boxes[c, 0])
            h = min(boxes[a, 3], boxes[c, 3]) - max(boxes[a, 1], boxes[c, 1])
            if table.frame[c] == table.frame[a] and (w <= 0 or h <= 0):
                expected.add((a, p, c))
    found = list(zip(every.anchor, every.positive, every.negative))
    assert len(found) == len(set(found)) and set(found) == expected


def test_a_step_gathers_at_least_min_crops():
    rng = np.random.default_rng(1)
    table = random_table(rng, 30, 8)
    frame_pairs = np.array([(k, k + 1) for k in range(29)])
    pairs = random_pairs(rng, table, frame_pairs, 200)
    sampler = TripletSampler(table, pairs, frame_pairs, frames_per_step=3, min_crops=40)
    for _ in range(10):
        assert len(sampler.sample(rng).ids) >= 40


def test_a_sampler_without_negatives_is_refused():
    boxes = np.array([[0, 0, 50, 50], [10, 10, 60, 60]], np.float32)
    table = ProposalTable(
        np.array([0, 1]), np.array(["", ""], dtype=object), boxes, np.ones(2), np.zeros(2), 2
    )
    pairs = Pairs(np.array([0]), np.array([1]), np.array([0]), np.array([1]), np.ones(1))
    with pytest.raises(ValueError):
        TripletSampler(table, pairs, np.array([[0, 1]]))
