"""Procedural, view-independent surface colour for the demo renderer.

Colour is a function of a point's *rest* position (world coordinates for the static room, part-local
coordinates for an actor's limb, so texture sticks to a moving surface) and its material. It is
multi-octave 3D value noise plus sharp-edged colour blobs: rich, non-repetitive texture on which SIFT
and block matching find correspondences across views. Octaves finer than a few pixels at the
render's resolution are faded out (a global mip level), so every view sees the same band-limited
texture and nothing aliases. Shading is Lambertian with a fixed directional light plus ambient: no
specular term, so a surface point has the same colour in every camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Materials: index -> (name, base RGB in [0, 1], base frequency in cycles per metre, contrast in [0, 1]).
# Actors are as textured as the room (a flat-coloured actor cannot be reconstructed); calmer clothing
# was tried and barely lowered the difference scores, which the silhouettes' motion dominates.
MATERIALS: tuple[tuple[str, tuple[float, float, float], float, float], ...] = (
    ("floor", (0.62, 0.52, 0.40), 5.0, 1.0),
    ("back_wall", (0.55, 0.62, 0.70), 4.0, 1.0),
    ("left_wall", (0.70, 0.60, 0.55), 4.0, 1.0),
    ("right_wall", (0.55, 0.68, 0.55), 4.0, 1.0),
    ("ceiling", (0.75, 0.75, 0.72), 3.0, 1.0),
    ("front_wall", (0.60, 0.58, 0.66), 3.0, 1.0),
    ("furniture_a", (0.65, 0.45, 0.30), 6.0, 1.0),
    ("furniture_b", (0.35, 0.45, 0.60), 6.0, 1.0),
    ("furniture_c", (0.60, 0.60, 0.35), 6.0, 1.0),
    ("skin", (0.85, 0.65, 0.52), 8.0, 0.7),
    ("shirt", (0.70, 0.25, 0.25), 8.0, 1.0),
    ("trousers", (0.25, 0.30, 0.50), 8.0, 1.0),
    ("shirt_b", (0.25, 0.60, 0.35), 8.0, 1.0),
    ("trousers_b", (0.40, 0.35, 0.30), 8.0, 1.0),
    ("object", (0.85, 0.75, 0.20), 10.0, 1.0),
)
MATERIAL_INDEX = {m[0]: i for i, m in enumerate(MATERIALS)}

LIGHT_DIR = np.array([0.35, 0.85, 0.40]) / np.linalg.norm([0.35, 0.85, 0.40])
AMBIENT = 0.40
_OCTAVES = 5
_LACUNARITY = 2.13
_GAIN = 0.65
_LATTICE = 64  # noise lattice period per axis (octaves use non-integer scales: no visible repeat)
_MIN_PERIOD_PX = 3.0  # octaves whose period is shorter than this many pixels are faded out


@dataclass(frozen=True)
class Texture:
    """Seeded noise tables; `colour` maps rest points and materials to linear RGB in [0, 1]."""

    values: np.ndarray  # (_LATTICE**3, 3) float32: random values at the integer lattice, 3 channels
    offsets: np.ndarray  # (n_materials, 3) float32: decorrelates materials
    blob_colours: np.ndarray  # (n_materials, 2, 3) float32: two spot colours per material
    footprint: float  # metres per pixel at the rig's distance: sets the finest octave

    @classmethod
    def from_seed(cls, seed: int, footprint: float) -> Texture:
        if not footprint > 0:
            raise ValueError(f"{footprint=} but expected a positive pixel footprint in metres")
        rng = np.random.default_rng([seed, 0x7E17])
        return cls(
            values=rng.random((_LATTICE**3, 3), dtype=np.float32),
            offsets=rng.uniform(-50.0, 50.0, (len(MATERIALS), 3)).astype(np.float32),
            blob_colours=rng.random((len(MATERIALS), 2, 3), dtype=np.float32),
            footprint=float(footprint),
        )

    def noise(self, p: np.ndarray) -> np.ndarray:
        """Trilinear value noise with smoothstep fade at points p (N, 3): (N, 3) in [0, 1]."""
        fl = np.floor(p)
        f = (p - fl).astype(np.float32)
        w = f * f * (3.0 - 2.0 * f)
        i = fl.astype(np.int32)
        n = _LATTICE
        # Flat indices of the two lattice planes along each axis (wrapping at the period).
        ax = ((i[:, 0] & (n - 1)) * n * n, ((i[:, 0] + 1) & (n - 1)) * n * n)
        ay = ((i[:, 1] & (n - 1)) * n, ((i[:, 1] + 1) & (n - 1)) * n)
        az = (i[:, 2] & (n - 1), (i[:, 2] + 1) & (n - 1))
        table = self.values
        wx, wy, wz = w[:, 0:1], w[:, 1:2], w[:, 2:3]
        planes = []
        for dz in (0, 1):
            rows = []
            for dy in (0, 1):
                a = np.take(table, ax[0] + ay[dy] + az[dz], axis=0)
                b = np.take(table, ax[1] + ay[dy] + az[dz], axis=0)
                rows.append(a + wx * (b - a))
            planes.append(rows[0] + wy * (rows[1] - rows[0]))
        return planes[0] + wz * (planes[1] - planes[0])

    def fbm(self, p: np.ndarray, base_freq: np.ndarray) -> np.ndarray:
        """Fractal sum of octaves at per-point base frequencies (N,): (N, 3) roughly in [0, 1]."""
        total = np.zeros((p.shape[0], 3), dtype=np.float32)
        norm = 0.0
        amp = 1.0
        freq = base_freq.astype(np.float32)
        for octave in range(_OCTAVES):
            # Fade an octave out as its period approaches _MIN_PERIOD_PX pixels (global mip level).
            period_px = 1.0 / (freq * self.footprint)
            fade = np.clip(period_px / _MIN_PERIOD_PX - 1.0, 0.0, 1.0).astype(np.float32)
            n = self.noise(p * freq[:, None] + 17.0 * octave)
            total += (amp * fade)[:, None] * (n - 0.5)
            norm += amp
            amp *= _GAIN
            freq = freq * _LACUNARITY
        return 0.5 + total / (0.6 * norm)

    def colour(self, rest: np.ndarray, material: np.ndarray) -> np.ndarray:
        """Unshaded albedo (N, 3) in [0, 1] of rest points (N, 3) with material ids (N,)."""
        rest = np.asarray(rest, dtype=np.float32)
        if rest.ndim != 2 or rest.shape[1] != 3 or material.shape != (rest.shape[0],):
            raise ValueError(f"{rest.shape=} {material.shape=} but expected (N, 3) and (N,)")
        if rest.shape[0] == 0:
            return np.zeros((0, 3), dtype=np.float32)
        base = np.array([m[1] for m in MATERIALS], dtype=np.float32)[material]
        freq = np.array([m[2] for m in MATERIALS], dtype=np.float32)[material]
        p = rest + self.offsets[material]
        detail = self.fbm(p, freq)  # colourful multi-scale variation
        lum = detail.mean(axis=1, keepdims=True)
        lum = 0.5 + 2.0 * (lum - 0.5)  # the channel mean has half a channel's spread: restore it
        contrast = np.array([m[3] for m in MATERIALS], dtype=np.float32)[material][:, None]
        chroma = detail - detail.mean(axis=1, keepdims=True)
        albedo = base * (1.0 + contrast * (1.6 * lum - 0.8)) + 0.6 * contrast * chroma
        # Sharp-edged spots at two scales, textured inside: corners and edges that SIFT locks onto.
        for k, (scale, level) in enumerate(((0.9, 0.64), (2.7, 0.67))):
            n = self.noise(p * (scale * freq[:, None]) + 101.0 + 37.0 * k)[:, k]
            edge = 1.5 * self.footprint * scale * freq  # about a pixel wide, in noise-value units
            spot = np.clip((n - level) / np.maximum(edge, 1e-3) + 0.5, 0.0, 1.0)[:, None]
            ink = (0.1 + 0.8 * self.blob_colours[material, k]) * (0.3 + 1.4 * lum)
            spot = spot * contrast
            albedo = (1.0 - spot) * albedo + spot * ink
        return np.clip(albedo, 0.0, 1.0)


def shade(albedo: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Lambertian shading, two-sided, plus ambient: view-independent RGB (N, 3) in [0, 1]."""
    n = np.asarray(normals, dtype=np.float32)
    lam = np.abs(n @ LIGHT_DIR.astype(np.float32))
    return np.clip(albedo * (AMBIENT + (1.0 - AMBIENT) * lam)[:, None], 0.0, 1.0)


def to_bgr8(rgb: np.ndarray) -> np.ndarray:
    """Linear-ish RGB floats in [0, 1] to OpenCV's BGR uint8 (rounded)."""
    return np.clip(np.rint(rgb[..., ::-1] * 255.0), 0, 255).astype(np.uint8)
