"""Procedural surface materials: natural-looking textures evaluated per pixel at the surface point.

A ``Material`` is a texture kind plus per-object random parameters (colours, scale, orientation, gloss).
``shade_albedo`` evaluates it on the surface points behind a set of pixels, in the object's own frame,
so the texture sticks to the object as the camera moves. Colours are linear RGB in [0, 1].

Kinds: ``plaster``, ``concrete``, ``wood``, ``planks``, ``marble``, ``brick``, ``tiles``, ``wallpaper``,
``fabric``, ``terrazzo``, ``painting`` (abstract art / posters), ``checker``.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from .noise import lattice_hash, noise_tile, smoothstep

TEXTURE_KINDS = (
    "plaster", "concrete", "wood", "planks", "marble", "brick", "tiles", "wallpaper", "fabric", "terrazzo",
    "painting", "checker",
)
# Kinds that are periodic by construction (identical cells), used by the repetitive family.
REPETITIVE_KINDS = ("tiles", "wallpaper", "checker", "brick")


@dataclass(frozen=True)
class Material:
    """A surface: texture kind and its parameters.

    colors: [K x 3] linear RGB palette (meaning depends on the kind); scale_m: pattern size (brick
    length, tile size, ring spacing...); contrast: strength of noise/variation; angle: in-plane rotation
    (radians) of the pattern; offset: [2] pattern shift in metres; cell_variation: per-brick/tile/plank
    colour jitter (0 for perfectly repetitive cells); specular/shininess: Blinn-Phong gloss;
    ir_absorbing: fraction (0..1) of the surface covered by patches that return no depth.
    """

    kind: str
    colors: tuple[tuple[float, float, float], ...]
    scale_m: float = 0.3
    contrast: float = 0.3
    angle: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    cell_variation: float = 0.1
    specular: float = 0.0
    shininess: float = 20.0
    ir_absorbing: float = 0.0
    seed: int = 0
    extra: dict = field(default_factory=dict, compare=False)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (elementwise)."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB encoded (elementwise)."""
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


def hsv_color(h: float, s: float, v: float) -> tuple[float, float, float]:
    """A linear-RGB colour from sRGB-space hue (0..1), saturation and value."""
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))
    lin = srgb_to_linear(np.array([r, g, b]))
    return (float(lin[0]), float(lin[1]), float(lin[2]))


def planar_coordinates(local_points: np.ndarray, local_normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project object-frame points onto the plane of their dominant normal axis.

    Args:
        local_points: [M x 3] metres in the object frame; local_normals: [M x 3].
    Returns:
        a, b: [M] planar coordinates in metres (b is vertical on walls: the object z axis).
    """
    axis = np.argmax(np.abs(local_normals), axis=1)
    x, y, z = local_points[:, 0], local_points[:, 1], local_points[:, 2]
    a = np.where(axis == 0, y, x)
    b = np.where(axis == 2, y, z)
    return a.astype(np.float32), b.astype(np.float32)


def _palette(material: Material) -> np.ndarray:
    return np.asarray(material.colors, dtype=np.float32)


def _mix(c0: np.ndarray, c1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-point blend of colours c0, c1 ([3] or [M x 3]) by t [M] -> [M x 3]."""
    t = np.asarray(t, dtype=np.float32)[:, None]
    return (c0 * (1.0 - t) + c1 * t).astype(np.float32)


class _Sampler:
    """Noise lookups in a material's rotated, shifted pattern frame at a given texel size."""

    def __init__(self, material: Material, a: np.ndarray, b: np.ndarray, footprint_m: np.ndarray) -> None:
        ca, sa = np.cos(material.angle), np.sin(material.angle)
        self.a = (ca * a - sa * b + material.offset[0]).astype(np.float32)
        self.b = (sa * a + ca * b + material.offset[1]).astype(np.float32)
        self.footprint_m = footprint_m
        self.shift = (material.seed % 997) * 37.0  # texels; decorrelates objects sharing a tile

    def noise(self, kind: str, texel_m: float, stretch: tuple[float, float] = (1.0, 1.0), shift: float = 0.0,
              offset_a: np.ndarray | float = 0.0) -> np.ndarray:
        """[M] noise of ``kind`` with texels of ``texel_m`` metres (tile period TILE_SIZE * texel_m);
        ``offset_a`` ([M] metres) shifts the pattern along ``a`` per point (e.g. per plank)."""
        u = (self.a + offset_a) * (stretch[0] / texel_m) + self.shift + shift
        v = self.b * (stretch[1] / texel_m) + self.shift * 0.61 + shift * 1.7
        tpp = self.footprint_m * (max(stretch) / texel_m)
        return noise_tile(kind).sample(u, v, tpp)

    def line_mask(self, coord: np.ndarray, period: float, width: float) -> np.ndarray:
        """[M] 1 on grout/mortar lines of ``width`` metres repeating every ``period``, 0 elsewhere,
        antialiased over the pixel footprint (fades to the line's area fraction far away)."""
        frac = np.mod(coord, period)
        dist = np.minimum(frac, period - frac)  # distance to the nearest line centre
        soft = np.maximum(self.footprint_m, 1e-5)
        sharp = 1.0 - smoothstep(width / 2 - soft / 2, width / 2 + soft / 2, dist)
        coverage = min(width / period, 1.0)
        far = np.clip((soft - width) / period, 0.0, 1.0)
        return (sharp * (1 - far) + coverage * far).astype(np.float32)


def _cells(s: _Sampler, cell_w: float, cell_h: float, stagger: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cell indices and in-cell coordinates for a running-bond / grid layout."""
    row = np.floor(s.b / cell_h)
    shifted = s.a + stagger * cell_w * np.mod(row, 2)
    col = np.floor(shifted / cell_w)
    return row, col, shifted, s.b


def shade_albedo(material: Material, a: np.ndarray, b: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """Albedo of ``material`` at planar coordinates.

    Args:
        a, b: [M] planar surface coordinates in metres (see ``planar_coordinates``).
        footprint_m: [M] size of the pixel on the surface in metres (for antialiasing).
    Returns:
        [M x 3] float32 linear RGB albedo in [0, 1].
    """
    s = _Sampler(material, a, b, footprint_m)
    pal = _palette(material)
    k = material.contrast
    sc = material.scale_m
    kind = material.kind
    if kind == "plaster":
        n = 0.7 * s.noise("cloud", sc / 100) + 0.3 * s.noise("grain", 0.002)
        out = pal[0] * (1.0 + k * n)[:, None]
    elif kind == "concrete":
        n = s.noise("cloud", sc / 120)
        out = _mix(pal[0], pal[1], np.clip(0.5 + 0.5 * k * n, 0.0, 1.0))
        pits = smoothstep(1.6, 2.4, s.noise("grain", 0.0015))
        out = out * (1.0 - 0.5 * k * pits)[:, None] * (1.0 + 0.25 * k * s.noise("grain", 0.004))[:, None]
    elif kind in ("wood", "planks"):
        plank_w = sc if kind == "planks" else 1e6
        row = np.floor(s.b / plank_w)
        jitter = lattice_hash(row, row * 0 + 7, material.seed) if kind == "planks" else np.zeros_like(s.b)
        warp = s.noise("cloud", 0.01, stretch=(0.15, 1.0))
        rings = np.sin(2 * np.pi * ((s.b + jitter * 0.37) * material.extra.get("ring_freq", 30.0) + 2.0 * warp))
        ring = np.power(0.5 + 0.5 * rings, 3.0)
        grain = s.noise("grain", 0.0015, stretch=(0.1, 1.0), offset_a=jitter * 3.0)  # each plank its own grain
        out = _mix(pal[0], pal[1], np.clip(ring * k * 2.0 + 0.15 * grain, 0.0, 1.0))
        out = out * (1.0 + material.cell_variation * (jitter - 0.5) * 2.0)[:, None]
        if kind == "planks":
            gap = s.line_mask(s.b, plank_w, 0.004)
            ends = s.line_mask(s.a + jitter * 1.3, 1.2, 0.004)
            out = out * (1.0 - 0.7 * np.maximum(gap, ends))[:, None]
    elif kind == "marble":
        warp = s.noise("cloud", sc / 80)
        v = np.sin(2 * np.pi * (s.a / sc + 0.6 * s.b / sc) + 3.0 * warp)
        veins = 1.0 - np.power(np.abs(v), 0.3)
        fine = s.noise("cloud", sc / 400, shift=50.0)
        out = _mix(pal[0], pal[1], np.clip(veins * k * 2.0 + 0.1 * fine, 0.0, 1.0))
    elif kind in ("brick", "tiles", "checker"):
        if kind == "brick":
            cw, ch, stagger, mortar = sc, sc * 0.33, 0.5, 0.012
        else:
            cw, ch, stagger, mortar = sc, sc, 0.0, 0.004
        row, col, shifted, vert = _cells(s, cw, ch, stagger)
        h = lattice_hash(row, col, material.seed)
        if kind == "checker":
            base = np.where((np.mod(row + col, 2) == 0)[:, None], pal[0], pal[1])
        else:
            base = _mix(pal[0], pal[1], h * material.cell_variation * 3.0)
        tint = 1.0 + material.cell_variation * (lattice_hash(col, row, material.seed + 1) - 0.5)
        out = base * tint[:, None]
        if kind == "brick":
            out = out * (1.0 + k * 0.5 * s.noise("cloud", 0.002) + 0.15 * k * s.noise("grain", 0.001))[:, None]
        else:
            out = out * (1.0 + 0.05 * k * s.noise("cloud", 0.003))[:, None]
        lines = np.maximum(s.line_mask(vert, ch, mortar), s.line_mask(shifted, cw, mortar))
        out = _mix(out, pal[2] if len(pal) > 2 else pal[0] * 0.5, lines)
    elif kind == "wallpaper":
        p = sc
        motif = np.sin(2 * np.pi * s.a / p) * np.sin(2 * np.pi * s.b / p) + 0.5 * np.cos(2 * np.pi * (s.a + s.b) / (p / 2))
        stripes = 0.5 + 0.5 * np.cos(2 * np.pi * s.a / (p / 3))
        # Antialias: the motif averages out once a period spans only a few pixels.
        fade = np.clip(1.0 - s.footprint_m / (p / 6), 0.0, 1.0)
        t = (smoothstep(-0.2, 0.4, motif) * 0.7 + 0.3 * stripes) * fade + 0.45 * (1 - fade)
        out = _mix(pal[0], pal[1], t) * (1.0 + 0.05 * k * s.noise("cloud", 0.004))[:, None]
    elif kind == "fabric":
        w = sc / 40
        fade = np.clip(1.0 - s.footprint_m / (w * 2), 0.0, 1.0)
        weave = (0.5 + 0.25 * (np.sin(2 * np.pi * s.a / w) + np.sin(2 * np.pi * s.b / w))) * fade + 0.5 * (1 - fade)
        blotch = s.noise("cloud", sc / 60)
        out = _mix(pal[0], pal[1], np.clip(0.5 + 0.5 * k * blotch, 0, 1)) * (0.85 + 0.3 * weave * k)[:, None]
        out = out * (1.0 + 0.1 * s.noise("grain", 0.0012))[:, None]
    elif kind == "terrazzo":
        out = np.broadcast_to(pal[0], (len(a), 3)).astype(np.float32)
        for i, c in enumerate(pal[1:]):
            chips = smoothstep(1.3, 1.6, s.noise("grain", sc / 150, shift=97.0 * (i + 1)))
            out = _mix(out, c, chips)
        out = out * (1.0 + 0.1 * k * s.noise("cloud", sc / 50))[:, None]
    elif kind == "painting":
        out = np.broadcast_to(pal[0], (len(a), 3)).astype(np.float32)
        for i, c in enumerate(pal[1:]):
            blob = s.noise("blob", sc / 120, shift=131.0 * (i + 1))
            out = _mix(out, c, smoothstep(0.3, 0.5, blob))
        strokes = s.noise("cloud", sc / 400, stretch=(1.0, 0.2), shift=71.0)
        out = out * (1.0 + 0.15 * k * strokes)[:, None]
    else:
        raise ValueError(f"unknown texture kind {kind!r}; expected one of {TEXTURE_KINDS}")
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def absorbing_mask(material: Material, a: np.ndarray, b: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """[M] bool: points inside the material's IR-absorbing patches (no depth returned there).

    The patches are blobs fixed on the surface, covering about ``material.ir_absorbing`` of it.
    """
    if material.ir_absorbing <= 0:
        return np.zeros(len(a), dtype=bool)
    if material.ir_absorbing >= 1:
        return np.ones(len(a), dtype=bool)
    s = _Sampler(material, a, b, footprint_m)
    blob = s.noise("blob", 0.004, shift=613.0)
    # The blob tile is ~Gaussian with unit std: threshold at the matching quantile.
    threshold = NormalDist().inv_cdf(1.0 - material.ir_absorbing)
    return blob > threshold


# ---------------------------------------------------------------------------------------------
# Random materials for scene roles, by texture style.

STYLES = ("rich", "low", "repetitive")


def random_material(rng: np.random.Generator, role: str, style: str, seed: int) -> Material:
    """A random material suited to a surface role.

    Args:
        role: ``wall``, ``floor``, ``ceiling``, ``furniture``, ``object``, ``poster`` or ``rug``.
        style: ``rich`` (varied natural textures), ``low`` (nearly uniform paint) or ``repetitive``
            (identical periodic cells).
        seed: per-object seed for the pattern placement.
    """
    if style not in STYLES:
        raise ValueError(f"unknown texture style {style!r}; expected one of {STYLES}")
    angle = float(rng.uniform(-0.4, 0.4)) if role not in ("wall", "floor", "ceiling") else 0.0
    offset = (float(rng.uniform(0, 10)), float(rng.uniform(0, 10)))
    if style == "low":
        return Material(
            kind="plaster",
            colors=(hsv_color(rng.uniform(0.05, 0.6), rng.uniform(0.0, 0.25), rng.uniform(0.55, 0.9)),),
            scale_m=float(rng.uniform(0.5, 1.5)), contrast=float(rng.uniform(0.02, 0.05)), angle=angle, offset=offset,
            seed=seed, specular=0.03, shininess=10.0,
        )
    if style == "repetitive":
        kind = {
            "wall": rng.choice(["wallpaper", "tiles", "brick"]),
            "floor": rng.choice(["tiles", "checker"]),
            "ceiling": "tiles",
            "poster": rng.choice(["checker", "wallpaper"]),
            "rug": "checker",
        }.get(role, rng.choice(["checker", "tiles", "wallpaper"]))
        hue = rng.uniform(0, 1)
        c0 = hsv_color(hue, rng.uniform(0.1, 0.5), rng.uniform(0.6, 0.9))
        c1 = hsv_color(hue + rng.uniform(-0.1, 0.1), rng.uniform(0.2, 0.6), rng.uniform(0.25, 0.5))
        grout = hsv_color(0.1, 0.05, rng.uniform(0.75, 0.95))
        scale = {"wallpaper": rng.uniform(0.12, 0.25), "tiles": rng.uniform(0.15, 0.3), "checker": rng.uniform(0.1, 0.25),
                 "brick": rng.uniform(0.22, 0.3)}[str(kind)]
        return Material(kind=str(kind), colors=(c0, c1, grout), scale_m=float(scale), contrast=0.3, angle=0.0,
                        offset=offset, cell_variation=0.0, seed=seed, specular=0.15 if kind == "tiles" else 0.03,
                        shininess=40.0)
    # rich
    choices = {
        "wall": ["plaster", "plaster", "brick", "wallpaper", "concrete", "wood"],
        "floor": ["planks", "planks", "tiles", "concrete", "terrazzo", "marble"],
        "ceiling": ["plaster", "concrete"],
        "furniture": ["wood", "wood", "planks", "marble", "fabric", "concrete", "terrazzo"],
        "object": ["marble", "fabric", "terrazzo", "wood", "painting", "concrete", "checker"],
        "poster": ["painting"],
        "rug": ["fabric", "fabric", "terrazzo"],
    }[role]
    kind = str(rng.choice(choices))
    hue = float(rng.uniform(0, 1))
    if kind == "plaster":
        colors = (hsv_color(rng.uniform(0.05, 0.6), rng.uniform(0.03, 0.3), rng.uniform(0.6, 0.92)),)
        return Material(kind, colors, float(rng.uniform(0.6, 1.5)), float(rng.uniform(0.12, 0.25)), angle, offset, seed=seed,
                        specular=0.03, shininess=8.0)
    if kind == "concrete":
        v = rng.uniform(0.4, 0.75)
        colors = (hsv_color(0.08, 0.05, v), hsv_color(0.1, 0.08, v * 0.7))
        return Material(kind, colors, float(rng.uniform(0.5, 1.2)), float(rng.uniform(0.25, 0.6)), angle, offset, seed=seed,
                        specular=0.02)
    if kind in ("wood", "planks"):
        h = rng.uniform(0.05, 0.11)
        v = rng.uniform(0.35, 0.8)
        colors = (hsv_color(h, rng.uniform(0.4, 0.7), v), hsv_color(h - 0.01, rng.uniform(0.6, 0.85), v * 0.55))
        return Material(kind, colors, float(rng.uniform(0.12, 0.22)), float(rng.uniform(0.3, 0.5)), angle, offset,
                        cell_variation=float(rng.uniform(0.05, 0.15)), seed=seed, specular=float(rng.uniform(0.03, 0.15)),
                        shininess=30.0, extra={"ring_freq": float(rng.uniform(15, 45))})
    if kind == "marble":
        c0 = hsv_color(hue, rng.uniform(0.0, 0.15), rng.uniform(0.75, 0.95))
        c1 = hsv_color(hue + 0.05, rng.uniform(0.1, 0.4), rng.uniform(0.2, 0.45))
        return Material(kind, (c0, c1), float(rng.uniform(0.2, 0.5)), float(rng.uniform(0.35, 0.5)), angle, offset, seed=seed,
                        specular=0.3, shininess=60.0)
    if kind == "brick":
        colors = (hsv_color(rng.uniform(0.0, 0.06), rng.uniform(0.5, 0.75), rng.uniform(0.45, 0.7)),
                  hsv_color(rng.uniform(0.02, 0.08), rng.uniform(0.4, 0.7), rng.uniform(0.3, 0.5)),
                  hsv_color(0.1, 0.08, rng.uniform(0.6, 0.8)))
        return Material(kind, colors, float(rng.uniform(0.22, 0.28)), 0.6, 0.0, offset, cell_variation=0.25, seed=seed,
                        specular=0.02)
    if kind in ("tiles", "checker"):
        c0 = hsv_color(hue, rng.uniform(0.05, 0.4), rng.uniform(0.55, 0.9))
        c1 = hsv_color(hue + rng.uniform(-0.08, 0.08), rng.uniform(0.1, 0.5), rng.uniform(0.3, 0.6))
        colors = (c0, c1, hsv_color(0.1, 0.05, rng.uniform(0.6, 0.9)))
        return Material(kind, colors, float(rng.uniform(0.1, 0.4)), 0.5, angle, offset, cell_variation=0.1, seed=seed,
                        specular=0.2, shininess=50.0)
    if kind == "wallpaper":
        c0 = hsv_color(hue, rng.uniform(0.1, 0.4), rng.uniform(0.65, 0.9))
        c1 = hsv_color(hue + rng.uniform(-0.15, 0.15), rng.uniform(0.3, 0.6), rng.uniform(0.35, 0.6))
        return Material(kind, (c0, c1), float(rng.uniform(0.1, 0.3)), 0.5, 0.0, offset, seed=seed, specular=0.02)
    if kind == "fabric":
        c0 = hsv_color(hue, rng.uniform(0.2, 0.6), rng.uniform(0.35, 0.75))
        c1 = hsv_color(hue + rng.uniform(-0.05, 0.05), rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.5))
        return Material(kind, (c0, c1), float(rng.uniform(0.2, 0.5)), float(rng.uniform(0.5, 1.0)), angle, offset, seed=seed)
    if kind == "terrazzo":
        base = hsv_color(hue, rng.uniform(0.0, 0.2), rng.uniform(0.6, 0.9))
        chips = tuple(hsv_color(rng.uniform(0, 1), rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.8)) for _ in range(3))
        return Material(kind, (base, *chips), float(rng.uniform(0.3, 0.6)), 0.5, angle, offset, seed=seed,
                        specular=0.15, shininess=40.0)
    # painting
    base = hsv_color(hue, rng.uniform(0.1, 0.5), rng.uniform(0.5, 0.95))
    layers = tuple(hsv_color(rng.uniform(0, 1), rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.95)) for _ in range(int(rng.integers(3, 6))))
    return Material("painting", (base, *layers), float(rng.uniform(0.3, 0.8)), 0.6, angle, offset, seed=seed, specular=0.05)
