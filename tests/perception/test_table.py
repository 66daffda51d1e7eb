import numpy as np
import pytest

from mapping.errors import InputError
from perception.association import Pairs
from perception.table import (
    ProposalTable,
    read_frame_pairs,
    read_pairs,
    write_frame_pairs,
    write_pairs,
)


def _table() -> ProposalTable:
    return ProposalTable(
        frame=np.array([0, 0, 2]),
        name=np.array(["a", "a", "c"], dtype=object),
        boxes_xyxy_px=np.array([[0, 0, 40, 40], [50, 5, 90, 60], [1.5, 2, 44, 48]], np.float32),
        score=np.array([0.9, 0.5, 0.7], np.float32),
        gt_instance=np.array([3, 0, -1]),
        frames=3,
    )


def test_proposal_table_round_trips(tmp_path):
    table = _table()
    table.write(tmp_path / "proposals.csv")
    back = ProposalTable.read(tmp_path / "proposals.csv", 3)
    np.testing.assert_allclose(back.boxes_xyxy_px, table.boxes_xyxy_px)
    assert back.frame.tolist() == [0, 0, 2] and back.gt_instance.tolist() == [3, 0, -1]
    assert back.first_id.tolist() == [0, 2, 2]
    assert back.ids_of(2).tolist() == [2] and len(back.boxes_of(1)) == 0


def test_pairs_and_frame_pairs_round_trip(tmp_path):
    pairs = Pairs(np.array([0]), np.array([2]), np.array([0]), np.array([2]), np.array([0.5]))
    write_pairs(tmp_path / "pairs.csv", pairs)
    back = read_pairs(tmp_path / "pairs.csv", 3)
    assert (back.a.tolist(), back.b.tolist(), float(back.iou[0])) == ([0], [2], 0.5)
    write_frame_pairs(tmp_path / "fp.csv", np.array([[0, 2], [1, 2]]))
    assert read_frame_pairs(tmp_path / "fp.csv").tolist() == [[0, 2], [1, 2]]


@pytest.mark.parametrize(
    "text, says",
    [
        ("x,y\n", "header must be"),
        ("frame,name,x0,y0,x1,y1,score,gt_instance\n0,a,1,2,3\n", ":2: expected 8 columns"),
        ("frame,name,x0,y0,x1,y1,score,gt_instance\n5,a,1,2,3,4,1,0\n", "below 3"),
        ("frame,name,x0,y0,x1,y1,score,gt_instance\n0,a,1,2,x,4,1,0\n", "a row is not"),
    ],
)
def test_a_bad_proposal_table_is_one_clear_error(tmp_path, text, says):
    path = tmp_path / "proposals.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=says):
        ProposalTable.read(path, 3)


def test_pairs_naming_unknown_proposals_are_refused(tmp_path):
    (tmp_path / "pairs.csv").write_text("a,b,frame_a,frame_b,iou\n0,7,0,1,0.5\n")
    with pytest.raises(InputError, match="0..2"):
        read_pairs(tmp_path / "pairs.csv", 3)
