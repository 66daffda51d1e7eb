"""Region proposals of torchvision's Faster R-CNN, as in the paper: objectness >= 0.01, NMS 0.7."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapping.frame import Frame
from perception.frcnn import device_of, faster_rcnn
from perception.proposals import Proposals, finished


class RpnProposals:
    """The RPN's boxes and objectness probabilities, size-filtered and capped."""

    name = "rpn"
    per_frame = False  # one network in one process, computing with torch's threads

    def __init__(
        self,
        weights: str | Path | None = None,
        score_thresh: float = 0.01,
        nms_iou: float = 0.7,
        max_count: int = 100,
        device: str = "auto",
        min_size: int = 800,
    ) -> None:
        self.device = device_of(device)
        self.model = faster_rcnn(weights, score_thresh, nms_iou, min_size).to(self.device)
        self.max_count = max_count

    def propose(self, frame: Frame) -> Proposals:
        import torch
        from torchvision.models.detection.rpn import concat_box_prediction_layers

        rpn = self.model.rpn
        image = torch.from_numpy(frame.rgb.copy()).permute(2, 0, 1).float() / 255
        with torch.no_grad():
            images, _ = self.model.transform([image.to(self.device)])
            features = list(self.model.backbone(images.tensors).values())
            # RegionProposalNetwork.forward returns boxes only; its steps, to keep the scores.
            objectness, deltas = rpn.head(features)
            anchors = rpn.anchor_generator(images, features)
            per_level = [o[0].shape[0] * o[0].shape[1] * o[0].shape[2] for o in objectness]
            objectness, deltas = concat_box_prediction_layers(objectness, deltas)
            proposals = rpn.box_coder.decode(deltas.detach(), anchors).view(1, -1, 4)
            boxes, scores = rpn.filter_proposals(
                proposals, objectness, images.image_sizes, per_level
            )
        h_in, w_in = images.image_sizes[0]
        h, w = frame.rgb.shape[:2]
        scale = np.array([w / w_in, h / h_in, w / w_in, h / h_in], np.float32)
        return finished(
            boxes[0].cpu().numpy() * scale, scores[0].cpu().numpy(), w, h, None, self.max_count
        )
