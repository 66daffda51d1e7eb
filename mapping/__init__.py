"""ssod's mapping layer: the frame contract, sequence readers, poses and the 3D map.

Data flows one way, ``mapping -> perception -> discovery``; this package imports none of the
others.
"""

from mapping.camera import CameraModel, Rectifier
from mapping.errors import InputError
from mapping.frame import BoxAnnotation, Frame, Instance, Intrinsics, Neighbor
from mapping.readers import open_sequence
from mapping.sequence import FrameRecord, Sequence

__all__ = [
    "BoxAnnotation",
    "CameraModel",
    "Frame",
    "FrameRecord",
    "InputError",
    "Instance",
    "Intrinsics",
    "Neighbor",
    "Rectifier",
    "Sequence",
    "open_sequence",
]
