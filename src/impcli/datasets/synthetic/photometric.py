"""Photometric changes between the views: another lighting, and a camera response from linear light to 8 bits."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .types import Lighting, unit


def _perturb_lighting(rng: np.random.Generator, light: Lighting) -> Lighting:
    """The same scene under changed illumination (moved/dimmed light), half of the time."""
    if rng.random() < 0.5:
        return light
    new = Lighting(ambient=float(np.clip(light.ambient * math.exp(rng.normal(0, 0.3)), 0.15, 0.8)),
                   intensity=float(np.clip(light.intensity * math.exp(rng.normal(0, 0.4)), 0.2, 1.5)),
                   direction=None if light.direction is None else unit(light.direction + rng.normal(0, 0.3, 3)),
                   position=None if light.position is None else light.position + rng.normal(0, 0.5, 3),
                   reference_distance=light.reference_distance,
                   occluders=light.occluders if rng.random() < 0.7 else [])
    return new


def camera_response(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Exposure, white balance, vignetting, gamma, blur, noise and JPEG: linear float -> uint8."""
    h, w = img.shape[:2]
    gain = math.exp(rng.uniform(math.log(0.55), math.log(1.7)))
    wb = (gain * np.exp(rng.normal(0.0, 0.08, 3))).astype(np.float32)
    img = img * wb
    img += rng.normal(0.0, 0.02, 3).astype(np.float32)
    if rng.random() < 0.3:
        yy, xx = np.ogrid[0:h, 0:w]
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        img *= (1.0 - rng.uniform(0.15, 0.5) * r2 / 2.0).astype(np.float32)[..., None]
    # Gamma through a lookup table: far cheaper than a per-pixel power.
    levels = 4096
    lut = (np.linspace(0.0, 1.0, levels, dtype=np.float32) ** np.float32(1.0 / rng.uniform(1.6, 2.8))).astype(np.float32)
    np.clip(img, 0.0, 1.0, out=img)
    img = lut[(img * np.float32(levels - 1) + np.float32(0.5)).astype(np.int16)]
    # Optics always blur a little (this also anti-aliases the plane edges).
    sigma = rng.uniform(0.45, 0.8)
    r = rng.random()
    if r < 0.2:
        sigma = rng.uniform(0.9, 2.0)  # defocus
    img = np.asarray(cv2.GaussianBlur(img, (0, 0), sigma), np.float32)  # float32 in and out
    if r > 0.9:  # motion blur
        length = int(rng.integers(3, 10))
        k = np.zeros((length, length), np.float32)
        k[length // 2, :] = 1.0 / length
        rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), rng.uniform(0, 180), 1.0)
        k = np.asarray(cv2.warpAffine(k, rot, (length, length)), np.float32)
        img = np.asarray(cv2.filter2D(img, -1, k / max(k.sum(), 1e-6)), np.float32)
    # Mostly luminance noise (demosaicing correlates the channels), and one draw per pixel is cheap.
    noise = rng.standard_normal((h, w, 1), dtype=np.float32)
    noise *= np.float32(rng.uniform(1.0, 8.0))  # in 8-bit levels
    if rng.random() < 0.4:  # shot noise: stronger in bright regions
        noise = noise * np.sqrt(np.maximum(img, 0.0))
    img *= np.float32(255.0)
    img += noise
    img += np.float32(0.5)
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.7:
        quality = int(rng.integers(30, 96))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok and (decoded := cv2.imdecode(buf, cv2.IMREAD_COLOR)) is not None:
            out = np.ascontiguousarray(decoded[..., ::-1])
    return out
