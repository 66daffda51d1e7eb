"""The renderer: exact depth and masks, textured lit surfaces, visibility of occluded objects."""

from __future__ import annotations

import numpy as np

from mapping.camera import CameraModel
from mapping.frame import Intrinsics
from mapping.geometry import make_T
from tools.synth.render import Renderer, visible_boxes
from tools.synth.scene import BOX_LABEL, Atlas, box_part
from tools.synth.textures import label_texture, surface_texture

CAMERA = CameraModel(Intrinsics(80, 60, 60.0, 60.0, 39.5, 29.5))


def _scene():
    rng = np.random.default_rng(0)
    atlas = Atlas()
    wall = atlas.add(surface_texture(rng, "wall"))
    label = atlas.add(label_texture(rng))
    parts = [
        box_part((0.0, 0.0, 3.0), (6.0, 6.0, 0.1), wall),  # a wall 3 m ahead (camera looks +z)
        box_part((0.0, 0.0, 2.0), (0.4, 0.4, 0.4), label, mapping=BOX_LABEL, instance_id=1),
        box_part((0.15, 0.0, 1.5), (0.2, 0.6, 0.2), wall, instance_id=2),  # in front of 1
    ]
    return Renderer(parts, atlas, lights_xyz=[(0.0, -1.0, 0.0)], nthreads=1)


def test_depth_masks_and_occlusion():
    renderer = _scene()
    view = renderer.render(np.eye(4), CAMERA)
    centre = view.depth_m[29:31, 39:41]
    assert np.allclose(centre[view.instance[29:31, 39:41] == 2], 1.4, atol=1e-4)
    assert set(np.unique(view.instance)) == {0, 1, 2}
    assert np.isclose(view.depth_m[2, 2], 2.95, atol=1e-4)  # the wall's near face
    boxes = visible_boxes(view.instance, 1)
    visible = boxes[1][4]
    assert view.footprint_px[1] > visible  # instance 2 hides part of instance 1
    assert view.footprint_px[2] == boxes[2][4]  # nothing hides instance 2


def test_surfaces_are_textured_and_lit_by_orientation():
    renderer = _scene()
    view = renderer.render(np.eye(4), CAMERA)
    wall = view.rgb[view.instance == 0]
    assert wall.std() > 3.0
    turned = make_T(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float), [-1.0, 0.0, 2.0])
    side = renderer.render(turned, CAMERA)  # looking at the box's side face
    assert abs(side.rgb[side.instance == 1].mean() - view.rgb[view.instance == 1].mean()) > 1.0
