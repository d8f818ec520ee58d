"""Procedural noise tiles and texture materials: periodic, band-limited, varied, bounded."""

from __future__ import annotations

import numpy as np
import pytest

from stages.synth.noise import TILE_SIZE, lattice_hash, noise_tile
from stages.synth.textures import (
    REPETITIVE_KINDS,
    TEXTURE_KINDS,
    Material,
    linear_to_srgb,
    planar_coordinates,
    random_material,
    shade_albedo,
    srgb_to_linear,
)


@pytest.mark.parametrize("kind", ["cloud", "blob", "grain"])
def test_noise_tile_wraps_and_has_unit_std(kind: str) -> None:
    tile = noise_tile(kind)
    rng = np.random.default_rng(1)
    u, v = rng.uniform(0, TILE_SIZE, 5000), rng.uniform(0, TILE_SIZE, 5000)
    base = tile.sample(u, v)
    assert np.allclose(base, tile.sample(u + TILE_SIZE, v - 3 * TILE_SIZE), atol=1e-4)
    assert abs(float(tile.levels[0].std()) - 1.0) < 1e-3
    # Coarser mip levels are blurrier: their spread decreases monotonically.
    stds = [float(level.std()) for level in tile.levels]
    assert all(a > b for a, b in zip(stds, stds[1:]))


def test_noise_footprint_blends_mip_levels() -> None:
    tile = noise_tile("grain")
    rng = np.random.default_rng(2)
    u, v = rng.uniform(0, TILE_SIZE, 20000), rng.uniform(0, TILE_SIZE, 20000)
    sharp, blurred = tile.sample(u, v, 0.5), tile.sample(u, v, 16.0)
    assert sharp.std() > 0.6  # bilinear lookups of white-ish grain already smooth a little
    assert blurred.std() < 0.5 * sharp.std()


def test_lattice_hash_is_deterministic_uniform() -> None:
    ix, iy = np.meshgrid(np.arange(-50, 50), np.arange(-50, 50))
    h = lattice_hash(ix.ravel(), iy.ravel(), seed=3)
    assert np.array_equal(h, lattice_hash(ix.ravel(), iy.ravel(), seed=3))
    assert h.min() >= 0 and h.max() < 1
    assert abs(h.mean() - 0.5) < 0.02 and len(np.unique(h)) > 9900
    assert not np.array_equal(h, lattice_hash(ix.ravel(), iy.ravel(), seed=4))


def test_srgb_round_trip() -> None:
    x = np.linspace(0, 1, 101, dtype=np.float32)
    assert np.allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-5)


def _surface(n: int = 200, extent: float = 1.0, footprint: float = 0.001) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a, b = np.meshgrid(np.linspace(0, extent, n, dtype=np.float32), np.linspace(0, extent, n, dtype=np.float32))
    return a.ravel(), b.ravel(), np.full(n * n, footprint, dtype=np.float32)


def test_every_rich_kind_is_textured_and_bounded() -> None:
    rng = np.random.default_rng(5)
    a, b, fp = _surface()
    seen = set()
    for role in ("wall", "floor", "ceiling", "furniture", "object", "poster", "rug"):
        for i in range(12):
            mat = random_material(rng, role, "rich", seed=i)
            albedo = shade_albedo(mat, a, b, fp)
            assert albedo.shape == (len(a), 3) and albedo.dtype == np.float32
            assert albedo.min() >= 0 and albedo.max() <= 1
            luminance = albedo @ np.array([0.2126, 0.7152, 0.0722])
            # Not flat: visible relative variation over a 1 m patch.
            assert luminance.std() / max(luminance.mean(), 1e-6) > 0.02, (role, mat.kind)
            seen.add(mat.kind)
    assert len(seen) >= 8  # varied kinds, not one repeated pattern


def test_all_kinds_evaluate() -> None:
    a, b, fp = _surface(50)
    colors = ((0.6, 0.5, 0.4), (0.2, 0.1, 0.05), (0.8, 0.8, 0.8), (0.1, 0.3, 0.6))
    for kind in TEXTURE_KINDS:
        albedo = shade_albedo(Material(kind, colors), a, b, fp)
        assert np.isfinite(albedo).all() and albedo.std() > 0
    with pytest.raises(ValueError, match="unknown texture kind"):
        shade_albedo(Material("velvet", colors), a, b, fp)


def test_low_texture_style_is_much_flatter_than_rich() -> None:
    rng = np.random.default_rng(6)
    a, b, fp = _surface()

    def contrast(style: str) -> float:
        values = []
        for i in range(10):
            lum = shade_albedo(random_material(rng, "wall", style, i), a, b, fp).mean(axis=1)
            values.append(lum.std() / lum.mean())
        return float(np.median(values))

    assert contrast("low") < 0.04
    assert contrast("rich") > 3 * contrast("low")


@pytest.mark.parametrize("kind", [k for k in REPETITIVE_KINDS if k != "brick"])
def test_repetitive_kinds_repeat_exactly_without_cell_variation(kind: str) -> None:
    rng = np.random.default_rng(7)
    mat = random_material(rng, "wall", "repetitive", seed=1)
    mat = Material(kind, mat.colors, scale_m=0.2, contrast=0.0, cell_variation=0.0)
    a, b, fp = _surface(60, extent=0.4)
    period = 0.4 if kind == "checker" else 0.2  # a checker repeats every two cells
    shifted = shade_albedo(mat, a + period, b + period, fp)
    assert np.allclose(shade_albedo(mat, a, b, fp), shifted, atol=2e-3)


def test_planar_coordinates_follow_the_dominant_normal_axis() -> None:
    p = np.array([[1.0, 2.0, 3.0]] * 3, dtype=np.float32)
    n = np.array([[1, 0, 0], [0, -1, 0], [0, 0, 1]], dtype=np.float32)
    a, b = planar_coordinates(p, n)
    assert a.tolist() == [2.0, 1.0, 1.0] and b.tolist() == [3.0, 3.0, 2.0]


@pytest.mark.parametrize("fraction", [0.1, 0.3])
def test_ir_absorbing_patches_cover_the_requested_share(fraction: float) -> None:
    from stages.synth.textures import absorbing_mask

    a, b, fp = _surface(300, extent=4.0, footprint=0.005)
    mask = absorbing_mask(Material("plaster", ((0.5, 0.5, 0.5),), ir_absorbing=fraction, seed=3), a, b, fp)
    assert abs(mask.mean() - fraction) < 0.5 * fraction
    assert not absorbing_mask(Material("plaster", ((0.5, 0.5, 0.5),)), a, b, fp).any()


def test_albedo_of_a_point_does_not_depend_on_which_other_pixels_are_visible() -> None:
    rng = np.random.default_rng(8)
    a, b, fp = _surface(80, extent=2.0)
    colors = ((0.6, 0.5, 0.4), (0.2, 0.1, 0.05), (0.8, 0.8, 0.8), (0.1, 0.3, 0.6))
    subset = rng.choice(len(a), size=500, replace=False)
    for kind in TEXTURE_KINDS:
        mat = Material(kind, colors, seed=4, cell_variation=0.2, scale_m=0.25)
        full = shade_albedo(mat, a, b, fp)
        assert np.allclose(full[subset], shade_albedo(mat, a[subset], b[subset], fp[subset]), atol=1e-6), kind
