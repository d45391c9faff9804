"""Software rendering of task states to RGB arrays (numpy only: no OpenGL, no display).

Polygons are filled by exact half-plane tests at pixel centres on a 2× supersampled grid, then
averaged down (anti-aliasing). Goal discs are drawn under the objects, object indices as small
bitmap digits on top, and the pusher where the last push left it.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["PALETTE", "render_state"]

PALETTE = np.array([[230, 25, 75], [60, 180, 75], [67, 99, 216], [245, 130, 49], [145, 30, 180],
                    [66, 212, 244], [240, 50, 230], [128, 128, 0]], dtype=np.float64)
GROUP_COLOURS = np.array([[220, 60, 60], [50, 110, 220]], dtype=np.float64)
BACKGROUND, PUSHER, TEXT = np.array([247, 245, 240.0]), np.array([70, 70, 70.0]), np.array([255, 255, 255.0])
_DIGITS = {  # 3 x 5 bitmap font
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111", "3": "111001111001111",
    "4": "101101111001001", "5": "111100111001111", "6": "111100111101111", "7": "111001001001001",
    "8": "111101111101111", "9": "111101111001111",
}
_SS = 2


def render_state(task, state: torch.Tensor, size: int = 256, extent: float = 6.0) -> np.ndarray:
    """RGB ``(size, size, 3)`` uint8 image of one state ``(N, 6)`` of ``task``, world square ±``extent``.

    Example:
        >>> import torch, rtg
        >>> env = rtg.make_env("sorting", seed=0)
        >>> img = render_state(env.task, env.reset()["state"][0], size=64)
        >>> img.shape, img.dtype.name
        ((64, 64, 3), 'uint8')
    """
    if size < 16:
        raise ValueError(f"size must be >= 16 pixels, got {size}")
    n = size * _SS
    img = np.empty((n, n, 3))
    img[:] = BACKGROUND
    scale = n / (2 * extent)  # pixels per world unit
    to_px = lambda p: np.stack([(p[..., 0] + extent) * scale, (extent - p[..., 1]) * scale], -1)
    colour_by_group = len(set(task.labels)) > 1
    for region in task.goal_regions():
        tint = GROUP_COLOURS[region.label] if colour_by_group else np.array([60, 160, 90.0])
        _disc(img, to_px(np.array(region.centre)), region.radius * scale, 0.6 * BACKGROUND + 0.4 * tint / 1.4, ring=tint)
    state = state.detach().to("cpu", torch.float64)
    world = task.geometry.world_vertices(state).numpy()
    mask = task.scene.vertex_mask.numpy()
    for k in range(task.scene.num_bodies):
        poly = to_px(world[k][mask[k]])
        if k == 0:
            colour = PUSHER
        elif colour_by_group:
            colour = GROUP_COLOURS[task.labels[k - 1]]
        else:
            colour = PALETTE[(k - 1) % len(PALETTE)]
        _polygon(img, poly, colour)
    for k in range(1, task.scene.num_bodies):
        _digits(img, str(k), to_px(state[k, :2].numpy()), max(1, int(0.09 * scale)))
    small = img.reshape(size, _SS, size, _SS, 3).mean((1, 3))
    return np.clip(small, 0, 255).astype(np.uint8)


def _box(img: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Pixel index ranges covering [lo, hi] (x, y), clipped to the image; None if empty."""
    n = img.shape[0]
    x0, y0 = np.maximum(np.floor(lo).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(hi).astype(int) + 1, n)
    if x0 >= x1 or y0 >= y1:
        return None
    ys, xs = np.mgrid[y0:y1, x0:x1] + 0.5
    return (slice(y0, y1), slice(x0, x1)), xs, ys


def _polygon(img: np.ndarray, poly: np.ndarray, colour: np.ndarray) -> None:
    """Fill a convex polygon given in pixel coordinates (clockwise on screen: y points down)."""
    box = _box(img, poly.min(0), poly.max(0))
    if box is None:
        return
    idx, xs, ys = box
    inside = np.ones(xs.shape, dtype=bool)
    for a, b in zip(poly, np.roll(poly, -1, 0)):
        inside &= (b[0] - a[0]) * (ys - a[1]) - (b[1] - a[1]) * (xs - a[0]) <= 0
    img[idx][inside] = colour


def _disc(img: np.ndarray, centre: np.ndarray, radius: float, fill: np.ndarray, ring: np.ndarray) -> None:
    box = _box(img, centre - radius - 2, centre + radius + 2)
    if box is None:
        return
    idx, xs, ys = box
    r = np.hypot(xs - centre[0], ys - centre[1])
    img[idx][r <= radius] = fill
    img[idx][np.abs(r - radius) <= 1.5] = ring


def _digits(img: np.ndarray, text: str, centre: np.ndarray, cell: int) -> None:
    width = len(text) * 4 * cell - cell
    x0, y0 = int(centre[0] - width / 2), int(centre[1] - 2.5 * cell)
    n = img.shape[0]
    for c, ch in enumerate(text):
        bits = _DIGITS[ch]
        for r in range(5):
            for q in range(3):
                if bits[3 * r + q] == "1":
                    x, y = x0 + (4 * c + q) * cell, y0 + r * cell
                    if 0 <= x and x + cell <= n and 0 <= y and y + cell <= n:
                        img[y:y + cell, x:x + cell] = TEXT
