"""The simulated camera view during contour following (the paper's Fig. 12).

Renders what the fixed (eye-to-hand) camera would see at a visual step: the
object image (:func:`ibvs_jax.contour.default_image` by default), the desired
contour, the arm (base, elbow and tip projected through the camera with
:func:`ibvs_jax.camera.project`, links drawn as thick lines, so the part of
link 1 outside the field of view is clipped), the tip's recent trail and the
current command ``f*``. Offline numpy + OpenCV (drawing) + Pillow (GIF):
nothing here is traced by JAX.

* :func:`render_frame` — one (H, W, 3) uint8 RGB frame;
* :func:`montage` — frames every ``period`` seconds (paper: 0.62 s) tiled
  into one PNG;
* :func:`animate` — an animated GIF of a time window (default: the second lap).

The arm is drawn *over* the object (it moves in the object's plane, above the
table; no occlusion model). Colours follow :data:`ibvs_jax.plots.COLORS`.
"""

from __future__ import annotations

import os
from typing import Sequence

import cv2
import numpy as np

from . import _io
from . import camera as _camera
from . import contour as _contour

#: RGB colours (0–255) of the drawing.
DESIRED_RGB = (40, 40, 40)
TRAIL_RGB = (27, 158, 119)  # plots.COLORS["smc_tanh"]
ARM_RGB = (70, 110, 190)
JOINT_RGB = (30, 50, 110)
TIP_RGB = (217, 95, 2)  # plots.COLORS["pi"]: the tip marker stands out on green
CMD_RGB = (231, 41, 138)

_SHIFT = 4  # fractional bits of cv2 drawing coordinates (sub-pixel, anti-aliased)
_ONE = 1 << _SHIFT


def _fix(p: np.ndarray) -> tuple[int, int]:
    """Pixel (u, v) → cv2 fixed-point coordinates, clamped far outside the image (cv2 clips)."""
    q = np.clip(np.round(np.asarray(p, dtype=np.float64) * _ONE), -(2**24), 2**24)
    return int(q[0]), int(q[1])


class ViewData:
    """Everything :func:`render_frame` needs, precomputed once per rollout (numpy).

    Args:
      sc: the :class:`~ibvs_jax.sim.Scenario` (true camera and arm are used).
      t: (T,) s.  q: (T, 2) true joint angles, rad.  f_star: (T, 2) command, px.
      image: (H, W) or (H, W, 3) uint8 background (default: the built-in object).
      desired: (M, 2) samples of the desired contour, px (default: ``desired_per_segment``
        samples per spline segment of ``sc.path``).
    """

    def __init__(self, sc, t, q, f_star, image=None, desired=None, desired_per_segment: int = 4):
        self.t = np.asarray(t, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        l1, l2 = (float(x) for x in np.asarray(sc.robot.l, dtype=np.float64))
        elbow = np.stack([l1 * np.cos(q[:, 0]), l1 * np.sin(q[:, 0])], axis=-1)
        q12 = q[:, 0] + q[:, 1]
        tip = elbow + np.stack([l2 * np.cos(q12), l2 * np.sin(q12)], axis=-1)  # robot.forward_kinematics
        cam = sc.camera
        # One camera.project call for every joint position of the run (not one per frame).
        pts = np.concatenate([np.zeros((1, 2)), elbow, tip], axis=0)
        px = np.asarray(_camera.project(cam, np.asarray(pts, dtype=np.asarray(cam.mu).dtype)), dtype=np.float64)
        T = len(q)
        self.base_px, self.elbow_px, self.tip_px = px[0], px[1:T + 1], px[T + 1:]
        self.f_star = np.asarray(f_star, dtype=np.float64)
        if desired is None:
            n = sc.path.n_segments
            s = np.linspace(0.0, n, desired_per_segment * n, endpoint=False)
            desired = sc.path.point(np.asarray(s, dtype=np.asarray(sc.path.length).dtype))
        self.desired = np.asarray(desired, dtype=np.float64)
        if image is None:
            image = _contour.default_image(cam)
        img = np.asarray(image)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        if img.shape[:2] != (cam.height, cam.width):
            raise ValueError(
                f"image must be {cam.height}×{cam.width} (the camera's size); got {img.shape[0]}×{img.shape[1]}."
            )
        # Lighten the background a little so the drawing reads on the dark object.
        self.background = (0.55 * img.astype(np.float64) + 0.45 * 235).astype(np.uint8)
        self.width, self.height = int(cam.width), int(cam.height)


def render_frame(
    view: ViewData, k: int, *, trail_s: float = 3.0, label: str | None = None, box: tuple | None = None
) -> np.ndarray:
    """Camera view at visual step ``k``: (H, W, 3) uint8 RGB (or the ``box``
    = (u0, v0, u1, v1) crop of it).

    Draws the desired contour (thin dark line), the tip's trail over the last
    ``trail_s`` seconds (green), the arm links and joints (blue; the base is
    outside the default field of view), the command ``f*(t_k)`` (magenta ring),
    the tip (orange dot) and a time stamp (``label`` replaces it).
    """
    k = int(np.clip(k, 0, len(view.t) - 1))
    img = np.ascontiguousarray(view.background.copy())
    aa = cv2.LINE_AA
    pts = np.round(view.desired * _ONE).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], True, DESIRED_RGB, 1, aa, _SHIFT)
    k0 = int(np.searchsorted(view.t, view.t[k] - trail_s))
    if k - k0 >= 1:
        tr = np.round(view.tip_px[k0:k + 1] * _ONE).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [tr], False, TRAIL_RGB, 2, aa, _SHIFT)
    base, elbow, tip = view.base_px, view.elbow_px[k], view.tip_px[k]
    cv2.line(img, _fix(base), _fix(elbow), ARM_RGB, 14, aa, _SHIFT)
    cv2.line(img, _fix(elbow), _fix(tip), ARM_RGB, 10, aa, _SHIFT)
    for p, r in ((base, 12), (elbow, 10)):
        cv2.circle(img, _fix(p), r * _ONE, JOINT_RGB, -1, aa, _SHIFT)
    cv2.circle(img, _fix(view.f_star[k]), 7 * _ONE, CMD_RGB, 2, aa, _SHIFT)
    cv2.circle(img, _fix(tip), 4 * _ONE, TIP_RGB, -1, aa, _SHIFT)
    if box is not None:
        img = np.ascontiguousarray(img[box[1]:box[3], box[0]:box[2]])
    text = label if label is not None else f"t = {view.t[k]:5.2f} s"
    cv2.putText(img, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.65, (20, 20, 20), 2, aa)
    return img


def frame_indices(t: np.ndarray, start: float, stop: float, period: float) -> np.ndarray:
    """Visual-step indices nearest to ``start, start + period, …`` (< ``stop``)."""
    t = np.asarray(t, dtype=np.float64)
    if not period > 0:
        raise ValueError(f"period must be > 0 s; got {period!r}.")
    times = np.arange(start, stop - 1e-9, period)
    hi = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    idx = np.where(np.abs(t[hi] - times) < np.abs(t[hi - 1] - times), hi, hi - 1)
    return np.unique(idx)


def _crop_box(view: ViewData, margin: int = 36) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) of the desired contour's bounding box plus ``margin`` px."""
    lo = np.floor(view.desired.min(axis=0)).astype(int) - margin
    hi = np.ceil(view.desired.max(axis=0)).astype(int) + margin
    return max(lo[0], 0), max(lo[1], 0), min(hi[0], view.width), min(hi[1], view.height)


def _frames(view: ViewData, start: float, stop: float, period: float, scale: float, crop: bool,
            label: bool) -> tuple[np.ndarray, list]:
    """Indices of the frames every ``period`` s in ``[start, stop)`` and the rendered,
    cropped, scaled RGB frames (shared by :func:`montage` and :func:`animate`)."""
    idx = frame_indices(view.t, start, stop, period)
    if len(idx) == 0:
        raise ValueError(f"no visual steps in [{start}, {stop}) s.")
    box = _crop_box(view) if crop else (0, 0, view.width, view.height)
    frames = []
    for k in idx:
        fr = render_frame(view, int(k), label=f"{view.t[k]:.2f} s" if label else None, box=box)
        if scale != 1.0:
            fr = cv2.resize(fr, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        frames.append(fr)
    return idx, frames


def montage(
    view: ViewData,
    path: str | os.PathLike,
    *,
    start: float,
    stop: float,
    period: float = 0.62,
    cols: int = 7,
    scale: float = 0.5,
    crop: bool = True,
    title: str | None = None,
) -> dict:
    """Frames every ``period`` s in ``[start, stop)`` tiled ``cols`` wide into a PNG.

    Each tile is cropped to the contour's bounding box (``crop``) and scaled
    by ``scale``. Returns ``{"path", "n_frames", "times"}``.
    """
    idx, tiles = _frames(view, start, stop, period, scale, crop, label=True)
    h, w = tiles[0].shape[:2]
    cols = max(1, min(int(cols), len(tiles)))
    rows = -(-len(tiles) // cols)
    pad = 4
    head = 34 if title else 0
    sheet = np.full((head + rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        y, x = head + pad + r * (h + pad), pad + c * (w + pad)
        sheet[y:y + h, x:x + w] = tile
    if title:
        cv2.putText(sheet, title, (pad + 4, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 1, cv2.LINE_AA)
    with _io.atomic_path(path, ".png") as tmp:
        if not cv2.imwrite(tmp, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {os.fspath(path)!r}")
    return {"path": os.fspath(path), "n_frames": int(len(idx)), "times": [float(view.t[k]) for k in idx]}


def animate(
    view: ViewData,
    path: str | os.PathLike,
    *,
    start: float,
    stop: float,
    step_s: float = 0.2,
    speedup: float = 2.0,
    scale: float = 0.8,
    colors: int = 48,
    crop: bool = True,
) -> dict:
    """Animated GIF of the camera view in ``[start, stop)``, one frame every
    ``step_s`` seconds of simulated time, played ``speedup`` × faster than real
    time (Pillow's GIF writer; frames after the first store only what changed).
    Returns ``{"path", "n_frames", "frame_ms"}``."""
    from PIL import Image

    _, rgb = _frames(view, start, stop, step_s, scale, crop, label=False)
    frames = [Image.fromarray(fr).quantize(colors=colors, method=Image.Quantize.MEDIANCUT) for fr in rgb]
    frame_ms = int(round(1000.0 * step_s / speedup))
    with _io.atomic_path(path, ".gif") as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=frame_ms, loop=0,
                       optimize=False, disposal=1)
    return {"path": os.fspath(path), "n_frames": len(frames), "frame_ms": frame_ms}


def snapshot_grid_times(t: Sequence[float], start: float, stop: float, period: float = 0.62) -> list[float]:
    """The times :func:`montage` would show (for captions and the report)."""
    t = np.asarray(t, dtype=np.float64)
    return [float(t[k]) for k in frame_indices(t, start, stop, period)]
