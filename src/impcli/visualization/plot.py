"""Match plots drawn with OpenCV (anti-aliased lines) and Pillow (text): no matplotlib.

Every function is pure: it takes arrays and returns a new RGB uint8 image (H, W, 3).
Keypoints are in ORIGINAL image pixels with pixel centres at integer coordinates, as
everywhere in impcli; the plot scales them to the displayed images.
"""

from __future__ import annotations

import colorsys
import os
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Sequence

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont, ImageOps

RGB = tuple[int, int, int]

BACKGROUND: RGB = (24, 26, 31)
PANEL: RGB = (36, 39, 46)
TEXT: RGB = (236, 238, 242)
MUTED: RGB = (150, 156, 168)
GRID: RGB = (62, 66, 76)
INLIER: RGB = (46, 204, 113)
OUTLIER: RGB = (231, 76, 60)
KEYPOINTS0: RGB = (93, 173, 226)
KEYPOINTS1: RGB = (52, 120, 196)
MATCHES: RGB = (241, 196, 15)

GAP = 8  # pixels between the two images
PAD = 12  # margin around text and charts
# cv2 draws with sub-pixel precision when coordinates are fixed-point with this many bits.
_SHIFT = 4


# --- images ----------------------------------------------------------------------------------


def load_rgb(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as RGB uint8, EXIF orientation applied (the frame keypoints refer to)."""
    from ..io.images import quiet_pillow

    with quiet_pillow(), Image.open(path) as image:
        image = ImageOps.exif_transpose(image)
        if image.mode in ("I;16", "I;16B", "I;16L", "I"):
            # 16-bit grey: scale to 8 bits by its own range rather than clipping.
            array = np.asarray(image, np.float64)
            lo, hi = float(array.min()), float(array.max())
            array = np.zeros_like(array) if hi <= lo else (array - lo) * (255.0 / (hi - lo))
            return np.repeat(array.astype(np.uint8)[:, :, None], 3, axis=2)
        return np.asarray(image.convert("RGB"))


def as_rgb(image: np.ndarray) -> np.ndarray:
    """Grey (H, W), RGBA or float images to RGB uint8."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        scale = 255.0 if image.dtype.kind == "f" and image.max() <= 1.0 else 255.0 / max(float(image.max()), 1.0)
        image = np.clip(image.astype(np.float64) * scale, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3])


@dataclass(frozen=True)
class Layout:
    """Where the two images sit on the canvas: scale (display / original) and x offset."""

    scale0: tuple[float, float]
    scale1: tuple[float, float]
    offset1: int
    height: int
    width: int

    def to_display(self, xy: np.ndarray, which: int) -> np.ndarray:
        """Original-pixel (N, 2) coordinates of image `which` to canvas coordinates."""
        sx, sy = self.scale0 if which == 0 else self.scale1
        out = np.empty_like(np.asarray(xy, np.float64).reshape(-1, 2))
        # Pixel centres: (x + 0.5) scales, not x.
        out[:, 0] = (xy[:, 0] + 0.5) * sx - 0.5 + (self.offset1 if which == 1 else 0)
        out[:, 1] = (xy[:, 1] + 0.5) * sy - 0.5
        return out


def side_by_side(image0: np.ndarray, image1: np.ndarray, max_height: int = 600) -> tuple[np.ndarray, Layout]:
    """Both images at one height (the smaller one's, at most `max_height`), side by side."""
    image0, image1 = as_rgb(image0), as_rgb(image1)
    height = int(min(image0.shape[0], image1.shape[0], max_height))
    parts, scales = [], []
    for image in (image0, image1):
        h, w = image.shape[:2]
        width = max(1, round(w * height / h))
        interpolation = cv2.INTER_AREA if height < h else cv2.INTER_LINEAR
        parts.append(cv2.resize(image, (width, height), interpolation=interpolation))
        scales.append((width / w, height / h))
    width = parts[0].shape[1] + GAP + parts[1].shape[1]
    canvas = np.full((height, width, 3), BACKGROUND, np.uint8)
    canvas[:, : parts[0].shape[1]] = parts[0]
    offset1 = parts[0].shape[1] + GAP
    canvas[:, offset1:] = parts[1]
    return canvas, Layout(scales[0], scales[1], offset1, height, width)


# --- matches and epipolar lines ----------------------------------------------------------------


def _fixed(xy: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(xy) * (1 << _SHIFT)).astype(np.int32)


def draw_matches(
    canvas: np.ndarray,
    layout: Layout,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    matches: np.ndarray,
    inliers: np.ndarray,
    alpha: float = 0.85,
) -> np.ndarray:
    """Lines between matched keypoints: outliers red and faint, inliers green on top."""
    out = canvas.copy()
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    if len(matches) == 0:
        return out
    inliers = np.asarray(inliers, bool).reshape(-1)
    if inliers.shape[0] != len(matches):
        inliers = np.zeros(len(matches), bool)
    p0 = _fixed(layout.to_display(np.asarray(keypoints0)[matches[:, 0]], 0))
    p1 = _fixed(layout.to_display(np.asarray(keypoints1)[matches[:, 1]], 1))
    # Outliers first and fainter, so that the inliers (what a user checks) stay on top.
    for mask, colour, opacity in ((~inliers, OUTLIER, 0.55 * alpha), (inliers, INLIER, alpha)):
        if not mask.any():
            continue
        overlay = out.copy()
        for a, b in zip(p0[mask], p1[mask]):
            cv2.line(overlay, tuple(a), tuple(b), colour, 1, cv2.LINE_AA, _SHIFT)
        for point in np.concatenate([p0[mask], p1[mask]]):
            cv2.circle(overlay, tuple(point), 2 << _SHIFT, colour, -1, cv2.LINE_AA, _SHIFT)
        out = cv2.addWeighted(overlay, opacity, out, 1.0 - opacity, 0.0)
    return out


def palette(n: int) -> list[RGB]:
    """n distinct, bright colours (evenly spaced hues)."""
    # Hues 0.1 to 0.9 skip pure red, the colour of outliers.
    return [tuple(int(255 * c) for c in colorsys.hsv_to_rgb(0.1 + 0.8 * i / max(n, 1), 0.75, 1.0))  # type: ignore[misc]
            for i in range(n)]


def _clip_line(line: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The two ends of the line a x + b y + c = 0 inside [0, width] x [0, height], if it crosses."""
    a, b, c = line
    points = []
    if abs(b) > 1e-12:
        for x in (0.0, width):
            y = -(a * x + c) / b
            if 0.0 <= y <= height:
                points.append((x, y))
    if abs(a) > 1e-12:
        for y in (0.0, height):
            x = -(b * y + c) / a
            if 0.0 <= x <= width:
                points.append((x, y))
    if len(points) < 2:
        return None
    points.sort()
    return np.array(points[0]), np.array(points[-1])


def draw_epipolar_lines(
    canvas: np.ndarray,
    layout: Layout,
    sizes: tuple[tuple[int, int], tuple[int, int]],
    F: np.ndarray,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    matches: np.ndarray,
    inliers: np.ndarray,
    count: int,
) -> np.ndarray:
    """Epipolar lines of `count` matches (inliers first, evenly spread), one colour per match.

    The line of x0 (F x0) is drawn in image 1 through x1, and that of x1 (F^T x1) in image 0
    through x0: a good F makes every line pass through its point.
    """
    out = canvas.copy()
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    if count <= 0 or len(matches) == 0 or F is None:
        return out
    inliers = np.asarray(inliers, bool).reshape(-1)
    pool = np.flatnonzero(inliers) if inliers.any() else np.arange(len(matches))
    chosen = pool[np.linspace(0, len(pool) - 1, min(count, len(pool))).round().astype(int)]
    F = np.asarray(F, np.float64)
    for colour, index in zip(palette(len(chosen)), chosen):
        x0 = np.asarray(keypoints0, np.float64)[matches[index, 0]]
        x1 = np.asarray(keypoints1, np.float64)[matches[index, 1]]
        lines = ((1, F @ np.array([x0[0], x0[1], 1.0]), x1), (0, F.T @ np.array([x1[0], x1[1], 1.0]), x0))
        for which, line, point in lines:
            w, h = sizes[which]
            ends = _clip_line(line, w - 1.0, h - 1.0)
            if ends is not None:
                a, b = _fixed(layout.to_display(np.stack(ends), which))
                cv2.line(out, tuple(a), tuple(b), colour, 2, cv2.LINE_AA, _SHIFT)
            centre = _fixed(layout.to_display(point[None], which))[0]
            cv2.circle(out, tuple(centre), 4 << _SHIFT, colour, -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(out, tuple(centre), 4 << _SHIFT, BACKGROUND, 1, cv2.LINE_AA, _SHIFT)
    return out


# --- text panels -------------------------------------------------------------------------------


@lru_cache(maxsize=8)
def font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """Pillow's built-in font at `size` pixels (a bitmap font where FreeType is missing)."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):
        return ImageFont.load_default()


def _text_width(draw: ImageDraw.ImageDraw, text: str, face: Any) -> int:
    left, _, right, _ = draw.textbbox((0, 0), text, font=face)
    return int(right - left)


def header(width: int, title: str, subtitle: str = "", legend: bool = True) -> np.ndarray:
    """A dark band with a title line, a muted subtitle line and an inlier / outlier legend."""
    big, small = font(20), font(14)
    height = PAD + 24 + (20 if subtitle else 0) + PAD - 4
    panel = Image.new("RGB", (width, height), PANEL)
    draw = ImageDraw.Draw(panel)
    draw.text((PAD, PAD), title, fill=TEXT, font=big)
    if subtitle:
        draw.text((PAD, PAD + 26), subtitle, fill=MUTED, font=small)
    if legend:
        x = width - PAD
        for label, colour in (("outliers", OUTLIER), ("inliers", INLIER)):
            x -= _text_width(draw, label, small)
            draw.text((x, PAD + 4), label, fill=TEXT, font=small)
            x -= 22
            draw.line([(x, PAD + 12), (x + 16, PAD + 12)], fill=colour, width=3)
            x -= 14
    return np.asarray(panel)


# --- the per-block strip ---------------------------------------------------------------------


def iteration_strip(
    iterations: Sequence[dict[str, Any]],
    width: int,
    final: tuple[int, int] | None = None,
    height: int = 190,
) -> np.ndarray:
    """A bar chart of the per-block trace: keypoints kept in each image, matches and inliers.

    One group of bars per block, then a "final" group with `final` = (matches, inliers) of the
    result (after pose-guided matching when the trace has that stage). Numbers are written
    above the bars; a block without a pose estimate has no inlier bar.
    """
    series = (("keypoints0", "keypoints 0", KEYPOINTS0), ("keypoints1", "keypoints 1", KEYPOINTS1),
              ("matches", "matches", MATCHES), ("inliers", "inliers", INLIER))
    groups = [dict(it, label=f"block {it['block']}") for it in iterations if "block" in it]
    if final is not None:
        guided = any(it.get("stage") == "pose_guided" for it in iterations)
        groups.append({"matches": final[0], "inliers": final[1], "label": "final, guided" if guided else "final"})
    panel = Image.new("RGB", (width, height), PANEL)
    draw = ImageDraw.Draw(panel)
    small, tiny = font(14), font(11)
    draw.text((PAD, PAD - 4), "per block", fill=TEXT, font=small)
    # Legend on the title line.
    x = PAD + _text_width(draw, "per block", small) + 24
    for _, label, colour in series:
        draw.rectangle([x, PAD, x + 10, PAD + 10], fill=colour)
        draw.text((x + 15, PAD - 3), label, fill=MUTED, font=tiny)
        x += 15 + _text_width(draw, label, tiny) + 16
    if not groups:
        draw.text((PAD, height // 2), "no iterations recorded", fill=MUTED, font=small)
        return np.asarray(panel)

    top, bottom = PAD + 34, height - PAD - 18  # chart area (bars grow up from `bottom`)
    left, right = PAD, width - PAD
    peak = max(max(int(g.get(key, 0) or 0) for key, _, _ in series) for g in groups) or 1
    draw.line([(left, bottom), (right, bottom)], fill=GRID, width=1)
    slot = (right - left) / len(groups)
    bar = max(2.0, min(28.0, slot * 0.8 / len(series)))
    for i, group in enumerate(groups):
        present = [(key, colour) for key, _, colour in series if key in group]
        centre = left + slot * (i + 0.5)
        x0 = centre - bar * len(present) / 2  # the bars a group has, centred in its slot
        for j, (key, colour) in enumerate(present):
            value = int(group[key] or 0)
            bx = x0 + j * bar
            by = bottom - (bottom - top) * value / peak
            draw.rectangle([bx + 1, by, bx + bar - 1, bottom], fill=colour)
            if bar >= 14:
                label = str(value)
                tw = _text_width(draw, label, tiny)
                draw.text((bx + bar / 2 - tw / 2, by - 13), label, fill=MUTED, font=tiny)
        tw = _text_width(draw, group["label"], tiny)
        draw.text((centre - tw / 2, bottom + 3), group["label"], fill=MUTED, font=tiny)
    return np.asarray(panel)


# --- the whole figure ------------------------------------------------------------------------


def stack(parts: Sequence[np.ndarray]) -> np.ndarray:
    """Panels of one width on top of each other, separated by a thin background line."""
    width = max(p.shape[1] for p in parts)
    rows = []
    for i, part in enumerate(parts):
        if part.shape[1] < width:
            part = np.concatenate([part, np.full((part.shape[0], width - part.shape[1], 3), BACKGROUND, np.uint8)], 1)
        rows.append(part)
        if i < len(parts) - 1:
            rows.append(np.full((2, width, 3), BACKGROUND, np.uint8))
    return np.concatenate(rows, 0)


def match_figure(
    image0: np.ndarray,
    image1: np.ndarray,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    matches: np.ndarray,
    inliers: np.ndarray,
    title: str,
    subtitle: str = "",
    F: np.ndarray | None = None,
    epipolar: int = 0,
    iterations: Sequence[dict[str, Any]] | None = None,
    max_height: int = 600,
) -> np.ndarray:
    """Header, the two images with their matches (and epipolar lines), and the optional strip."""
    sizes = ((image0.shape[1], image0.shape[0]), (image1.shape[1], image1.shape[0]))
    canvas, layout = side_by_side(image0, image1, max_height)
    # With epipolar lines on top, the matches step back.
    alpha = 0.45 if epipolar and F is not None else 0.85
    canvas = draw_matches(canvas, layout, keypoints0, keypoints1, matches, inliers, alpha)
    if epipolar and F is not None:
        canvas = draw_epipolar_lines(canvas, layout, sizes, F, keypoints0, keypoints1, matches, inliers, epipolar)
    parts = [header(layout.width, title, subtitle), canvas]
    if iterations is not None:
        final = (len(np.asarray(matches).reshape(-1, 2)), int(np.count_nonzero(inliers)))
        parts.append(iteration_strip(iterations, layout.width, final))
    return stack(parts)


def save_png(image: np.ndarray, path: str | os.PathLike[str]) -> None:
    """Save an RGB image as PNG, atomically (a temporary file, then a rename)."""
    import tempfile

    folder = os.path.dirname(os.fspath(path)) or "."
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".plot.", suffix=".png")
    os.close(fd)
    try:
        Image.fromarray(as_rgb(image)).save(tmp, format="PNG")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
