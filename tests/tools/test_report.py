"""The report's own figure geometry; the page itself is checked on a whole run in
test_pipeline.py."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mapping.geometry import make_T
from tools.report import top_view_basis


def _level_camera(yaw_deg: float, jitter: np.ndarray) -> np.ndarray:
    """A camera at head height looking along world heading ``yaw`` (world z up), its
    orientation perturbed by small ``jitter`` angles (degrees)."""
    # Looking along +x, level: camera z = world x, camera y (image down) = world -z.
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    R = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ base
    R = R @ Rotation.from_euler("xyz", jitter, degrees=True).as_matrix()
    return make_T(R, [0.0, 0.0, 1.2])


def test_the_top_view_spans_the_floor_seen_from_above():
    rng = np.random.default_rng(0)
    poses = np.stack([_level_camera(rng.uniform(-40, 40), rng.normal(0, 3, 3)) for _ in range(50)])
    basis = top_view_basis(poses)
    np.testing.assert_allclose(basis @ basis.T, np.eye(2), atol=1e-9)
    normal = np.cross(basis[0], basis[1])
    assert np.degrees(np.arccos(normal @ [0, 0, 1])) < 3.0  # up, so the view is not mirrored
    assert basis[0] @ [1, 0, 0] > 0.9  # along the cameras' mean heading
    # Headings all round cancel out: still a floor plane.
    around = np.stack([_level_camera(yaw, np.zeros(3)) for yaw in range(0, 360, 30)])
    normal = np.cross(*top_view_basis(around))
    np.testing.assert_allclose(normal, [0, 0, 1], atol=1e-6)
