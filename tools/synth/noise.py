"""Sensor models: a structured-light / ToF-like depth camera and a consumer colour camera."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def gaussian(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal float32 samples of ``shape``, cut from a bank drawn once per generator.

    Drawing a million normals per frame costs more than rendering it; a random window into a
    bank twice the size keeps the noise fresh frame to frame at the cost of a slice.
    """
    size = int(np.prod(shape))
    bank = _BANKS.get(id(rng))
    if bank is None or bank[0] is not rng or len(bank[1]) < 2 * size:
        bank = (rng, rng.standard_normal(2 * size + 1, dtype=np.float32))
        _BANKS.clear()  # one generator at a time is in use; keep memory bounded
        _BANKS[id(rng)] = bank
    start = int(rng.integers(0, len(bank[1]) - size))
    return bank[1][start : start + size].reshape(shape)


_BANKS: dict[int, tuple[np.random.Generator, np.ndarray]] = {}


@dataclass(frozen=True)
class DepthNoise:
    """Depth sensor model; axial sigma(z) = a + b * (z - z0)^2 metres (Kinect-like)."""

    sigma_a_m: float = 0.0012
    sigma_b: float = 0.0019
    sigma_z0_m: float = 0.4
    quantisation_m: float = 0.001
    min_range_m: float = 0.3
    max_range_m: float = 5.0
    grazing_deg: float = 78.0
    edge_jump_m: float = 0.04
    edge_dropout: float = 0.6
    speckle_dropout: float = 0.002
    enabled: bool = True

    def apply(self, rng: np.random.Generator, depth_m: np.ndarray, cos_incidence: np.ndarray):
        """The depth a sensor reports for true depth ``depth_m``: noisy, quantised, with holes."""
        z = depth_m.astype(np.float32)
        if not self.enabled:
            valid = (z >= self.min_range_m) & (z <= self.max_range_m)
            return np.where(valid, z, 0.0).astype(np.float32)
        sigma = (
            np.float32(self.sigma_a_m)
            + np.float32(self.sigma_b) * (z - np.float32(self.sigma_z0_m)) ** 2
        )
        z = z + gaussian(rng, z.shape) * sigma
        step = np.float32(self.quantisation_m)
        z = np.round(z / step) * step
        valid = (depth_m > 0) & (z >= self.min_range_m) & (z <= self.max_range_m)
        valid &= cos_incidence > np.cos(np.deg2rad(self.grazing_deg))
        valid &= ~self._edge_holes(rng, depth_m)
        valid &= rng.random(z.shape) >= self.speckle_dropout
        return np.where(valid, z, 0.0).astype(np.float32)

    def _edge_holes(self, rng: np.random.Generator, z: np.ndarray) -> np.ndarray:
        # The far side of a depth discontinuity loses its returns (occlusion shadow), patchily.
        jump = self.edge_jump_m + 0.02 * z
        far = np.zeros(z.shape, dtype=bool)
        for axis in (0, 1):
            dz = np.diff(z, axis=axis)
            big = np.abs(dz) > (jump[:-1, :] if axis == 0 else jump[:, :-1])
            upper = big & (dz > 0)  # the next pixel is farther
            lower = big & (dz < 0)
            if axis == 0:
                far[1:, :] |= upper
                far[:-1, :] |= lower
            else:
                far[:, 1:] |= upper
                far[:, :-1] |= lower
        return far & (rng.random(z.shape) < self.edge_dropout)


@dataclass(frozen=True)
class ColourNoise:
    """Colour camera model: shot-like noise growing with brightness plus read noise."""

    read_sigma: float = 2.0
    shot_scale: float = 0.25
    exposure_amplitude: float = 0.06
    enabled: bool = True

    def exposure(self, t_s: float, phase: float) -> float:
        """Brightness gain at time ``t_s``: auto-exposure drifting slowly, as cameras do."""
        if not self.enabled:
            return 1.0
        return 1.0 + self.exposure_amplitude * float(np.sin(t_s / 4.0 + phase))

    def apply(self, rng: np.random.Generator, rgb: np.ndarray) -> np.ndarray:
        """uint8 image of the noise-free float image ``rgb`` (0..255)."""
        if not self.enabled:
            return np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        rgb = np.asarray(rgb, dtype=np.float32)
        variance = np.float32(self.shot_scale) * np.maximum(rgb, 0) + np.float32(self.read_sigma**2)
        noisy = rgb + gaussian(rng, rgb.shape) * np.sqrt(variance)
        return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
