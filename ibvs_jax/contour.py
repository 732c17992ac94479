"""Contour extraction from an image (SPEC §2.1; paper Fig. 5) and the built-in object.

Offline numpy + OpenCV code: it runs once, before the simulation, and is never
traced by JAX. Everything here is float64 numpy whatever ``jax_enable_x64`` says.

Conventions
-----------
* **Pixels.** ``(u, v)`` = (column, row); pixel ``(u, v)`` is the unit square
  centred on integer ``(u, v)``, so the image spans ``[-0.5, W-0.5] × [-0.5, H-0.5]``
  (OpenCV's convention, and the one :func:`ibvs_jax.camera.project` uses).
* **Image orientation.** :func:`from_image` returns the contour with a
  *positive* shoelace area computed in ``(u, v)``:
  ``A = ½ Σ (u_i v_{i+1} − u_{i+1} v_i) > 0``. This is "counter-clockwise" in the
  algebraic sense (the traversal turns from +u towards +v, as x→y in a
  right-handed frame). Because v points *down* on a screen, it looks
  **clockwise on a displayed image**: at the rightmost point the contour moves
  towards +v (down), and the object interior is always on the right-hand side
  when walking along the points on screen (on the left in the algebraic frame).
  With the default camera (image v ≈ world −y) this is clockwise seen from
  above the robot plane.
* **Start point** (deterministic, depends on the image only): the rightmost
  crossing of the contour with the horizontal line ``v = v_c`` through the
  centroid of the area the contour encloses ("three o'clock"). In
  ``mode="all_pixels"`` it is the chain pixel on row ``round(v_c)`` with the
  largest ``u``; in ``mode="smooth"`` it is the exact (interpolated) crossing.
* **World orientation.** :func:`default_object` is counter-clockwise seen from
  above (positive shoelace area in world ``(x, y)``); its image therefore has a
  negative ``(u, v)`` area, and :func:`from_image` walks it the other way.
* **Polarity.** :func:`default_image` draws a dark object (gray 40) on a light
  background (gray 210), like a part on a white table. :func:`from_image` finds
  the polarity automatically: the background is the threshold class that holds
  the majority of the image-border pixels (the object is the region that does not
  touch the border; on a tie, the minority class of the whole image).

Default mode: ``"smooth"``
--------------------------
The paper passes its PH spline through *all* contour pixels (``mode="all_pixels"``,
kept). A pixel chain is a staircase: consecutive points turn by 45° or 90° every
one or two pixels, so an interpolating spline through them has curvature spikes of
order 1 px⁻¹ everywhere, even on straight edges — the feed-rate interpolator and
the controller's feed-forward then see that jitter. ``mode="smooth"`` removes it:

1. resample the closed pixel chain at uniform arc length (0.5 px) and smooth
   it lightly (periodic Gaussian, σ = 1.5 px of arc length, by FFT) — only to get
   normals and a starting guess;
2. sub-pixel refinement (``subpixel=True``): move every point along its normal
   to where the gray level crosses the local mid-level between the object and
   background gray values read ±3 px away (bilinear interpolation; two passes,
   the second window centred on the first crossing; at most 3 px). This undoes
   the 0–1 px inward offset of OpenCV's boundary-pixel centres (mean ≈ 0.4 px).
   On thin parts — where the clean mask shows the far edge within 4 px along
   the normal: a leg, an ear, a handle or a slot a few px wide — one window end
   would read the wrong class, so there the crossing is taken at the global
   mid-level (halfway between the two classes' median gray levels). Structures
   the morphological clean-up removed (a hair across the edge) are painted with
   the background / object level first, so they do not pull the edge either;
3. smooth with a periodic "twiced" Gaussian (gain ``1 − (1 − g)²``, σ =
   ``smoothing`` = 3 px): it removes the residual noise (image noise, bilinear
   interpolation) without most of the κσ²/2 inward shrinkage of a plain
   Gaussian at sharp corners (test rectangle with 12 px corner radius:
   Hausdorff 0.13 px twiced, 0.45 px with a plain Gaussian of the same σ).
   Sharp, small features are spared: where the outline turns sharply within a
   few σ of arc length (the tip of a part a few px wide, a sharp corner, the
   bottom of a narrow slot) this smoothing cuts the feature, by ≈ 0.5 σ at a
   hairpin, and shortens the perimeter. Where it moves the outline more than
   0.25 px away from a lightly smoothed copy (twiced Gaussian of σ/3), the
   light copy is kept, over 3σ of arc on each side, handed over smoothly. On
   :func:`default_image` (≤ 0.09 px apart) and the other outlines with no such
   feature the result is exactly the twiced Gaussian. Not with
   ``subpixel=False``: the raw chain's staircase looks like such features;
4. resample at uniform arc length, ``spacing_px`` = 1.2 px by default (the
   default object's 1040 px lap then has 866 points, like the paper's 868
   command points per lap; ``n_points=868`` gives exactly that), starting at the
   start point above.

Measured on the test images (``tests/test_contour.py``; blur σ 0.8 px, noise
std 2 gray levels): the smooth contour is within 0.05–0.23 px of the true
outline (Hausdorff; 0.14 px on :func:`default_image`), the pixel chain within
0.94–1.06 px (1.05 px on :func:`default_image`). The curvature of a periodic
C2 spline through the smooth points is within 0.002 px⁻¹ RMS of an ellipse's
exact curvature (0.004–0.019 px⁻¹); through the pixel chain it is off by
0.76 px⁻¹ RMS, with ±2 px⁻¹ spikes. On silhouettes with legs, ears, antennae
and a handle 3–8 px wide and slots 4–7 px wide (blur 0.7–1.2 px, noise 2–4
gray levels, both polarities): within 0.68–0.86 px (Hausdorff) of the
binarised image's own iso-outline and 0.33–0.48 px of the gray-level
iso-contour, perimeter 0.35–0.63 % short (with neither step 3's feature rule
nor step 2's thin-part mid-level: 1.03–1.39 px, 0.73–1.29 px, 2.2–2.7 % short,
from the leg tips and slot bottoms the smoothing cut off); the PH
spline through them has no loops or cusps (min σ / mean σ ≥ 0.93).

The morphological clean-up still removes what is narrower than its kernel
(hairs, but also the last pixels of a pointed tip — 2.5–5.5 px of a spike
with a 16° point — and fills slots narrower than ≈ 3 px); ``morph_kernel=0`` keeps
them, for images without hairs or specks.

Size (~950 lines, a third of them docstrings): one offline pipeline — the
built-in object, its rendering and the extraction from an image share the
pixel and orientation conventions above; nothing here is traced.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import cv2
import numpy as np
from scipy import ndimage

__all__ = [
    "DEFAULT_OBJECT_CENTRE",
    "DEFAULT_OBJECT_CIRCLES",
    "DEFAULT_BACKGROUND_GRAY",
    "DEFAULT_OBJECT_GRAY",
    "arc_outline",
    "check_in_workspace",
    "default_image",
    "default_object",
    "from_image",
    "render_polygon",
    "signed_area",
]

#: Centre of the built-in object in the world (robot base) frame, m. The default
#: camera looks at the same point (``camera.DEFAULT_TARGET``).
DEFAULT_OBJECT_CENTRE = (0.35, 0.0)

#: The built-in object as a "belt around pulleys" (see :func:`arc_outline`):
#: circles ``(x, y, r)`` in m relative to :data:`DEFAULT_OBJECT_CENTRE`, in
#: counter-clockwise order; ``r > 0`` convex arc, ``r < 0`` concave arc.
#: A rounded, slightly wedge-shaped plate with a concave bay in its lower edge:
#: two sharp corners (r = 7 and 8 mm, ≈ 12 and 13 px in the image), a medium
#: corner (16 mm), a round end (49 mm), a concave bay (−36 mm), a gentle top arc
#: (269 mm) and straight edges. Scaled so the image perimeter through
#: ``camera.default_camera()`` is 1040 px (paper: 17.36 s × 60 px/s); world
#: perimeter ≈ 0.633 m; distance from the arm base 0.24–0.46 m.
DEFAULT_OBJECT_CIRCLES = (
    (0.058, 0.000, 0.049),  # round right end
    (0.094, 0.054, 0.007),  # sharp top-right corner
    (0.000, -0.206, 0.269),  # gentle top arc
    (-0.103, 0.054, 0.008),  # sharp top-left corner
    (-0.090, -0.045, 0.016),  # medium bottom-left corner
    (-0.018, -0.067, -0.036),  # concave bay in the lower edge
)

DEFAULT_OBJECT_GRAY = 40
DEFAULT_BACKGROUND_GRAY = 210
#: Default rendering degradations of :func:`default_image`: Gaussian blur σ (px,
#: a slightly soft lens) and additive Gaussian noise std (gray levels).
DEFAULT_BLUR_SIGMA = 0.8
DEFAULT_NOISE_STD = 2.0

_MODES = ("smooth", "all_pixels")
_PRE_SPACING = 0.5  # px, resampling step used internally by the smoothing
_PROFILE_HALF = 3.0  # px, half length of the normal gray-level profile
_PROFILE_STEP = 0.25  # px
# px, largest accepted sub-pixel correction (3, not 2: the pre-smoothed start can
# lie 2 px inside the tip of a part 3 px wide)
_MAX_SHIFT = 3.0
_PRE_SIGMA = 1.5  # px, Gaussian on the pixel chain before the sub-pixel step (normals, start)
# Feature-preserving final smoothing (see _smooth_keeping_features); defaults for smoothing = 3 px:
_LIGHT_SIGMA = 1.0 / 3.0  # × smoothing: σ of the light twiced Gaussian kept at sharp features (1 px)
_SHARP_SHIFT = 0.25  # px: the strong smoothing may move the outline this far from the light one
_SHARP_GUARD = 3.0  # × smoothing: arc length each side of a sharp feature kept light (9 px)
#: px along the normal where the clean mask is probed for a thin part (far edge within the profile)
_THIN_PROBE = np.arange(2.0, _PROFILE_HALF + 1.0 + 1e-9, 0.5)
_THIN_MARGIN = 0.1  # × class contrast: how far past the mid-level a thin part's profile must reach


# --------------------------------------------------------------------------- geometry helpers


def signed_area(points: np.ndarray) -> float:
    """Shoelace signed area of a closed polygon ``(N, 2)``: ½ Σ (x_i y_{i+1} − x_{i+1} y_i).

    Positive for counter-clockwise in the algebraic sense of the two coordinates
    (see the module docstring for what that means in image coordinates).
    """
    p = np.asarray(points, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _centroid(points: np.ndarray) -> np.ndarray:
    """Centroid of the area enclosed by a closed polygon (shoelace moments)."""
    x, y = points[:, 0], points[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = 0.5 * np.sum(cross)
    if abs(a) < 1e-12:
        return points.mean(axis=0)
    return np.array([np.sum((x + xn) * cross), np.sum((y + yn) * cross)]) / (6.0 * a)


def _closed_arclength(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Cumulative arc length at each vertex (starting at 0) and the total length."""
    seg = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return cum[:-1], float(cum[-1])


def _resample_closed(points: np.ndarray, n: int, s0: float = 0.0) -> np.ndarray:
    """``n`` points at uniform arc length along a closed polyline, the first at arc length ``s0``."""
    s, length = _closed_arclength(points)
    closed = np.vstack([points, points[:1]])
    knots = np.concatenate([s, [length]])
    t = (s0 + np.arange(n) * (length / n)) % length
    return np.stack([np.interp(t, knots, closed[:, 0]), np.interp(t, knots, closed[:, 1])], axis=-1)


def _gaussian_smooth_closed(points: np.ndarray, sigma_samples: float, twice: bool = False) -> np.ndarray:
    """Periodic Gaussian smoothing of a closed, uniformly sampled curve (exact, via FFT).

    ``twice=True`` applies Tukey's "twicing" of the Gaussian, gain ``1 − (1 − g)²``:
    flat to fourth order at low frequency, so it does not shrink curved parts
    (plain Gaussian smoothing moves a curve inward by ≈ κσ²/2), while it still
    removes high-frequency noise.
    """
    if sigma_samples <= 0:
        return points.copy()
    n = len(points)
    freq = np.fft.fftfreq(n)
    gain = np.exp(-0.5 * (2.0 * np.pi * freq * sigma_samples) ** 2)
    if twice:
        gain = 1.0 - (1.0 - gain) ** 2
    return np.real(np.fft.ifft(np.fft.fft(points, axis=0) * gain[:, None], axis=0))


def _smooth_keeping_features(
    points: np.ndarray, sigma_samples: float, exempt: np.ndarray | None = None
) -> np.ndarray:
    """Twiced Gaussian (σ = ``sigma_samples``) that spares sharp, small features.

    ``points``: closed curve at uniform arc length; ``exempt``: (N,) bool, points
    never treated as a feature (outline made by the clean-up). A twiced Gaussian
    of σ leaves arcs of radius ≫ σ alone, but where the outline turns sharply
    within a few σ of arc length (the tip of a leg or an ear a few px wide, a
    sharp corner, the bottom of a narrow slot) it cuts the feature, by ≈ 0.5 σ
    at a hairpin, and shortens the perimeter. So: ``strong`` = twiced Gaussian
    of σ, ``light`` = twiced Gaussian of ``_LIGHT_SIGMA`` · σ (removes the
    sub-pixel step's noise only); where they are more than ``_SHARP_SHIFT`` px
    apart — the strong one moves the outline — the result is ``light`` over
    ``_SHARP_GUARD`` · σ of arc length on each side (so that the strong kernel
    does not reach the feature), handed over smoothly (that zone blurred by a
    Gaussian of σ): ``strong − keep · (strong − light)``, ``keep`` ∈ [0, 1].
    Where the two never differ by ``_SHARP_SHIFT`` (e.g. :func:`default_image`,
    ≤ 0.09 px) the result is exactly ``strong``.
    """
    strong = _gaussian_smooth_closed(points, sigma_samples, twice=True)
    if sigma_samples <= 0:
        return strong
    light = _gaussian_smooth_closed(points, _LIGHT_SIGMA * sigma_samples, twice=True)
    sharp = np.linalg.norm(strong - light, axis=1) > _SHARP_SHIFT
    if exempt is not None and exempt.any():  # the strong-light gap they cause spreads over ~σ of arc
        reach = min(2 * math.ceil(sigma_samples) + 1, len(points))
        sharp &= ~ndimage.maximum_filter1d(exempt, size=reach, mode="wrap")
    if not sharp.any():
        return strong
    half = math.ceil(_SHARP_GUARD * sigma_samples)
    zone = ndimage.maximum_filter1d(sharp.astype(np.float64), size=min(2 * half + 1, len(points)), mode="wrap")
    keep = np.clip(_gaussian_smooth_closed(zone[:, None], sigma_samples)[:, 0], 0.0, 1.0)
    return strong - keep[:, None] * (strong - light)


def _dedupe_closed(points: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated points (including last == first)."""
    keep = np.any(points != np.roll(points, 1, axis=0), axis=1)
    if not keep.any():
        return points[:1]
    return points[keep]


def arc_outline(circles: Sequence[Sequence[float]], n: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """A closed G1 outline made of circular arcs joined by tangent lines.

    The "belt around pulleys" construction: the outline wraps each circle
    ``(x, y, r)`` in turn (counter-clockwise order), convex circles (``r > 0``) on
    the inside of the belt, concave ones (``r < 0``) on the outside; consecutive
    circles are joined by their common tangent. With the belt's unit direction
    ``d`` and left normal ``n``, the tangent points are ``c_i − r_i n`` and
    ``n · (c_{i+1} − c_i) = r_{i+1} − r_i``. Curvature is ``1/r`` on the arcs and
    0 on the lines (piecewise constant, like a machined part).

    Args:
      circles: ``M ≥ 2`` rows ``(x, y, r)``, units of length (e.g. m).
      n: number of output points, uniform in arc length.

    Returns:
      ``(points (n, 2), curvature (n,))`` — counter-clockwise (positive signed
      area), starting where the first arc begins; curvature signed (> 0 convex).

    Raises:
      ValueError: if two consecutive circles admit no such tangent or the belt
        does not turn exactly once (a circle that does not poke out of the hull).
    """
    c = np.asarray(circles, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2 or not np.all(np.isfinite(c)):
        raise ValueError(f"circles must be a finite (M >= 2, 3) array of (x, y, r); got shape {c.shape}.")
    if np.any(c[:, 2] == 0):
        raise ValueError("circles: every radius must be non-zero (> 0 convex, < 0 concave).")
    if isinstance(n, bool) or int(n) != n or n < 8:
        raise ValueError(f"n must be an integer >= 8; got {n!r}.")
    centre, rad = c[:, :2], c[:, 2]
    m = len(rad)
    heading = np.empty(m)  # direction of the tangent line from circle i to circle i+1
    for i in range(m):
        j = (i + 1) % m
        dvec = centre[j] - centre[i]
        dist = float(np.hypot(*dvec))
        sin_off = (rad[j] - rad[i]) / dist if dist > 0 else np.inf
        if not abs(sin_off) < 1.0:
            raise ValueError(
                f"circles {i} and {j}: no common tangent (centre distance {dist:.6g} <= |r_j - r_i| = "
                f"{abs(rad[j] - rad[i]):.6g})."
            )
        heading[i] = math.atan2(dvec[1], dvec[0]) - math.asin(sin_off)
    pieces = []  # (kind, params, length)
    turn = 0.0
    for i in range(m):
        h_in, h_out = heading[i - 1], heading[i]
        sweep = (h_out - h_in) % (2.0 * np.pi)  # heading change on this arc
        if rad[i] < 0:
            sweep -= 2.0 * np.pi
        turn += sweep
        pieces.append(("arc", (centre[i], rad[i], h_in, sweep), abs(rad[i] * sweep)))
        j = (i + 1) % m
        nrm = np.array([-math.sin(h_out), math.cos(h_out)])
        p1, p2 = centre[i] - rad[i] * nrm, centre[j] - rad[j] * nrm
        pieces.append(("line", (p1, p2), float(np.hypot(*(p2 - p1)))))
    if abs(turn - 2.0 * np.pi) > 1e-6:
        raise ValueError(
            f"circles: the outline turns by {turn / (2 * np.pi):.3f} turns, not 1 "
            "(a circle does not poke out of its neighbours' tangent line, or the order is not CCW)."
        )
    lengths = np.array([p[2] for p in pieces])
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    s = np.arange(n) * (cum[-1] / n)
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(pieces) - 1)
    pts = np.empty((n, 2))
    kappa = np.zeros(n)
    for k, (kind, par, length) in enumerate(pieces):
        sel = idx == k
        t = s[sel] - cum[k]
        if kind == "arc":
            cc, rr, h_in, sweep = par
            h = h_in + np.sign(sweep) * t / abs(rr)
            pts[sel] = cc - rr * np.stack([-np.sin(h), np.cos(h)], axis=-1)
            kappa[sel] = 1.0 / rr
        else:
            p1, p2 = par
            frac = t / length if length > 0 else np.zeros_like(t)
            pts[sel] = p1 + (p2 - p1) * frac[:, None]
    return pts, kappa


# --------------------------------------------------------------------------- built-in object


def default_object(n: int = 2048, *, centre: Sequence[float] = DEFAULT_OBJECT_CENTRE) -> np.ndarray:
    """Outline of the built-in object on the robot plane z = 0 (world frame, m).

    A non-convex rounded plate (:data:`DEFAULT_OBJECT_CIRCLES`): sharp corners of
    7 and 8 mm radius, a 16 mm corner, a 49 mm round end, a −36 mm concave bay, a
    269 mm top arc and straight edges, so curvature spans 0 … 143 m⁻¹. Seen through
    ``camera.default_camera()`` its image perimeter is ≈ 1040 px (the paper's lap:
    17.36 s at 60 px/s) and it spans u ∈ [137, 498], v ∈ [156, 355] px. All points
    are 0.24–0.46 m from the arm base (reach 0.05–0.55 m).

    Args:
      n: number of points, uniform in arc length (spacing ≈ 0.633 m / n).
      centre: world (x, y) of the design origin, m.

    Returns:
      (n, 2) float64 world (x, y), m; counter-clockwise seen from above
      (positive signed area), first point where the round right end's arc begins.
    """
    ctr = np.asarray(centre, dtype=np.float64)
    if ctr.shape != (2,) or not np.all(np.isfinite(ctr)):
        raise ValueError(f"centre must be a finite (x, y) pair in m; got {centre!r}.")
    pts, _ = arc_outline(DEFAULT_OBJECT_CIRCLES, n)
    return pts + ctr


def _project_np(cam, p_world: np.ndarray) -> np.ndarray:
    """float64 numpy version of :func:`ibvs_jax.camera.project` for planar points (…, 2)."""
    R = np.asarray(cam.R_wc, dtype=np.float64)
    t = np.asarray(cam.t_wc, dtype=np.float64)
    p = np.asarray(p_world, dtype=np.float64)
    p3 = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)
    pc = (p3 - t) @ R
    mu, u0, v0 = (float(np.asarray(x)) for x in (cam.mu, cam.u0, cam.v0))
    return np.stack([mu * pc[..., 0] / pc[..., 2] + u0, mu * pc[..., 1] / pc[..., 2] + v0], axis=-1)


def _back_project_np(cam, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 numpy back-projection of pixels onto z = 0: (world xy (…, 2), ray parameter (…))."""
    R = np.asarray(cam.R_wc, dtype=np.float64)
    t = np.asarray(cam.t_wc, dtype=np.float64)
    mu, u0, v0 = (float(np.asarray(x)) for x in (cam.mu, cam.u0, cam.v0))
    ray_c = np.stack([(f[..., 0] - u0) / mu, (f[..., 1] - v0) / mu, np.ones(f.shape[:-1])], axis=-1)
    ray_w = ray_c @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -t[2] / ray_w[..., 2]
    p = t + lam[..., None] * ray_w
    return p[..., :2], lam


def render_polygon(
    polygon_px: np.ndarray,
    width: int = 640,
    height: int = 512,
    *,
    object_gray: float = DEFAULT_OBJECT_GRAY,
    background_gray: float = DEFAULT_BACKGROUND_GRAY,
    supersample: int = 8,
    blur_sigma: float = DEFAULT_BLUR_SIGMA,
    noise_std: float = DEFAULT_NOISE_STD,
    seed: int = 0,
) -> np.ndarray:
    """Render a filled polygon, anti-aliased, into an 8-bit grayscale image.

    Area-coverage anti-aliasing: the polygon is filled on a canvas
    ``supersample`` times finer (``cv2.fillPoly`` with 4 fractional bits), and
    box-averaged back with ``cv2.INTER_AREA``, so each pixel's gray level is
    ``background + (object − background) × coverage`` (coverage quantised to
    1/supersample²). Then a Gaussian blur (σ ``blur_sigma`` px; 0 = none) and
    Gaussian noise (std ``noise_std`` gray levels) from
    ``np.random.default_rng(seed)``; rounded and clipped to uint8. Deterministic.

    Args:
      polygon_px: (N, 2) outline in pixels (u, v), either orientation; pixel
        centres at integer coordinates.
      width, height: image size, px.

    Returns:
      (height, width) uint8.
    """
    poly = np.asarray(polygon_px, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.all(np.isfinite(poly)):
        raise ValueError(f"polygon_px must be a finite (N >= 3, 2) array; got shape {poly.shape}.")
    for name, val in (("width", width), ("height", height), ("supersample", supersample)):
        if isinstance(val, bool) or int(val) != val or val < 1:
            raise ValueError(f"{name} must be a positive integer; got {val!r}.")
    for name, val in (("blur_sigma", blur_sigma), ("noise_std", noise_std)):
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name} must be finite and >= 0; got {val!r}.")
    width, height, ss = int(width), int(height), int(supersample)
    # Supersample only the polygon's bounding box (with a margin), aligned to pixels.
    lo = np.floor(poly.min(axis=0)).astype(int) - 2
    hi = np.ceil(poly.max(axis=0)).astype(int) + 3
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width, height])
    coverage = np.zeros((height, width), dtype=np.float64)
    if np.all(hi > lo):
        # cv2.fillPoly also fills the fine pixels the outline merely touches: an
        # outward bias of ~half a fine pixel, removed by moving the vertices
        # inward by that much (along the vertex normals).
        tang = np.roll(poly, -1, axis=0) - np.roll(poly, 1, axis=0)
        left = np.stack([-tang[:, 1], tang[:, 0]], axis=-1)
        left /= np.maximum(np.linalg.norm(left, axis=1, keepdims=True), 1e-12)
        poly = poly + (0.5 / ss) * np.sign(signed_area(poly)) * left
        shift = 4
        # Fine-canvas coordinate of a point: (x + 0.5) * ss - 0.5, x relative to the crop.
        fine = ((poly - lo + 0.5) * ss - 0.5) * (1 << shift)
        canvas = np.zeros(((hi[1] - lo[1]) * ss, (hi[0] - lo[0]) * ss), dtype=np.uint8)
        cv2.fillPoly(canvas, [np.round(fine).astype(np.int32).reshape(-1, 1, 2)], 255, cv2.LINE_8, shift)
        small = cv2.resize(canvas.astype(np.float32), (hi[0] - lo[0], hi[1] - lo[1]), interpolation=cv2.INTER_AREA)
        coverage[lo[1] : hi[1], lo[0] : hi[0]] = small / 255.0
    img = background_gray + (object_gray - background_gray) * coverage
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(blur_sigma), borderType=cv2.BORDER_REPLICATE)
    if noise_std > 0:
        img = img + np.random.default_rng(seed).normal(0.0, float(noise_std), img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def default_image(
    camera=None,
    *,
    seed: int = 0,
    blur_sigma: float = DEFAULT_BLUR_SIGMA,
    noise_std: float = DEFAULT_NOISE_STD,
    n: int = 8192,
) -> np.ndarray:
    """The built-in object seen by the camera: a 8-bit grayscale image.

    :func:`default_object` (``n`` points) projected through ``camera`` (default
    ``camera.default_camera()``), rendered by :func:`render_polygon`: dark object
    (gray 40) on a light background (gray 210), area-coverage anti-aliasing, mild
    Gaussian blur (σ = 0.8 px) and noise (std 2 gray levels, ``seed``).

    Returns:
      (camera.height, camera.width) uint8 — 512 × 640 by default. Deterministic
      for a given ``seed``.
    """
    if camera is None:
        from . import camera as _camera

        camera = _camera.default_camera()
    poly_px = _project_np(camera, default_object(n))
    return render_polygon(
        poly_px, int(camera.width), int(camera.height), blur_sigma=blur_sigma, noise_std=noise_std, seed=seed
    )


# --------------------------------------------------------------------------- image input


def _load_gray(image) -> np.ndarray:
    """Validate and convert the input to an H×W uint8 grayscale array."""
    if image is None:
        raise ValueError("image is None: pass an H×W / H×W×3 uint8 array or an image file path.")
    if isinstance(image, (str, os.PathLike)):
        path = os.fspath(image)
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE) if os.path.isfile(path) else None
        if img is None:
            raise ValueError(f"cannot read image file {path!r} (missing, or not an image OpenCV can decode).")
        return img
    arr = np.asarray(image)
    if arr.size == 0:
        raise ValueError(f"image is empty (shape {arr.shape}).")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
        raise ValueError(
            f"image must be H×W (grayscale) or H×W×3 (BGR); got shape {arr.shape}"
            + (" (4 channels: drop the alpha channel first)." if arr.ndim == 3 and arr.shape[2] == 4 else ".")
        )
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8) * 255
    elif np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError("float image holds NaN or inf.")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"float images must lie in [0, 1]; got values in [{lo:.4g}, {hi:.4g}].")
        arr = np.round(arr.astype(np.float64) * 255.0).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise ValueError(
            f"image dtype {arr.dtype} is not supported: use uint8 (0..255), bool, or float in [0, 1]."
        )
    if arr.ndim == 3:
        arr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(arr)


def _check_int(name: str, val, lo: int) -> int:
    if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
        raise ValueError(f"{name} must be an integer >= {lo}; got {val!r}.")
    return int(val)


def _check_nonneg(name: str, val, strict: bool = False) -> float:
    try:
        x = float(val)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number; got {val!r}.") from None
    if isinstance(val, bool) or not np.isfinite(x) or x < 0 or (strict and x == 0):
        raise ValueError(f"{name} must be finite and {'>' if strict else '>='} 0 px; got {val!r}.")
    return x


# --------------------------------------------------------------------------- extraction


def _sample_profiles(
    gray: np.ndarray, pts: np.ndarray, normals: np.ndarray, offsets: np.ndarray, order: int = 1
) -> np.ndarray:
    """Gray levels at ``pts + d * normals`` for every offset d: (N, len(offsets)).

    ``order=1``: bilinear interpolation; ``order=0``: nearest pixel.
    """
    q = pts[:, None, :] + offsets[None, :, None] * normals[:, None, :]
    coords = np.stack([q[..., 1].ravel(), q[..., 0].ravel()])  # (row, col)
    vals = ndimage.map_coordinates(gray, coords, order=order, mode="nearest")
    return vals.reshape(q.shape[:2])


def _refine_subpixel(
    gray: np.ndarray,
    pts: np.ndarray,
    dark_object: bool,
    contrast: float,
    mask: np.ndarray | None = None,
    mid_level: float | None = None,
) -> np.ndarray:
    """Move each point along its outward normal to the local mid-level gray crossing.

    The mid-level is the mean of the object and background gray levels read at
    the two ends of a ±``_PROFILE_HALF`` px normal profile. Two passes: the
    second profile is centred on the first crossing, so that both ends sit on
    the plateaus even when the start point is ~1 px off a blurred edge (a window
    centred off the edge reads a biased mid-level). Points whose local contrast
    is under 30 % of the global class contrast, or whose crossing lies farther
    than ``_MAX_SHIFT`` px, stay where they are.

    Thin parts (with ``mask`` and ``mid_level``): where the clean mask says the
    object (or the background gap) is narrower than the profile along the
    normal — background 2–``_PROFILE_HALF`` + 1 px inside, or object as far
    outside: a leg, an ear, a handle, a slot a few px wide — one profile end
    lies beyond (or on the blur of) the far edge and reads the wrong class.
    There the crossing is taken at the global ``mid_level`` instead, and
    accepted if the profile reaches ``_THIN_MARGIN`` × ``contrast`` past it on
    both sides (a blurred 3 px part does not reach its class level). Elsewhere
    nothing changes.
    """
    n = len(pts)
    tang = np.roll(pts, -1, axis=0) - np.roll(pts, 1, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    normals = np.stack([tang[:, 1], -tang[:, 0]], axis=-1)  # outward for positive (u, v) area
    offsets = np.arange(-_PROFILE_HALF, _PROFILE_HALF + 1e-9, _PROFILE_STEP)
    ends = 0.75  # px of profile averaged at each end
    sign = 1.0 if dark_object else -1.0  # outside is brighter for a dark object
    thin_check = mask is not None and mid_level is not None
    if thin_check:
        probe = np.concatenate([-_THIN_PROBE[::-1], _THIN_PROBE])
        mask_f = mask.astype(np.float64)
    shift = np.zeros(n)
    ok = np.ones(n, dtype=bool)
    for _ in range(2):
        centre = pts + shift[:, None] * normals
        prof = _sample_profiles(gray, centre, normals, offsets)
        inner = prof[:, offsets <= -_PROFILE_HALF + ends].mean(axis=1)
        outer = prof[:, offsets >= _PROFILE_HALF - ends].mean(axis=1)
        good = sign * (outer - inner) > 0.3 * contrast
        mid = 0.5 * (inner + outer)
        if thin_check:
            side = _sample_profiles(mask_f, centre, normals, probe, order=0)
            thin = np.any(side[:, probe < 0] < 0.5, axis=1) | np.any(side[:, probe > 0] > 0.5, axis=1)
            q = sign * (prof - mid_level)  # > 0 on the background side
            thin_good = (q[:, offsets > 0].max(axis=1) > _THIN_MARGIN * contrast) & (
                (-q[:, offsets < 0]).max(axis=1) > _THIN_MARGIN * contrast
            )
            good = np.where(thin, thin_good, good)
            mid = np.where(thin, mid_level, mid)
        ok &= good
        g = prof - mid[:, None]
        # Crossings between consecutive samples; keep the one nearest the window centre.
        s0, s1 = g[:, :-1], g[:, 1:]
        cross = (np.sign(s0) != np.sign(s1)) & ((s0 != 0) | (s1 != 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(cross, s0 / (s0 - s1), np.nan)
        d = offsets[:-1] + frac * _PROFILE_STEP
        dist = np.where(cross, np.abs(d), np.inf)
        best = np.argmin(dist, axis=1)
        found = np.isfinite(dist[np.arange(n), best])
        ok &= found
        shift = shift + np.where(found, d[np.arange(n), best], 0.0)
    ok &= np.abs(shift) <= _MAX_SHIFT
    shift = np.where(ok, shift, 0.0)
    return pts + shift[:, None] * normals


def _start_index_pixels(chain: np.ndarray) -> int:
    """Index of the chain pixel on row round(v_c) with the largest u (first occurrence)."""
    vc = _centroid(chain)[1]
    dv = np.abs(chain[:, 1] - np.floor(vc + 0.5))
    rows = np.flatnonzero(dv == dv.min())
    return int(rows[np.argmax(chain[rows, 0])])


def _start_arclength(pts: np.ndarray) -> float:
    """Arc length (from pts[0]) of the rightmost crossing of the closed curve with v = v_c."""
    vc = _centroid(pts)[1]
    s, _ = _closed_arclength(pts)
    a, b = pts, np.roll(pts, -1, axis=0)
    da, db = a[:, 1] - vc, b[:, 1] - vc
    hit = (da <= 0) & (db > 0) | (da >= 0) & (db < 0)
    if not hit.any():  # cannot happen for a closed curve around its centroid row; be safe
        return float(s[int(np.argmin(np.abs(da)))])
    idx = np.flatnonzero(hit)
    t = da[idx] / (da[idx] - db[idx])
    u = a[idx, 0] + t * (b[idx, 0] - a[idx, 0])
    k = int(np.argmax(u))
    seg = np.linalg.norm(b[idx[k]] - a[idx[k]])
    return float(s[idx[k]] + t[k] * seg)


def from_image(
    image,
    *,
    mode: str = "smooth",
    threshold: str | int = "otsu",
    invert: bool | None = None,
    morph_kernel: int = 3,
    smoothing: float = 3.0,
    spacing_px: float = 1.2,
    n_points: int | None = None,
    subpixel: bool = True,
    min_points: int = 32,
    min_margin: int = 1,
) -> np.ndarray:
    """Exterior contour of the object in an image (SPEC §2.1, paper Fig. 5).

    Threshold (Otsu by default) → morphological opening then closing (elliptic
    ``morph_kernel`` × ``morph_kernel``; removes specks, hairs, pin-holes and
    scratches narrower than the kernel, and the tip of a pointed part where it
    is that narrow) →
    ``cv2.findContours(RETR_EXTERNAL, CHAIN_APPROX_NONE)`` → the largest exterior
    contour (by enclosed area; holes and smaller objects are ignored) → oriented
    with positive ``(u, v)`` shoelace area, started at "three o'clock" (module
    docstring) → ``mode``.

    Args:
      image: H×W uint8 grayscale, H×W×3 uint8 BGR (OpenCV order; converted
        with ``cv2.COLOR_BGR2GRAY``), H×W×1, bool (a mask), or float in [0, 1]
        (scaled by 255 and rounded); or a path (``str`` / ``os.PathLike``) read
        with ``cv2.imread(..., IMREAD_GRAYSCALE)``.
      mode: ``"smooth"`` (default: smoothed, sub-pixel, uniformly resampled) or
        ``"all_pixels"`` (the paper: every pixel of the OpenCV chain, integer
        coordinates, consecutive repeats removed).
      threshold: ``"otsu"`` or an integer gray level 0..255; pixels ``> threshold``
        form the bright class.
      invert: ``None`` (auto polarity, see module docstring), ``False`` (the object
        is the bright class, like ``THRESH_BINARY``) or ``True`` (the object is the
        dark class, ``THRESH_BINARY_INV``).
      morph_kernel: clean-up kernel size, px (0 or 1: none).
      smoothing: ``"smooth"`` mode: σ of the final (twiced) periodic Gaussian,
        px of arc length (0: none); with ``subpixel`` it spares sharp, small
        features (module docstring, step 3).
      spacing_px: ``"smooth"`` mode: arc-length spacing of the output, px (the
        exact spacing is ``length / round(length / spacing_px)``).
      n_points: ``"smooth"`` mode: exact number of output points instead of
        ``spacing_px``.
      subpixel: ``"smooth"`` mode: refine along normals with the gray levels.
      min_points: fewest chain pixels (and output points) accepted.
      min_margin: contour pixels closer than this to the image edge (``u <
        min_margin`` or ``u > W − 1 − min_margin``, same for v) mean the object
        touches the border (0: no check).

    Returns:
      (N, 2) float64 contour points (u, v), px; closed (the last point connects
      to the first, which is not repeated); positive ``(u, v)`` signed area.

    Raises:
      ValueError: bad input or options; blank image; no object after
        thresholding; object touching the border; contour too short.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}; got {mode!r}.")
    if invert is not None and not isinstance(invert, (bool, np.bool_)):
        raise ValueError(f"invert must be None, True or False; got {invert!r}.")
    morph_kernel = _check_int("morph_kernel", morph_kernel, 0)
    min_points = _check_int("min_points", min_points, 3)
    min_margin = _check_int("min_margin", min_margin, 0)
    smoothing = _check_nonneg("smoothing", smoothing)
    spacing_px = _check_nonneg("spacing_px", spacing_px, strict=True)
    if n_points is not None:
        n_points = _check_int("n_points", n_points, 3)
    if isinstance(threshold, str):
        if threshold != "otsu":
            raise ValueError(f"threshold must be 'otsu' or an integer 0..255; got {threshold!r}.")
    elif _check_int("threshold", threshold, 0) > 255:
        raise ValueError(f"threshold must be 'otsu' or an integer 0..255; got {threshold!r}.")

    gray = _load_gray(image)
    h, w = gray.shape
    gmin, gmax = int(gray.min()), int(gray.max())
    if gmin == gmax:
        raise ValueError(f"image is blank (all pixels {gmin}).")

    if threshold == "otsu":
        t, _ = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        t = int(t)
    else:
        t = int(threshold)
    bright = gray > t

    if invert is None:
        border = np.concatenate([bright[0], bright[-1], bright[1:-1, 0], bright[1:-1, -1]])
        frac = float(border.mean())
        if frac != 0.5:
            dark_object = frac > 0.5  # the background owns most of the border
        else:
            dark_object = bright.mean() > 0.5  # tie: the object is the minority class
    else:
        dark_object = bool(invert)
    raw = (~bright if dark_object else bright).astype(np.uint8)
    mask = raw
    if morph_kernel > 1:
        kern = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (morph_kernel, morph_kernel))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kern)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kern)
    polarity = "dark" if dark_object else "bright"
    if not mask.any():
        raise ValueError(
            f"no object found after thresholding (threshold {t}, {polarity} object, "
            f"gray levels {gmin}..{gmax}, morph_kernel {morph_kernel})."
        )

    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    best = max(contours, key=lambda c: (abs(cv2.contourArea(c)), len(c)))
    chain = best.reshape(-1, 2).astype(np.float64)

    if min_margin > 0:
        out = (
            (chain[:, 0] < min_margin)
            | (chain[:, 0] > w - 1 - min_margin)
            | (chain[:, 1] < min_margin)
            | (chain[:, 1] > h - 1 - min_margin)
        )
        if out.any():
            u, v = chain[np.flatnonzero(out)[0]]
            raise ValueError(
                f"object touches the image border: contour is cut (pixel ({u:.0f}, {v:.0f}) is within "
                f"min_margin={min_margin} px of the {w}×{h} image edge)."
            )

    chain = _dedupe_closed(chain)
    if len(chain) < min_points:
        raise ValueError(f"contour too short: {len(chain)} pixels < min_points={min_points}.")
    if signed_area(chain) < 0:
        chain = chain[::-1].copy()

    if mode == "all_pixels":
        return np.ascontiguousarray(np.roll(chain, -_start_index_pixels(chain), axis=0))

    # ---- mode "smooth"
    _, length = _closed_arclength(chain)
    n0 = max(int(math.ceil(length / _PRE_SPACING)), 8)
    pts = _resample_closed(chain, n0)
    if subpixel:
        pts = _gaussian_smooth_closed(pts, _PRE_SIGMA / (length / n0))
        g = gray.astype(np.float64)
        level_obj, level_bg = g[raw == 1].mean(), g[raw == 0].mean()
        # What the clean-up removed (a hair, a speck) or filled (a scratch) must
        # not pull the gray-level refinement either: paint it, and its 1 px
        # anti-aliased fringe, with the class level the clean mask says. Changes
        # of 1–2 pixels are threshold jitter along the edge: keep those gray levels.
        _, lab, stats, _ = cv2.connectedComponentsWithStats((mask != raw).astype(np.uint8), connectivity=4)
        big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= 3)
        big = big[big > 0]
        cleaned = np.isin(lab, big).astype(np.uint8) if len(big) else None
        if cleaned is not None:
            changed = cv2.dilate(cleaned, np.ones((3, 3), np.uint8)).astype(bool)
            g[changed] = np.where(mask[changed] == 1, level_obj, level_bg)
        # Thin parts: the mid-level between the class medians (robust to the
        # anti-aliased edge pixels that the class means include).
        mid_level = 0.5 * (float(np.median(gray[raw == 1])) + float(np.median(gray[raw == 0])))
        pts = _refine_subpixel(g, pts, dark_object, abs(level_bg - level_obj), mask, mid_level)
        _, length = _closed_arclength(pts)
        n0 = max(int(math.ceil(length / _PRE_SPACING)), 8)
        pts = _resample_closed(pts, n0)
        # Spare sharp, small features (tips of thin parts, corners, slot bottoms),
        # which the twiced Gaussian would cut. Not on the raw pixel chain
        # (subpixel=False): its staircase looks like such features. Nor where the
        # clean-up changed the mask (the dent at the mouth of a filled scratch is
        # no feature of the object): within 2 px of a change, smoothed in full.
        artefact = None
        if cleaned is not None:
            near = cv2.dilate(cleaned, np.ones((5, 5), np.uint8)).astype(bool)
            iu = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
            iv = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
            artefact = near[iv, iu]
        pts = _smooth_keeping_features(pts, smoothing / (length / n0), artefact)
    else:
        pts = _gaussian_smooth_closed(pts, smoothing / (length / n0), twice=True)
    _, length = _closed_arclength(pts)
    n_out = n_points if n_points is not None else max(int(round(length / spacing_px)), 3)
    if n_out < min_points:
        raise ValueError(
            f"contour too short: {n_out} output points (length {length:.1f} px, spacing "
            f"{length / n_out:.3g} px) < min_points={min_points}."
        )
    return np.ascontiguousarray(_resample_closed(pts, n_out, _start_arclength(pts)))


# --------------------------------------------------------------------------- workspace check


def check_in_workspace(
    points_px: np.ndarray,
    camera,
    robot=None,
    *,
    reach_min: float | None = None,
    reach_max: float | None = None,
    base_xy: Sequence[float] = (0.0, 0.0),
    margin_px: float = 0.0,
) -> np.ndarray:
    """Check that an image contour is in view and reachable by the arm; return it on the plane.

    Each pixel is back-projected onto the robot plane z = 0 (the ray of pixel
    ``(u, v)`` intersected with the plane); its distance from the arm base must
    lie in the reachable annulus ``[reach_min, reach_max]`` of a 2-link arm,
    ``[|l1 − l2|, l1 + l2]``.

    Args:
      points_px: (N, 2) pixels (u, v).
      camera: :class:`ibvs_jax.camera.CameraParams`.
      robot: optional :class:`ibvs_jax.robot.RobotParams` (anything with a
        ``(2,)`` field ``l``, m): sets the default annulus from its link lengths.
      reach_min, reach_max: the annulus around ``base_xy``, m; override
        ``robot``. Without either: 0.05 and 0.55 m (links 0.30 and 0.25 m).
      base_xy: arm base in the world, m.
      margin_px: required distance from the image edge, px.

    Returns:
      (N, 2) float64 world (x, y) on z = 0, m.

    Raises:
      ValueError: a point outside the field of view (or its ray misses the plane
        in front of the camera), or outside the reachable annulus; the message
        names the first offending point.
    """
    p = np.asarray(points_px, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise ValueError(f"points_px must be a non-empty (N, 2) array; got shape {p.shape}.")
    if not np.all(np.isfinite(p)):
        raise ValueError("points_px holds NaN or inf.")
    lo_default, hi_default = 0.05, 0.55
    if robot is not None:
        links = np.asarray(robot.l, dtype=np.float64)
        if links.shape != (2,) or not np.all(links > 0):
            raise ValueError(f"robot.l must be two positive link lengths in m; got {links!r}.")
        lo_default, hi_default = abs(links[0] - links[1]), links[0] + links[1]
    rmin = _check_nonneg("reach_min", lo_default if reach_min is None else reach_min)
    rmax = _check_nonneg("reach_max", hi_default if reach_max is None else reach_max, strict=True)
    if not rmin < rmax:
        raise ValueError(f"reach_min must be < reach_max; got {rmin!r} >= {rmax!r} m.")
    margin = _check_nonneg("margin_px", margin_px)
    base = np.asarray(base_xy, dtype=np.float64)
    if base.shape != (2,) or not np.all(np.isfinite(base)):
        raise ValueError(f"base_xy must be a finite (x, y) pair in m; got {base_xy!r}.")
    w, h = int(camera.width), int(camera.height)
    outside = (p[:, 0] < margin) | (p[:, 0] > w - 1 - margin) | (p[:, 1] < margin) | (p[:, 1] > h - 1 - margin)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise ValueError(
            f"contour leaves the field of view: point {i} at ({p[i, 0]:.1f}, {p[i, 1]:.1f}) px is outside "
            f"the {w}×{h} image (margin {margin:g} px)."
        )
    world, lam = _back_project_np(camera, p)
    behind = ~(lam > 0)
    if behind.any():
        i = int(np.flatnonzero(behind)[0])
        raise ValueError(
            f"contour leaves the robot plane: the ray of point {i} at ({p[i, 0]:.1f}, {p[i, 1]:.1f}) px "
            "does not hit z = 0 in front of the camera."
        )
    radius = np.linalg.norm(world - base, axis=1)
    bad = (radius < rmin) | (radius > rmax)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"contour leaves the robot's reachable workspace: point {i} at ({p[i, 0]:.1f}, {p[i, 1]:.1f}) px "
            f"is at world ({world[i, 0]:.4f}, {world[i, 1]:.4f}) m, {radius[i]:.4f} m from the base, "
            f"outside [{rmin:g}, {rmax:g}] m."
        )
    return world
