"""The sensor models: depth noise as specified, holes where real sensors have them."""

from __future__ import annotations

import numpy as np

from tools.synth.noise import ColourNoise, DepthNoise


def test_axial_noise_follows_the_model_and_is_quantised():
    model = DepthNoise(edge_dropout=0.0, speckle_dropout=0.0)
    rng = np.random.default_rng(0)
    for z in (0.8, 2.0, 3.5):
        depth = np.full((200, 200), z, dtype=np.float32)
        out = model.apply(rng, depth, np.ones_like(depth))
        sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
        assert abs(out.std() - sigma) < 0.15 * sigma + 0.0003
        assert abs(out.mean() - z) < 0.001
        np.testing.assert_allclose(out * 1000, np.round(out * 1000), atol=1e-3)


def test_range_limits_and_grazing_angles_give_no_depth():
    model = DepthNoise(edge_dropout=0.0, speckle_dropout=0.0)
    rng = np.random.default_rng(1)
    depth = np.array([[0.1, 1.0, 6.0, 1.0]], dtype=np.float32)
    cos = np.array([[1.0, 1.0, 1.0, np.cos(np.deg2rad(85))]], dtype=np.float32)
    out = model.apply(rng, depth, cos)
    assert out[0, 0] == 0 and out[0, 2] == 0 and out[0, 3] == 0 and out[0, 1] > 0


def test_holes_fall_on_the_far_side_of_depth_edges():
    model = DepthNoise(edge_dropout=1.0, speckle_dropout=0.0)
    depth = np.full((50, 50), 1.0, dtype=np.float32)
    depth[:, 25:] = 3.0
    out = model.apply(np.random.default_rng(2), depth, np.ones_like(depth))
    assert (out[:, 25] == 0).all() and (out[:, 24] > 0).all()


def test_colour_noise_grows_with_brightness_and_disables():
    rng = np.random.default_rng(3)
    dark = ColourNoise().apply(rng, np.full((100, 100, 3), 20.0, np.float32)).astype(float)
    bright = ColourNoise().apply(rng, np.full((100, 100, 3), 200.0, np.float32)).astype(float)
    assert bright.std() > dark.std() > 1.0
    clean = ColourNoise(enabled=False).apply(rng, np.full((4, 4, 3), 99.6, np.float32))
    assert (clean == 100).all()
    assert ColourNoise(enabled=False).exposure(3.0, 0.5) == 1.0
