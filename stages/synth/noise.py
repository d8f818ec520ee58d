"""Procedural noise for textures: tileable spectral noise images sampled with a footprint-aware mip blend.

A texture needs noise at the surface point behind every pixel. Evaluating lattice noise per pixel in
numpy costs ~75 ms per octave at 640x480, so instead each noise kind is synthesised once as a periodic
image (random phases with a 1/f^beta amplitude spectrum, made by inverse FFT, hence tileable) together
with pre-blurred copies (a mip chain at full resolution, so wrapping stays exact). Sampling is a
bilinear ``cv2.remap`` lookup with wrap-around, blended between the two mip levels that match the
pixel footprint, so distant surfaces do not alias.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

TILE_SIZE = 512  # texels per tile side
MIP_LEVELS = 7  # blur sigmas 0, 1, 2, 4, ... texels
_REMAP_ROW = 1024  # points are laid out as a [rows x 1024] image for cv2.remap


class NoiseTile:
    """A periodic noise image of zero mean and unit standard deviation, with blurred mip levels.

    Args:
        beta: spectral slope; 2 gives cloudy fBm-like noise, 0 white grain, 3+ very smooth blobs.
        min_cycles / max_cycles: band limits in cycles per tile (the largest feature is
            ``TILE_SIZE / min_cycles`` texels).
        seed: fixed per tile kind so every process builds the same images.
    """

    def __init__(self, beta: float, min_cycles: float, max_cycles: float, seed: int, size: int = TILE_SIZE) -> None:
        rng = np.random.default_rng(seed)
        fy = np.fft.fftfreq(size)[:, None] * size
        fx = np.fft.rfftfreq(size)[None, :] * size
        radius = np.sqrt(fx * fx + fy * fy)
        band = (radius >= min_cycles) & (radius <= max_cycles)
        amplitude = np.where(band, np.maximum(radius, 1e-6) ** (-beta / 2.0), 0.0)
        spectrum = (rng.standard_normal(radius.shape) + 1j * rng.standard_normal(radius.shape)) * amplitude
        base = np.fft.irfft2(spectrum, s=(size, size))
        scale = 1.0 / max(base.std(), 1e-12)
        self.size = size
        self.levels: list[np.ndarray] = []
        for level in range(MIP_LEVELS):
            sigma = 0.0 if level == 0 else 2.0 ** (level - 1)  # texels
            # Gaussian blur in the frequency domain (radius is in cycles per tile).
            blur = np.exp(-2.0 * (np.pi * sigma * radius / size) ** 2)
            image = np.fft.irfft2(spectrum * blur, s=(size, size)) * scale
            self.levels.append(np.ascontiguousarray(image, dtype=np.float32))

    def sample(self, u: np.ndarray, v: np.ndarray, texels_per_pixel: np.ndarray | float = 0.0) -> np.ndarray:
        """Noise at texel coordinates.

        Args:
            u, v: [N] texel coordinates (any range; the tile wraps).
            texels_per_pixel: [N] (or scalar) footprint of a pixel in texels, choosing the mip level.
        Returns:
            [N] float32 noise values (unit std at full resolution, lower where blurred).
        """
        n = len(u)
        if n == 0:
            return np.zeros(0, dtype=np.float32)
        rows = -(-n // _REMAP_ROW)
        pad = rows * _REMAP_ROW - n
        mu = np.pad(np.mod(u, self.size).astype(np.float32), (0, pad)).reshape(rows, _REMAP_ROW)
        mv = np.pad(np.mod(v, self.size).astype(np.float32), (0, pad)).reshape(rows, _REMAP_ROW)
        footprint = np.broadcast_to(np.asarray(texels_per_pixel, dtype=np.float32), (n,))
        # level 0 for <= 1 texel/pixel, level k (sigma 2^(k-1)) for ~2^k texels/pixel.
        level = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0.0, MIP_LEVELS - 1.0)
        lo = np.floor(level).astype(np.int32)
        frac = (level - lo).astype(np.float32)
        out = np.zeros(n, dtype=np.float32)
        for k in range(int(lo.min()), min(int(lo.max()) + 1, MIP_LEVELS - 1) + 1):
            values = cv2.remap(self.levels[k], mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1)[:n]
            w = np.where(lo == k, 1.0 - frac, np.float32(0.0)) + np.where(np.minimum(lo + 1, MIP_LEVELS - 1) == k, frac, np.float32(0.0))
            out += w * values
        return out


# Noise kinds used by the textures; built lazily, once per process.
_TILE_SPECS: dict[str, tuple[float, float, float, int]] = {
    "cloud": (2.0, 2.0, 200.0, 101),  # fBm-like: plaster, stains, stone, marble warp
    "blob": (3.5, 2.0, 40.0, 202),  # large smooth shapes: paint patches, posters, IR-absorbing areas
    "grain": (0.5, 40.0, 256.0, 303),  # fine isotropic grain: fabric, speckle, sensor-like detail
}


@functools.lru_cache(maxsize=None)
def noise_tile(kind: str) -> NoiseTile:
    """The shared tile of one noise kind (``cloud``, ``blob`` or ``grain``)."""
    if kind not in _TILE_SPECS:
        raise ValueError(f"unknown noise kind {kind!r}; expected one of {sorted(_TILE_SPECS)}")
    beta, lo, hi, seed = _TILE_SPECS[kind]
    return NoiseTile(beta, lo, hi, seed)


def _mix64(h: np.ndarray) -> np.ndarray:
    """MurmurHash3's 64-bit finaliser (a bijection on uint64)."""
    h = h ^ (h >> np.uint64(33))
    h = h * np.uint64(0xFF51AFD7ED558CCD)
    h = h ^ (h >> np.uint64(33))
    h = h * np.uint64(0xC4CEB9FE1A85EC53)
    return h ^ (h >> np.uint64(33))


def lattice_hash(ix: np.ndarray, iy: np.ndarray, seed: int = 0) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer cell (ix, iy) [N] (e.g. per brick)."""
    x = np.asarray(ix, dtype=np.int64).astype(np.uint64)
    y = np.asarray(iy, dtype=np.int64).astype(np.uint64)
    s = np.uint64((int(seed) * 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF)
    h = _mix64(_mix64(x + s) + y * np.uint64(0xC2B2AE3D27D4EB4F))
    return ((h >> np.uint64(40)).astype(np.float64) / float(1 << 24)).astype(np.float32)


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    """Hermite step from 0 (x <= edge0) to 1 (x >= edge1), elementwise."""
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
