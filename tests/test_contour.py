"""Tests of ibvs_jax.contour: the built-in object, its rendering, contour extraction.

References are independent of the code under test: outlines known in closed form
(ellipse, arc-and-line rounded rectangle), brute-force point-to-polyline
distances, shoelace areas/centroids written out here, Menger curvature,
``camera.project`` / ``camera.back_project``, and for silhouettes with thin parts
(rendered here) the binarised / gray image's own iso-outline by a numpy
marching squares.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from ibvs_jax import camera, contour

CAM = camera.default_camera()
W, H = 640, 512


# --------------------------------------------------------------------------- references


def _rot(p, deg, centre):
    a = math.radians(deg)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return p @ R.T + np.asarray(centre)


def ellipse_px(a=150.0, b=90.0, deg=30.0, centre=(321.3, 250.7), n=3000):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return _rot(np.stack([a * np.cos(t), b * np.sin(t)], -1), deg, centre)


def rrect_px(a=150.0, b=90.0, r=12.0, deg=17.0, centre=(318.6, 255.2), scale=1.0, n=3000):
    """Rounded rectangle (2a × 2b, corner radius r): 4 quarter circles joined by
    4 lines, sampled uniformly in arc length, counter-clockwise."""
    a, b, r = a * scale, b * scale, r * scale
    centres = np.array([(a - r, -b + r), (a - r, b - r), (-a + r, b - r), (-a + r, -b + r)])
    start = np.array([-0.5, 0.0, 0.5, 1.0]) * np.pi  # each arc sweeps +pi/2
    pieces = []  # (length, function of local arc length t -> point)
    for k in range(4):
        c, th = centres[k], start[k]
        arc = lambda t, c=c, th=th: c + r * np.stack([np.cos(th + t / r), np.sin(th + t / r)], -1)  # noqa: E731
        pieces.append((0.5 * np.pi * r, arc))
        p0 = c + r * np.array([np.cos(th + 0.5 * np.pi), np.sin(th + 0.5 * np.pi)])
        nxt = (k + 1) % 4
        p1 = centres[nxt] + r * np.array([np.cos(start[nxt]), np.sin(start[nxt])])
        L = np.linalg.norm(p1 - p0)
        pieces.append((L, lambda t, p0=p0, p1=p1, L=L: p0 + (p1 - p0) * (t / L)[:, None]))
    cum = np.concatenate([[0.0], np.cumsum([p[0] for p in pieces])])
    s = np.arange(n) * cum[-1] / n
    idx = np.searchsorted(cum, s, side="right") - 1
    out = np.empty((n, 2))
    for k, (_, fn) in enumerate(pieces):
        sel = idx == k
        out[sel] = fn(s[sel] - cum[k])
    return _rot(out, deg, centre)


def object_px(cam=CAM, n=3000):
    return np.asarray(camera.project(cam, contour.default_object(n)))


def shoelace(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


def area_centroid(p):
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    a = 0.5 * cr.sum()
    return np.array([((x + xn) * cr).sum(), ((y + yn) * cr).sum()]) / (6 * a)


def dist_to_polyline(P, Q):
    """Brute force: distance from each point of P to the closed polyline Q."""
    A, B = Q, np.roll(Q, -1, axis=0)
    AB = B - A
    L2 = np.maximum((AB**2).sum(1), 1e-300)
    out = np.empty(len(P))
    for i in range(0, len(P), 256):
        px, py = P[i : i + 256, :1], P[i : i + 256, 1:]
        dx, dy = px - A[:, 0], py - A[:, 1]
        t = np.clip((dx * AB[:, 0] + dy * AB[:, 1]) / L2, 0.0, 1.0)
        out[i : i + 256] = np.sqrt(((dx - t * AB[:, 0]) ** 2 + (dy - t * AB[:, 1]) ** 2).min(axis=1))
    return out


def densify(P, k=2):
    B = np.roll(P, -1, axis=0)
    t = np.arange(k) / k
    return (P[:, None, :] + t[None, :, None] * (B - P)[:, None, :]).reshape(-1, 2)


def hausdorff(curve, truth):
    """Symmetric Hausdorff distance between two closed polylines (dense truth)."""
    return max(dist_to_polyline(densify(curve), truth).max(), dist_to_polyline(truth, curve).max())


def menger(p):
    a, b, c = np.roll(p, 1, 0), p, np.roll(p, -1, 0)
    ab, bc, ca = b - a, c - b, a - c
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    return 2 * cross / (np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1) * np.linalg.norm(ca, axis=1))


def render(truth, blur=0.8, noise=2.0, seed=3):
    return contour.render_polygon(truth, W, H, blur_sigma=blur, noise_std=noise, seed=seed)


# --------------------------------------------------------------------------- references self-check


def test_reference_outlines_are_what_they_claim():
    e = ellipse_px(n=4000)
    assert shoelace(e) == pytest.approx(np.pi * 150 * 90, rel=1e-5)
    r = rrect_px(n=4000)
    assert abs(shoelace(r)) == pytest.approx(300 * 180 - (4 - np.pi) * 144, rel=1e-5)
    seg = np.linalg.norm(np.diff(np.vstack([r, r[:1]]), axis=0), axis=1)
    assert seg.max() / seg.min() < 1.001  # uniform arc length, continuous outline


# --------------------------------------------------------------------------- default object


def test_default_object_geometry():
    w = contour.default_object(4096)
    assert w.shape == (4096, 2) and w.dtype == np.float64
    assert shoelace(w) > 0  # counter-clockwise seen from above (documented)
    seg = np.linalg.norm(np.diff(np.vstack([w, w[:1]]), axis=0), axis=1)
    assert seg.max() / seg.min() < 1.001  # uniform in arc length
    # non-convex: the hull is noticeably larger than the shape
    hull = cv2.convexHull(w.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    assert abs(shoelace(hull)) / shoelace(w) > 1.05
    # reachable annulus of the arm (l = 0.30, 0.25): keep well inside 0.05..0.55 m
    rad = np.linalg.norm(w, axis=1)
    assert rad.min() > 0.15 and rad.max() < 0.50
    assert np.linalg.norm(w.mean(axis=0) - np.array([0.35, 0.0])) < 0.02


def test_default_object_image_size_and_view():
    f = object_px()
    per = np.linalg.norm(np.diff(np.vstack([f, f[:1]]), axis=0), axis=1).sum()
    assert per == pytest.approx(1040.0, rel=0.01)  # paper: 17.36 s × 60 px/s
    margin = min(f[:, 0].min(), W - 1 - f[:, 0].max(), f[:, 1].min(), H - 1 - f[:, 1].max())
    assert margin > 100.0
    # the numpy float64 projection used for rendering is camera.project
    np.testing.assert_allclose(contour._project_np(CAM, contour.default_object(512)), object_px(n=512), atol=1e-9)


def test_default_object_curvature_sharp_and_gentle():
    w = contour.default_object(20000)
    k = menger(w)  # m⁻¹, independent of the arc construction
    ds = np.linalg.norm(np.roll(w, -1, 0) - w, axis=1)
    kmax = np.abs(k).max()
    assert 100.0 < kmax < 200.0  # sharp corners: radius 5..10 mm
    gentle = ds[np.abs(k) <= kmax / 10].sum() / ds.sum()
    assert gentle > 0.5  # and long gentle parts: a curvature range beyond ×10
    assert k.min() < -20.0  # a concave bay (radius < 50 mm)
    # Menger curvature agrees with the analytic 1/r of the arcs away from the joints
    _, ka = contour.arc_outline(contour.DEFAULT_OBJECT_CIRCLES, 20000)
    same = (ka == np.roll(ka, 1)) & (ka == np.roll(ka, -1))
    np.testing.assert_allclose(k[same], ka[same], atol=1e-3 * kmax)
    assert set(np.round(1.0 / ka[ka != 0], 4)) == {round(c[2], 4) for c in contour.DEFAULT_OBJECT_CIRCLES}


def test_arc_outline_rejects_bad_circles():
    with pytest.raises(ValueError, match="no common tangent"):
        contour.arc_outline([(0, 0, 1.0), (0.5, 0, 0.1), (0, 1, 0.1)])
    with pytest.raises(ValueError, match="turns by"):  # clockwise order
        contour.arc_outline([(0, 0, 0.1), (0, 1, 0.1), (1, 1, 0.1), (1, 0, 0.1)])
    with pytest.raises(ValueError, match="non-zero"):
        contour.arc_outline([(0, 0, 0.0), (1, 0, 0.1), (0, 1, 0.1)])


# --------------------------------------------------------------------------- rendering


def test_default_image_format_and_determinism():
    img = contour.default_image()
    assert img.shape == (512, 640) and img.dtype == np.uint8
    assert np.array_equal(img, contour.default_image())
    assert np.array_equal(img, contour.default_image(CAM, seed=0))
    assert not np.array_equal(img, contour.default_image(seed=1))
    # dark object (≈40) on a light background (≈210)
    assert abs(np.median(img[:20]) - 210) <= 2 and abs(int(img[250, 320]) - 40) <= 8


def test_rendering_is_area_coverage_antialiased():
    f = object_px()
    img = contour.default_image(blur_sigma=0.0, noise_std=0.0).astype(np.float64)
    cov = (contour.DEFAULT_BACKGROUND_GRAY - img) / (contour.DEFAULT_BACKGROUND_GRAY - contour.DEFAULT_OBJECT_GRAY)
    # intermediate gray levels exactly along the edge (one or two per unit length)
    vv, uu = np.nonzero((img > 45) & (img < 205))
    per = np.linalg.norm(np.diff(np.vstack([f, f[:1]]), axis=0), axis=1).sum()
    assert 0.7 * per < len(uu) < 1.6 * per
    assert dist_to_polyline(np.stack([uu, vv], -1).astype(float), f).max() < 0.75  # pixel half-diagonal
    # coverage integrates to the polygon area; its centroid is the area centroid
    # (checks the pixel-centre convention: a half-pixel shift would fail)
    assert cov.sum() == pytest.approx(abs(shoelace(f)), rel=5e-4)
    vg, ug = np.mgrid[:H, :W]
    cen = np.array([(cov * ug).sum(), (cov * vg).sum()]) / cov.sum()
    np.testing.assert_allclose(cen, area_centroid(f), atol=0.02)
    # blur and noise keep the anti-aliasing and the mean level
    soft = contour.default_image().astype(np.float64)
    assert ((soft > 60) & (soft < 190)).sum() > len(uu)
    assert soft.sum() == pytest.approx(img.sum(), rel=2e-4)


# --------------------------------------------------------------------------- extraction accuracy

SHAPES = {
    "ellipse": lambda: ellipse_px(),
    "ellipse_small_rot": lambda: ellipse_px(a=70.0, b=45.0, deg=-62.0, centre=(200.4, 300.9)),
    "rrect": lambda: rrect_px(),
    "rrect_scaled": lambda: rrect_px(scale=0.6, deg=-38.0, centre=(400.2, 230.7)),
    "object": lambda: object_px(),
    "object_far_untilted": lambda: object_px(camera.default_camera(tilt_deg=0.0, distance=1.3)),
}


@pytest.mark.parametrize("shape", sorted(SHAPES))
@pytest.mark.parametrize("blur,noise", [(0.0, 0.0), (0.8, 2.0), (1.5, 4.0)])
def test_smooth_contour_within_a_fraction_of_a_pixel(shape, blur, noise):
    truth = SHAPES[shape]()
    c = contour.from_image(render(truth, blur, noise))
    assert c.dtype == np.float64 and c.ndim == 2 and c.shape[1] == 2
    # measured max: 0.22 px (7 px corner radius, mild noise), 0.43 px (blur 1.5, noise 4)
    assert hausdorff(c, truth) < (0.25 if noise <= 2 else 0.5)


@pytest.mark.parametrize("shape", sorted(SHAPES))
@pytest.mark.parametrize("blur,noise", [(0.0, 0.0), (0.8, 2.0)])
def test_all_pixels_contour_is_the_boundary_pixel_chain(shape, blur, noise):
    truth = SHAPES[shape]()
    img = render(truth, blur, noise)
    c = contour.from_image(img, mode="all_pixels")
    assert np.array_equal(c, np.round(c))  # integer pixel centres
    step = np.abs(np.diff(np.vstack([c, c[:1]]), axis=0)).max(axis=1)
    assert np.all(step == 1)  # 8-connected closed chain, no repeats
    # OpenCV's chain is made of the object's boundary pixel centres: at a 50 %
    # threshold they lie 0..1 px inside the edge (+ noise), so Hausdorff ≈ 1 px.
    inside = np.array([cv2.pointPolygonTest(truth.astype(np.float32), (float(u), float(v)), True) for u, v in c])
    assert inside.min() > -0.15 and inside.max() < 1.0 + 0.1 * (noise > 0)
    assert hausdorff(c, truth) < 1.0 + 0.1 * (noise > 0)


def test_default_image_numbers():
    """The built-in pipeline end to end: default_image → from_image."""
    truth = object_px()
    img = contour.default_image()
    c = contour.from_image(img)
    assert hausdorff(c, truth) < 0.2
    per = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
    assert per.sum() == pytest.approx(1040.0, rel=0.005)
    assert len(c) == round(per.sum() / 1.2)  # ≈ the paper's 868 command points per lap
    assert per.std() / per.mean() < 0.01  # uniform arc-length spacing
    c868 = contour.from_image(img, n_points=868)
    assert len(c868) == 868
    assert hausdorff(contour.from_image(img, mode="all_pixels"), truth) < 1.1


def test_smooth_mode_removes_staircase_curvature_spikes():
    """Why "smooth" is the default: the curvature of a C2 spline through the
    points, against the ellipse's exact curvature ab / (a² sin²t + b² cos²t)^1.5
    (0.0040 … 0.0185 px⁻¹). Through the pixel chain it has spikes of ±2 px⁻¹."""
    a, b, deg, centre = 150.0, 90.0, 30.0, (321.3, 250.7)
    img = render(ellipse_px(a, b, deg, centre))

    def curvature_error(pts):
        Pc = np.vstack([pts, pts[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Pc, axis=0), axis=1))])
        cs = CubicSpline(s, Pc, bc_type="periodic")
        ss = np.linspace(0.0, s[-1], 4 * len(pts), endpoint=False)
        d1, d2 = cs(ss, 1), cs(ss, 2)
        k = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
        q = _rot(cs(ss) - np.asarray(centre), -deg, (0.0, 0.0))
        t = np.arctan2(q[:, 1] / b, q[:, 0] / a)  # ellipse parameter of the point
        k_true = a * b / ((a * np.sin(t)) ** 2 + (b * np.cos(t)) ** 2) ** 1.5
        return np.sqrt(np.mean((k - k_true) ** 2)), np.abs(k - k_true).max()

    rms, worst = curvature_error(contour.from_image(img))
    assert rms < 0.004 and worst < 0.015  # measured 0.0018, 0.0078
    rms, worst = curvature_error(contour.from_image(img, mode="all_pixels"))
    assert rms > 0.2 and worst > 1.0  # measured 0.76, 2.2


def test_subpixel_refinement_removes_the_inward_bias():
    truth = ellipse_px()
    img = render(truth)
    raw = contour.from_image(img, subpixel=False)
    inside = [cv2.pointPolygonTest(truth.astype(np.float32), (float(u), float(v)), True) for u, v in raw]
    assert 0.25 < np.mean(inside) < 0.6  # boundary-pixel centres sit inside the edge
    fine = contour.from_image(img)
    inside = [cv2.pointPolygonTest(truth.astype(np.float32), (float(u), float(v)), True) for u, v in fine]
    assert abs(np.mean(inside)) < 0.05


# --------------------------------------------------------------------------- detailed silhouettes (thin parts)
#
# Photographed silhouettes have parts only a few px wide: legs, ears, handles,
# and narrow slots between them. The references here are the binarised image's
# own outline, written independently of contour.py: Otsu threshold (cv2), the
# object is the class that does not own the border, and the iso-line at level
# 0.5 of that binary mask by marching squares (8-connected object, numpy), and
# the same marching squares on the gray image itself, crossings interpolated
# linearly at the threshold level (the sub-pixel iso-contour). The binary one
# is the Hausdorff reference; its length is ~5 % long on any slanted edge (the
# chamfered staircase: +5.4 % on the ellipse test image, see the self-check), so
# the perimeter is compared with the gray one.

SS = 8  # supersampling of the silhouette renderer


def _fine(p):
    """(…, 2) px → cv2.fillPoly points on the SS× canvas, 4 fractional bits (pixel centres at integers)."""
    return np.round(((np.asarray(p, float) + 0.5) * SS - 0.5) * 16).astype(np.int32).reshape(-1, 1, 2)


def _bar(p0, p1, width, round_end=False):
    """Polygon of a straight strip of ``width`` px from p0 to p1 (a half-disc cap at p1 if ``round_end``)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-d[1], d[0]]) * width / 2
    if not round_end:
        return np.array([p0 + n, p1 + n, p1 - n, p0 - n])
    a = np.linspace(0.0, np.pi, 25)
    cap = p1 + np.cos(a)[:, None] * n + np.sin(a)[:, None] * (d * width / 2)
    return np.vstack([p0 + n, cap, p0 - n])


def _ellipse(c, a, b, n=400):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([c[0] + a * np.cos(t), c[1] + b * np.sin(t)], -1)


def _curve_strip(points, width):
    """A bent strip: consecutive short bars along a polyline (overlapping)."""
    return [_bar(points[i], points[i + 1] + 0.3 * (points[i + 1] - points[i]), width) for i in range(len(points) - 1)]


def beetle_parts():
    """Body with six legs 3..8 px wide, antennae 3 px, a 5 px handle ring and a 3.5 px curled tail."""
    parts = [_ellipse((0, 0), 80, 42)]
    legs = [(-50, 3.0, -0.5, 34), (-5, 4.0, 0.1, 36), (40, 5.0, 0.6, 32), (-45, 6.0, -0.4, 30), (0, 7.0, 0.0, 33),
            (45, 8.0, 0.5, 30)]
    for k, (x0, w, tilt, ln) in enumerate(legs):
        side = -1.0 if k < 3 else 1.0  # three up, three down
        y0 = side * 42 * math.sqrt(max(1 - (x0 / 80) ** 2, 0.0)) * 0.8
        p1 = (x0 + ln * math.sin(tilt), y0 + side * ln * math.cos(tilt))
        parts.append(_bar((x0, y0), p1, w, round_end=k % 2 == 1))
    parts.append(_bar((-70, -15), (-112, -52), 3.0, round_end=True))  # antennae
    parts.append(_bar((-72, 12), (-115, 40), 3.0))
    a = np.linspace(0.0, 1.7, 40)
    parts += _curve_strip(np.stack([76 + 35 * np.sin(a), 20 + 35 * (1 - np.cos(a))], -1), 3.5)  # tail
    rings = [(_ellipse((84, -28), 26, 20), _ellipse((84, -28), 21, 15))]  # handle, 5 px thick
    return parts, rings


def comb_parts():
    """A comb: a back with seven teeth 3..8 px wide and 4..7 px slots between them, and a 4 px hook."""
    parts = [np.array([(-75.0, -30.0), (75.0, -30.0), (75.0, 0.0), (-75.0, 0.0)])]
    x = -70.0
    for w, gap, ln in ((3, 5, 45), (4, 4, 50), (5, 6, 40), (6, 7, 48), (7, 4, 42), (8, 5, 46), (3.5, 0, 38)):
        parts.append(_bar((x + w / 2, -1.0), (x + w / 2, ln), w, round_end=w > 4))
        x += w + gap
    parts.append(_bar((60, -29), (60, -55), 4.0))
    parts.append(_bar((58, -53), (35, -53), 4.0, round_end=True))
    return parts, []


def cat_parts():
    """Body, head, two blunt 4 px-tipped ears, four legs 5..8 px, a 3 px tail."""
    parts = [_ellipse((0, 0), 60, 30), _ellipse((-62, -28), 22, 20)]
    parts.append(np.array([(-80, -40), (-76, -66), (-72, -65), (-66, -44)]))  # ears, 4 px wide tips
    parts.append(np.array([(-58, -46), (-50, -68), (-46, -66), (-46, -42)]))
    for x0, w in ((-40, 6.0), (-20, 5.0), (25, 8.0), (45, 7.0)):
        parts.append(_bar((x0, 15), (x0 + 3, 62), w, round_end=w < 7))
    a = np.linspace(0.0, 2.2, 50)
    parts += _curve_strip(np.stack([58 + 30 * np.sin(a), -5 - 30 * (1 - np.cos(a))], -1), 3.0)
    return parts, []


SILHOUETTES = {
    # name: (parts, image H × W, centre, angle deg, object gray, background gray)
    "beetle_dark_on_light": (beetle_parts, (333, 517), (250.3, 160.6), 0.0, 45, 205),
    "beetle_light_on_dark": (beetle_parts, (333, 517), (262.8, 170.2), 27.0, 215, 30),
    "comb_dark_on_light": (comb_parts, (301, 457), (230.6, 140.3), -12.0, 35, 190),
    "cat_light_on_dark": (cat_parts, (517, 333), (171.4, 262.7), 63.0, 200, 50),
}


def render_silhouette(name, blur, noise, seed=5):
    """Anti-aliased (area coverage, SS² samples per pixel) silhouette, a slight illumination
    gradient, Gaussian blur and noise: a photographed part, rendered independently of contour.py."""
    make, (h, w), centre, deg, obj, bg = SILHOUETTES[name]
    parts, rings = make()
    a = math.radians(deg)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    place = lambda p: np.asarray(p, float) @ R.T + centre  # noqa: E731
    fine = np.zeros((h * SS, w * SS), np.uint8)
    for p in parts:
        cv2.fillPoly(fine, [_fine(place(p))], 255, cv2.LINE_8, 4)
    for outer, inner in rings:
        ring = np.zeros_like(fine)
        cv2.fillPoly(ring, [_fine(place(outer))], 255, cv2.LINE_8, 4)
        cv2.fillPoly(ring, [_fine(place(inner))], 0, cv2.LINE_8, 4)
        fine = np.maximum(fine, ring)
    cov = cv2.resize(fine.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA).astype(np.float64) / 255.0
    u = np.arange(w)[None, :] / w - 0.5
    img = bg + 6.0 * u + (obj - bg) * cov
    img = cv2.GaussianBlur(img, (0, 0), blur, borderType=cv2.BORDER_REPLICATE)
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _march(inside):
    """Marching squares on a boolean image: closed loops (u, v) of pixel-edge midpoints, each with
    the 'inside' on its left in (u, v) (positive shoelace area for an outer loop), and for every
    vertex the two pixels whose edge it halves. 8-connected inside (saddles keep the diagonal)."""
    m = np.pad(np.asarray(inside, bool), 1).astype(np.uint8)
    code = 8 * m[:-1, :-1] + 4 * m[:-1, 1:] + 2 * m[1:, 1:] + m[1:, :-1]  # tl tr br bl, cell (r, c)
    # cell edges: 0 top, 1 right, 2 bottom, 3 left; each case's segments as (from, to)
    segs = {1: [(3, 2)], 2: [(2, 1)], 3: [(3, 1)], 4: [(1, 0)], 5: [(3, 0), (1, 2)], 6: [(2, 0)], 7: [(3, 0)],
            8: [(0, 3)], 9: [(0, 2)], 10: [(0, 1), (2, 3)], 11: [(0, 1)], 12: [(1, 3)], 13: [(1, 2)], 14: [(2, 3)]}
    edge = {0: lambda r, c: ("h", r, c), 1: lambda r, c: ("v", r, c + 1), 2: lambda r, c: ("h", r + 1, c),
            3: lambda r, c: ("v", r, c)}
    nxt = {}
    for r, c in zip(*np.nonzero((code > 0) & (code < 15))):
        for e0, e1 in segs[int(code[r, c])]:
            nxt[edge[e0](r, c)] = edge[e1](r, c)
    loops, seen = [], set()
    for k0 in nxt:
        if k0 in seen:
            continue
        loop, k = [], k0
        while k not in seen:
            seen.add(k)
            loop.append(k)
            k = nxt[k]
        # padded (r, c) is pixel (u, v) = (c - 1, r - 1); edge 'h' (r, c) joins pixels (c-1, r-1), (c, r-1)
        a = np.array([(c - 1, r - 1) for _, r, c in loop])
        b = np.array([(c, r - 1) if t == "h" else (c - 1, r) for t, r, c in loop])
        loops.append((0.5 * (a + b), a, b))
    return loops


def _otsu_object(img):
    t, _ = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    bright = img > t
    border = np.concatenate([bright[0], bright[-1], bright[:, 0], bright[:, -1]])
    dark = border.mean() > 0.5
    return t, dark, (~bright if dark else bright)


def binary_iso_outline(img):
    """Outer iso-line at 0.5 of the Otsu-binarised object mask (the largest loop)."""
    _, _, obj = _otsu_object(img)
    return max((p for p, _, _ in _march(obj)), key=shoelace)


def gray_iso_outline(img):
    """Outer iso-line of the gray image at the Otsu level, crossings interpolated along pixel edges."""
    t, _, obj = _otsu_object(img)
    level = t + 0.5  # obj = pixels on the object side of t + 0.5 (integer gray levels)
    g = img.astype(np.float64)
    _, a, b = max(_march(obj), key=lambda lp: shoelace(lp[0]))
    ga, gb = g[a[:, 1], a[:, 0]], g[b[:, 1], b[:, 0]]
    f = (level - ga) / (gb - ga)
    return a + f[:, None] * (b - a)


def perimeter(p):
    return np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum()


def self_intersections(q):
    """Number of crossings between non-adjacent segments of the closed polyline ``q`` (M, 2):
    a strict segment-segment test on the candidate pairs that share a grid cell."""
    a, b = q, np.roll(q, -1, axis=0)
    m = len(q)
    cell = max(1.0, 2.0 * np.linalg.norm(b - a, axis=1).max())
    lo = np.floor(np.minimum(a, b) / cell).astype(int)
    hi = np.floor(np.maximum(a, b) / cell).astype(int)
    buckets = {}
    for i in range(m):
        for cx in range(lo[i, 0], hi[i, 0] + 1):
            for cy in range(lo[i, 1], hi[i, 1] + 1):
                buckets.setdefault((cx, cy), []).append(i)
    pairs = {(i, j) for idx in buckets.values() for i in idx for j in idx if 1 < j - i < m - 1}
    if not pairs:
        return 0
    i, j = np.array(sorted(pairs)).T

    def side(p, q_, r):
        return np.sign((q_[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q_[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0]))

    hit = (side(a[i], b[i], a[j]) * side(a[i], b[i], b[j]) < 0) & (side(a[j], b[j], a[i]) * side(a[j], b[j], b[i]) < 0)
    return int(hit.sum())


def spline_speed_and_crossings(points, per_seg=8):
    """The closed PH spline through ``points`` on a dense sampling (``per_seg`` per segment), from
    its power-basis segment polynomials r_k(t) = Σ_j coef[k, j] t^j (numpy, no JAX compile):
    (min σ / mean σ of its speed σ = |r'|, self-intersections of the dense polyline)."""
    from ibvs_jax import ph_spline

    coef = np.asarray(ph_spline.fit_closed(points).coef, dtype=np.float64)  # (N, 6, 2)
    t = np.arange(per_seg) / per_seg
    powers = t[None, :] ** np.arange(6)[:, None]  # (6, S)
    q = np.einsum("kjd,js->ksd", coef, powers).reshape(-1, 2)
    dcoef = coef[:, 1:, :] * np.arange(1, 6)[None, :, None]
    dq = np.einsum("kjd,js->ksd", dcoef, powers[:5]).reshape(-1, 2)
    sigma = np.linalg.norm(dq, axis=1)
    return float(sigma.min() / sigma.mean()), self_intersections(q)


def test_iso_outline_references_self_check():
    """The references against a known outline (the ellipse, 0.8 px blur, mild noise)."""
    truth = ellipse_px()
    img = render(truth)
    ref = binary_iso_outline(img)
    assert shoelace(ref) > 0 and hausdorff(ref, truth) < 0.75  # pixel-edge midpoints: ≤ half a diagonal
    assert perimeter(ref) / perimeter(truth) - 1 == pytest.approx(0.054, abs=0.01)  # staircase chamfers
    gref = gray_iso_outline(img)
    assert hausdorff(gref, truth) < 0.15 and perimeter(gref) == pytest.approx(perimeter(truth), rel=2e-3)
    # a ring: an outer loop (positive area) and a hole (negative); a 2 × 2 pixel square:
    # the octagon through its edge midpoints, 2 × 2 px² less four ⅛ px² corners
    vv, uu = np.mgrid[:40, :40]
    rr = np.hypot(uu - 19.6, vv - 20.2)
    areas = sorted(shoelace(p) for p, _, _ in _march((rr < 15) & (rr > 8)))
    assert len(areas) == 2 and areas[0] < 0 < areas[1] and areas[1] == pytest.approx(np.pi * 15**2, rel=0.02)
    sq = np.zeros((6, 6), bool)
    sq[2:4, 2:4] = True
    assert [shoelace(p) for p, _, _ in _march(sq)] == [pytest.approx(3.5)]
    # the crossing counter: a figure-eight crosses itself once, a circle never
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    assert self_intersections(np.stack([np.sin(2 * t + 0.01), np.sin(t + 0.005)], -1) * 50) == 1
    assert self_intersections(np.stack([np.cos(t), np.sin(t)], -1) * 50) == 0
    assert spline_speed_and_crossings(np.stack([np.cos(t[::4]), np.sin(t[::4])], -1) * 50 + 100) == (
        pytest.approx(1.0, abs=1e-3),
        0,
    )


@pytest.mark.parametrize("name", sorted(SILHOUETTES))
@pytest.mark.parametrize("blur,noise", [(0.7, 2.0), (1.2, 4.0)])
def test_smooth_contour_follows_thin_parts(name, blur, noise):
    """Legs, ears, antennae, a handle 3..8 px wide and slots 4..7 px wide survive the default
    contour: Hausdorff ≤ 1.5 px to the binarised image's iso-outline (≤ 1 px to the gray one),
    perimeter within 2 % of the gray iso-contour's, and the PH spline through it has no loops
    (no self-intersection) and no cusps (speed bounded away from 0)."""
    img = render_silhouette(name, blur, noise)
    c = contour.from_image(img)
    ref, gref = binary_iso_outline(img), gray_iso_outline(img)
    # measured 0.68–0.86 px and 0.33–0.48 px (before the fix: 1.03–1.39 and 0.73–1.29 px)
    assert hausdorff(c, ref) <= 1.5
    assert hausdorff(c, gref) <= 1.0
    # measured 0.35–0.63 % short (before: 2.2–2.7 % short: tips and slot bottoms cut off)
    assert perimeter(c) == pytest.approx(perimeter(gref), rel=0.02)
    min_speed, crossings = spline_speed_and_crossings(c)
    assert crossings == 0 and min_speed > 0.5  # measured min σ / mean σ ≥ 0.93


# --------------------------------------------------------------------------- orientation, start, determinism


@pytest.mark.parametrize("mode", ["smooth", "all_pixels"])
def test_orientation_and_start_point(mode):
    truth = rrect_px()
    outs = []
    for poly in (truth, truth[::-1], np.roll(truth, 1234, axis=0), np.roll(truth[::-1], 77, axis=0)):
        outs.append(contour.from_image(render(poly), mode=mode))
    for c in outs[1:]:
        assert np.array_equal(c, outs[0])  # drawing direction / first vertex do not matter
    c = outs[0]
    assert shoelace(c) > 0
    # positive (u, v) area: at the rightmost point the contour moves towards +v
    i = int(np.argmax(c[:, 0]))
    assert c[(i + 3) % len(c), 1] > c[i - 3, 1]
    vc = area_centroid(c)[1]
    if mode == "all_pixels":
        row = c[c[:, 1] == np.floor(vc + 0.5)]
        assert c[0, 1] == np.floor(vc + 0.5) and c[0, 0] == row[:, 0].max()
    else:
        assert abs(c[0, 1] - vc) < 0.05
        # rightmost crossing of v = v_c
        a, b = c, np.roll(c, -1, axis=0)
        hit = (a[:, 1] - vc) * (b[:, 1] - vc) <= 0
        t = (vc - a[hit, 1]) / np.where(b[hit, 1] != a[hit, 1], b[hit, 1] - a[hit, 1], 1.0)
        assert c[0, 0] == pytest.approx((a[hit, 0] + t * (b[hit, 0] - a[hit, 0])).max(), abs=0.05)


def test_same_image_same_contour_and_polarity():
    img = contour.default_image()
    a = contour.from_image(img)
    assert np.array_equal(a, contour.from_image(img.copy()))
    assert np.array_equal(a, contour.from_image(img, invert=True))
    # light object on a dark background: auto polarity, same outline
    b = contour.from_image(255 - img)
    assert len(b) == len(a) and np.abs(b - a).max() < 0.05
    # forcing the wrong polarity makes the background the "object"
    with pytest.raises(ValueError, match="touches the image border"):
        contour.from_image(img, invert=False)


def test_clean_up_and_largest_exterior_contour():
    truth = ellipse_px()
    img = render(truth, 0.8, 0.0)
    ref = contour.from_image(img)
    dirty = img.copy()
    dirty[40, 40] = 40  # a speck (removed by the opening)
    dirty[250, 320] = 210  # a pin-hole inside the object (exterior contour only)
    small = ellipse_px(a=12.0, b=9.0, deg=0.0, centre=(580.0, 460.0), n=500)
    dirty = np.minimum(dirty, render(small, 0.8, 0.0))  # a second, smaller object
    assert np.abs(contour.from_image(dirty) - ref).max() < 1e-9
    # a hair (1 px dark line) across the edge: the opening removes it from the
    # mask and the sub-pixel step ignores its gray levels
    hairy = img.copy()
    hairy[120:170, 320] = 40  # from v = 120 into the object (edge at v ≈ 153)
    assert hausdorff(contour.from_image(hairy), truth) < 0.2
    assert hausdorff(contour.from_image(hairy, morph_kernel=0), truth) > 20.0
    # a 1 px scratch cut into the object from its edge: the closing fills it
    # (up to a ~1 px dent at its mouth)
    cut = img.copy()
    cut[290:330, 260] = 210  # edge at v ≈ 318
    assert hausdorff(contour.from_image(cut), truth) < 1.5
    assert hausdorff(contour.from_image(cut, morph_kernel=0), truth) > 20.0


# --------------------------------------------------------------------------- input types


def test_bgr_path_float_bool_inputs(tmp_path):
    img = contour.default_image()
    ref = contour.from_image(img)
    assert np.array_equal(contour.from_image(np.dstack([img, img, img])), ref)
    assert np.array_equal(contour.from_image(img[:, :, None]), ref)
    assert np.array_equal(contour.from_image(img / 255.0), ref)
    assert np.array_equal(contour.from_image((img / 255.0).astype(np.float32)), ref)
    assert np.array_equal(contour.from_image(np.clip((img - 0.4) / 255.0, 0.0, 1.0)), ref)  # rounded, not truncated
    path = tmp_path / "object.png"
    assert cv2.imwrite(str(path), img)
    assert np.array_equal(contour.from_image(path), ref)
    assert np.array_equal(contour.from_image(str(path)), ref)
    # a coloured BGR image: red part on a white table
    truth = object_px()
    cov = (contour.DEFAULT_BACKGROUND_GRAY - render(truth, 0.8, 0.0).astype(float)) / 170.0
    bgr = np.stack([255 * (1 - cov), 255 * (1 - cov), 255 - 55 * cov], -1).round().astype(np.uint8)
    assert hausdorff(contour.from_image(bgr), truth) < 0.2
    assert np.array_equal(contour.from_image(bgr), contour.from_image(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)))
    assert not np.array_equal(contour.from_image(bgr), contour.from_image(bgr[:, :, ::-1]))  # BGR, not RGB
    # a binary mask
    mask = render(truth, 0.0, 0.0) < 125
    assert hausdorff(contour.from_image(mask), truth) < 0.75


# --------------------------------------------------------------------------- errors


def _disc(r, centre=(320.0, 256.0)):
    return render(ellipse_px(a=r, b=r, deg=0.0, centre=centre, n=400), 0.0, 0.0)


@pytest.mark.parametrize(
    "image,match",
    [
        (None, "image is None"),
        (np.zeros((0, 0), np.uint8), "image is empty"),
        (np.zeros(100, np.uint8), r"must be H×W \(grayscale\) or H×W×3"),
        (np.zeros((20, 20, 4), np.uint8), "4 channels"),
        (np.zeros((20, 20, 2), np.uint8), "got shape"),
        (np.zeros((20, 20), np.complex128), "dtype complex128 is not supported"),
        (np.zeros((20, 20), np.int64), "dtype int64 is not supported"),
        (np.full((20, 20), 2.0), r"float images must lie in \[0, 1\]"),
        (np.full((20, 20), np.nan), "NaN"),
        (np.zeros((64, 64), np.uint8), r"image is blank \(all pixels 0\)"),
        (np.full((64, 64), 255, np.uint8), r"image is blank \(all pixels 255\)"),
    ],
)
def test_bad_images(image, match):
    with pytest.raises(ValueError, match=match):
        contour.from_image(image)


def test_no_object_border_short_unreadable(tmp_path):
    speck = np.full((64, 64), 200, np.uint8)
    speck[30, 30] = 20
    with pytest.raises(ValueError, match="no object found after thresholding"):
        contour.from_image(speck)
    with pytest.raises(ValueError, match="no object found after thresholding"):
        contour.from_image(contour.default_image(), threshold=255, invert=False)
    cut = render(ellipse_px(centre=(600.0, 250.0)))
    with pytest.raises(ValueError, match="object touches the image border: contour is cut"):
        contour.from_image(cut)
    near = _disc(30.0, centre=(33.5, 256.0))  # edge about 3 px from the image border
    contour.from_image(near)
    with pytest.raises(ValueError, match="touches the image border"):
        contour.from_image(near, min_margin=6)
    with pytest.raises(ValueError, match=r"contour too short: \d+ pixels < min_points=32"):
        contour.from_image(_disc(3.0))
    assert len(contour.from_image(_disc(3.0), min_points=8)) >= 8
    with pytest.raises(ValueError, match="contour too short"):
        contour.from_image(contour.default_image(), n_points=10, min_points=32)
    missing = tmp_path / "missing.png"
    with pytest.raises(ValueError, match=f"cannot read image file '{missing}'"):
        contour.from_image(missing)
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    with pytest.raises(ValueError, match="cannot read image file .*junk.png"):
        contour.from_image(str(junk))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(mode="pixels"), "mode must be one of"),
        (dict(threshold="mean"), "threshold must be 'otsu' or an integer"),
        (dict(threshold=300), "threshold must be 'otsu' or an integer"),
        (dict(threshold=True), "threshold must be an integer"),
        (dict(invert="yes"), "invert must be None, True or False"),
        (dict(spacing_px=0.0), "spacing_px must be finite and > 0"),
        (dict(smoothing=-1.0), "smoothing must be finite and >= 0"),
        (dict(morph_kernel=-1), "morph_kernel must be an integer >= 0"),
        (dict(min_points=2), "min_points must be an integer >= 3"),
        (dict(n_points=2.5), "n_points must be an integer >= 3"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        contour.from_image(np.zeros((8, 8), np.uint8), **kwargs)


# --------------------------------------------------------------------------- workspace


def test_check_in_workspace():
    c = contour.from_image(contour.default_image())
    world = contour.check_in_workspace(c, CAM)
    np.testing.assert_allclose(world, np.asarray(camera.back_project(CAM, c)), atol=1e-12)
    np.testing.assert_allclose(np.asarray(camera.project(CAM, world)), c, atol=1e-9)
    # the extracted contour lies on the default object's outline in the world too (< 0.2 px ≈ 0.12 mm)
    assert dist_to_polyline(world, contour.default_object(8192)).max() < 2e-4
    with pytest.raises(ValueError, match="reachable workspace: point .* outside \\[0.05, 0.4\\] m"):
        contour.check_in_workspace(c, CAM, reach_max=0.4)
    with pytest.raises(ValueError, match="reachable workspace"):
        contour.check_in_workspace(c, CAM, reach_min=0.3)
    with pytest.raises(ValueError, match="reachable workspace"):  # base moved away
        contour.check_in_workspace(c, CAM, base_xy=(-0.2, 0.0))
    with pytest.raises(ValueError, match="leaves the field of view: point 1"):
        contour.check_in_workspace(np.array([[300.0, 200.0], [700.0, 100.0]]), CAM)
    with pytest.raises(ValueError, match="field of view"):
        contour.check_in_workspace(c, CAM, margin_px=200.0)
    with pytest.raises(ValueError, match="reach_min must be < reach_max"):
        contour.check_in_workspace(c, CAM, reach_min=0.6)
    # the annulus from the robot's link lengths: |l1 - l2| .. l1 + l2
    from ibvs_jax import robot as _robot

    arm = _robot.default_robot()
    np.testing.assert_array_equal(contour.check_in_workspace(c, CAM, arm), world)
    with pytest.raises(ValueError, match=r"reachable workspace: .* outside \[0.1, 0.4\] m"):
        contour.check_in_workspace(c, CAM, SimpleNamespace(l=np.array([0.25, 0.15])))
    with pytest.raises(ValueError, match="reachable workspace"):  # |l1 - l2| = 0.25 m
        contour.check_in_workspace(c, CAM, SimpleNamespace(l=np.array([0.5, 0.25])))
    with pytest.raises(ValueError, match="robot.l must be two positive link lengths"):
        contour.check_in_workspace(c, CAM, SimpleNamespace(l=np.array([0.5, -0.25])))
    with pytest.raises(ValueError, match=r"points_px must be a non-empty \(N, 2\) array"):
        contour.check_in_workspace(np.zeros((3, 3)), CAM)
    # a camera tilted 85°: the rays of the rows beyond the horizon miss the plane
    horizon = camera.make_camera(R_wc=camera.look_down_rotation(85.0), t_wc=[0.35, 0.0, 0.2])
    with pytest.raises(ValueError, match="does not hit z = 0"):
        contour.check_in_workspace(np.array([[320.0, 0.0], [320.0, 511.0]]), horizon)
