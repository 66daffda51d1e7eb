"""torchvision's Faster R-CNN (ResNet-50-FPN, the closest it has to the paper's ResNet-101).

Weights come from torchvision's cache, from a file the user names, or (``"random"``) from a
random initialisation, which is what the tests and hub-less machines run. Nothing here
downloads: where no weights are found the error says where to put them.
"""

from __future__ import annotations

from pathlib import Path

from mapping.errors import InputError

RANDOM = "random"


def cached_weights_path() -> Path:
    """Where torchvision keeps the COCO weights once downloaded."""
    import torch
    from torchvision.models.detection import FasterRCNN_ResNet50_FPN_Weights

    name = Path(FasterRCNN_ResNet50_FPN_Weights.COCO_V1.url).name
    return Path(torch.hub.get_dir()) / "checkpoints" / name


def faster_rcnn(
    weights: str | Path | None,
    rpn_score_thresh: float = 0.01,
    rpn_nms_iou: float = 0.7,
    min_size: int = 800,
):
    """A Faster R-CNN in eval mode: ``weights`` None = torchvision's cache, ``"random"`` = random
    initialisation, else a ``.pth`` state dict file. Images are resized to ``min_size`` pixels
    on their short side first (torchvision's default, 800)."""
    import torch
    from torchvision.models.detection import (
        FasterRCNN_ResNet50_FPN_Weights,
        fasterrcnn_resnet50_fpn,
    )

    model = fasterrcnn_resnet50_fpn(
        weights=None,
        weights_backbone=None,
        rpn_score_thresh=rpn_score_thresh,
        rpn_nms_thresh=rpn_nms_iou,
        rpn_post_nms_top_n_test=1000,
        min_size=min_size,
        max_size=max(1333, 2 * min_size),
    )
    if weights != RANDOM:
        path = cached_weights_path() if weights is None else Path(weights)
        if not path.is_file():
            url = FasterRCNN_ResNet50_FPN_Weights.COCO_V1.url
            raise InputError(
                path,
                f"no Faster R-CNN weights here: download {url} to this path, or name a .pth file "
                "in the config (perception.proposals.rpn_weights / perception.embedding."
                "frcnn_weights), or use the geometric proposals and the cnn embedder",
            )
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            model.load_state_dict(state.get("model", state) if isinstance(state, dict) else state)
        except (RuntimeError, OSError, ValueError, KeyError, TypeError) as err:
            first = next(iter(str(err).splitlines()), type(err).__name__)
            raise InputError(path, f"not Faster R-CNN ResNet-50-FPN weights ({first})") from None
    return model.eval()


def device_of(name: str):
    """``auto`` = CUDA when there is one, else the CPU; otherwise the named torch device."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
