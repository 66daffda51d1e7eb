"""The paper's path (torchvision Faster R-CNN) with randomly initialised weights."""

import numpy as np
import pytest
import torch

from mapping.errors import InputError
from perception.embedder import BoxBatch, FrcnnEmbedder, rebuilt
from perception.frcnn import cached_weights_path, faster_rcnn
from perception.rpn import RpnProposals
from tests.perception.scene import pose, render


def test_rpn_proposals_run_with_random_weights():
    frame, _ = render(pose(0.0, 0.0, 0.0))
    source = RpnProposals(weights="random", device="cpu", min_size=128, max_count=50)
    out = source.propose(frame)
    assert len(out) <= 50
    assert out.boxes_xyxy_px.shape == (len(out), 4)
    if len(out):
        assert (out.scores >= 0.01).all() and (np.diff(out.scores) <= 0).all()
        assert (out.boxes_xyxy_px[:, 2] - out.boxes_xyxy_px[:, 0] >= 320 * 100 / 1920).all()


def test_frcnn_embedder_trains_its_head_only():
    torch.manual_seed(0)
    model = FrcnnEmbedder(dim=128, weights="random", min_size=128)
    images = (torch.rand(3, 120, 160), torch.rand(3, 100, 140))
    boxes = (
        torch.tensor([[10.0, 10, 60, 70], [80, 20, 150, 100]]),
        torch.tensor([[0.0, 0, 50, 50]]),
    )
    model.train()
    out = model(BoxBatch(images=images, boxes=boxes))
    assert out.shape == (3, 128)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(3))
    out.sum().backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    assert all(p.grad is not None for p in model.box_head.parameters())
    assert not model.backbone.training  # frozen batch statistics
    again = rebuilt("frcnn", model.config())
    again.load_state_dict(model.state_dict())


def test_missing_weights_say_how_to_supply_them(tmp_path):
    previous = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    try:
        assert str(cached_weights_path()).startswith(str(tmp_path))
        with pytest.raises(InputError, match="download https://download.pytorch.org"):
            faster_rcnn(None)
    finally:
        torch.hub.set_dir(previous)


def test_a_weights_file_that_is_not_faster_rcnn_is_refused(tmp_path):
    bad = tmp_path / "bad.pth"
    torch.save({"conv.weight": torch.zeros(1)}, bad)
    with pytest.raises(InputError, match="not Faster R-CNN"):
        faster_rcnn(bad)
