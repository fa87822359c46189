"""Real photographs shipped with scikit-image, as mip-mapped textures and a panorama.

Textures are sampled with trilinear mip-mapping from each pixel's footprint: point samples
of a minified photo alias into view-dependent noise, which SIFT (COLMAP) cannot match
across frames.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

# Bundled with scikit-image (no download): grey textures and colour photographs.
PHOTOS = ("brick", "grass", "gravel", "camera", "moon", "coins", "text", "page",
          "astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry")


@lru_cache(maxsize=None)
def photo(name: str) -> np.ndarray:
    """A scikit-image photograph as float32 RGB in [0, 1], [H, W, 3] (read-only, cached)."""
    from skimage import data

    if name not in PHOTOS:
        raise ValueError(f"unknown photo {name!r}; choose from {', '.join(PHOTOS)}")
    img = np.asarray(getattr(data, name)())
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3].astype(np.float32) / 255.0
    img.setflags(write=False)
    return img


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, wrap=(True, True)) -> np.ndarray:
    """Sample ``img`` [H, W, C] at continuous pixel coordinates (pixel centres at +0.5).

    x, y: [N]. ``wrap`` (along x, along y): tile the image, or clamp to the border.
    Returns [N, C] float64.
    """
    H, W = img.shape[:2]
    x, y = x - 0.5, y - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)

    def idx(i, n, tile):
        return np.mod(i, n) if tile else np.clip(i, 0, n - 1)

    xa, xb = idx(x0, W, wrap[0]), idx(x0 + 1, W, wrap[0])
    ya, yb = idx(y0, H, wrap[1]), idx(y0 + 1, H, wrap[1])
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bottom = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


class Texture:
    """A photo tiled over the plane: ``sample(x, y, footprint)`` in texel units.

    ``wrap`` (along x, along y): repeat the photo, or clamp to its border.
    """

    def __init__(self, img: np.ndarray, wrap=(True, True)):
        import cv2

        self.wrap = wrap
        self.levels = [np.asarray(img, dtype=np.float32)]
        while min(self.levels[-1].shape[:2]) >= 8:
            self.levels.append(cv2.pyrDown(self.levels[-1]))

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape[:2]

    def sample(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Colours [N, 3] at texel coordinates x, y [N]; ``footprint`` [N]: texels per pixel."""
        level = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0, len(self.levels) - 1)
        lo = np.floor(level).astype(np.int64)
        w = (level - lo)[:, None]
        out = np.zeros((len(x), 3))
        for k in np.unique(lo):
            m = lo == k
            a = self._at(int(k), x[m], y[m])
            b = self._at(min(int(k) + 1, len(self.levels) - 1), x[m], y[m])
            out[m] = a * (1 - w[m]) + b * w[m]
        return out

    def _at(self, k: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        # Level k halves the resolution k times; pyrDown rounds odd sizes up.
        H0, W0 = self.shape
        H, W = self.levels[k].shape[:2]
        return bilinear(self.levels[k], x * (W / W0), y * (H / H0), self.wrap)


@lru_cache(maxsize=8)
def panorama_strip(names: tuple[str, ...], height: int = 512) -> np.ndarray:
    """Photos resized to one height and placed side by side: a 360-degree strip."""
    import cv2

    parts = [cv2.resize(photo(n), (round(photo(n).shape[1] * height / photo(n).shape[0]), height),
                        interpolation=cv2.INTER_AREA) for n in names]
    strip = np.concatenate(parts, axis=1)
    strip.setflags(write=False)
    return strip


class Panorama:
    """A distant cylindrical environment: colour depends on the ray direction only.

    Azimuth about world +y spans the strip's width once; elevation uses the same angle per
    texel, mirrored beyond the strip's top and bottom. Being infinitely far, it turns with
    the camera (as PMO's panorama crops do) and shows no parallax.
    """

    def __init__(self, names: tuple[str, ...], azimuth_deg: float = 0.0):
        strip = panorama_strip(tuple(names))
        self.texture = Texture(strip, wrap=(True, False))
        self.H, self.W = strip.shape[:2]
        self.rad_per_texel = 2 * np.pi / self.W
        self.azimuth = np.deg2rad(azimuth_deg)

    def sample(self, dirs: np.ndarray, pixel_angle: np.ndarray) -> np.ndarray:
        """dirs [N, 3] unit world directions, pixel_angle [N] radians -> colours [N, 3]."""
        az = np.arctan2(dirs[:, 0], dirs[:, 2]) + self.azimuth
        el = np.arcsin(np.clip(dirs[:, 1], -1.0, 1.0))
        x = (az / (2 * np.pi) + 0.5) * self.W
        y = self.H / 2 - el / self.rad_per_texel
        # Mirror rows outside the strip so looking down from high elevations stays textured.
        y = np.abs(np.mod(y, 2 * self.H) - self.H)
        y = self.H - y
        return self.texture.sample(x, y, pixel_angle / self.rad_per_texel)
