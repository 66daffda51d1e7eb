import numpy as np

from discovery.parts import parts_dropped


def test_a_part_inside_a_bigger_view_of_its_cluster_and_frame_leaves():
    whole = [0, 0, 100, 200]
    boxes = np.array([
        whole,
        [10, 60, 90, 200],   # the body without the neck: inside, IoU 0.56 -> a view, stays
        [20, 120, 80, 200],  # a lower part: inside, IoU 0.24 -> a part, leaves
        [20, 120, 80, 200],  # the same box in another cluster: nothing bigger there, stays
        [20, 120, 80, 200],  # the same box in another frame of cluster 0: stays
        [90, 0, 300, 200],   # overlapping the whole but mostly outside it: stays
    ], np.float64)  # fmt: skip
    labels = np.array([0, 0, 0, 1, 0, 0])
    frames = np.array([5, 5, 5, 5, 6, 5])
    out = parts_dropped(labels, frames, boxes)
    assert out.tolist() == [0, 0, -1, 1, 0, 0]
    assert parts_dropped(labels, frames, boxes, inside_share=0).tolist() == labels.tolist()
    # With a stricter IoU for two views of the whole, the body without its neck is a part too.
    assert parts_dropped(labels, frames, boxes, max_iou=0.6).tolist() == [0, -1, -1, 1, 0, 0]


def test_unclustered_proposals_and_single_members_are_left_as_they_are():
    boxes = np.array([[0, 0, 100, 100], [10, 10, 40, 40], [0, 0, 50, 50]], np.float64)
    labels = np.array([-1, 2, 3])
    assert parts_dropped(labels, np.zeros(3, int), boxes).tolist() == [-1, 2, 3]
    assert parts_dropped(np.array([], int), np.array([], int), np.zeros((0, 4))).tolist() == []
