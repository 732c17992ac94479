"""Where on the contour: the desired contour sampled once (:class:`PathInfo`),
the "near a corner" mask and the per-corner paired comparison."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..sim import Scenario
from .base import Batch, lap2
from .stats import ci95, paired

#: A lap-2 sample is "near a corner" when the desired contour within
#: [−CORNER_BEFORE_PX, +CORNER_AFTER_PX] of arc length around the command has a
#: radius of curvature below CORNER_RADIUS_PX (the error builds up at the corner
#: and decays after it, hence the asymmetric window).
CORNER_RADIUS_PX = 40.0
CORNER_BEFORE_PX = 5.0
CORNER_AFTER_PX = 20.0
#: The error peak of a corner: ±PEAK_HALF_PX of arc length around the lap-2 sample where the seed-mean
#: contour error, averaged over the two compared configurations, is largest in that corner's window
#: (the same window for both: it lags the curvature peak by ~10 px).
PEAK_HALF_PX = 6.0

GRID_PER_SEGMENT = 16


@jax.jit
def _path_eval(path, s):
    return path.point(s), path.curvature(s), path.arc_length(s)


class PathInfo:
    """The desired contour sampled once (one jitted call): points, |κ|, arc
    length on a grid of ``GRID_PER_SEGMENT`` samples per segment, the sharpest
    point and the "near a corner" mask (see :data:`CORNER_RADIUS_PX`)."""

    def __init__(self, path):
        n = path.n_segments
        self.n = n
        self.s = np.arange(n * GRID_PER_SEGMENT) / GRID_PER_SEGMENT
        p, k, a = _path_eval(path, jnp.asarray(self.s, dtype=path.length.dtype))
        self.point = np.asarray(p, dtype=np.float64)
        self.kappa = np.abs(np.asarray(k, dtype=np.float64))
        self.arc = np.asarray(a, dtype=np.float64)
        self.length = float(path.length)
        L = self.length
        sharp_arc = self.arc[self.kappa > 1.0 / CORNER_RADIUS_PX]
        ext = np.sort(np.concatenate([sharp_arc - L, sharp_arc, sharp_arc + L]))
        # near[i]: a sharp portion at most CORNER_AFTER_PX behind or CORNER_BEFORE_PX ahead of grid point i.
        lo = np.searchsorted(ext, self.arc - CORNER_AFTER_PX, "left")
        hi = np.searchsorted(ext, self.arc + CORNER_BEFORE_PX, "right")
        self.near = hi > lo
        i = int(np.argmax(self.kappa))
        self.sharpest = self.point[i]
        self.sharpest_radius = 1.0 / max(self.kappa[i], 1e-12)
        # Connected "near a corner" regions on the closed grid (0 = none, 1.. in arc order).
        self.region = np.zeros(len(self.near), dtype=int)
        k = 0
        for j in range(len(self.near)):
            if self.near[j]:
                if j == 0 or not self.near[j - 1]:
                    k += 1
                self.region[j] = k
        if k > 1 and self.near[0] and self.near[-1]:  # a region across the start point
            self.region[self.region == k] = 1
            k -= 1
        self.n_regions = k
        self.region_radius = [1.0 / max(float(self.kappa[self.region == r].max()), 1e-12) for r in range(1, k + 1)]
        self.region_arc = [float(self.arc[self.region == r][np.argmax(self.kappa[self.region == r])])
                           for r in range(1, k + 1)]

    def index(self, xi: np.ndarray) -> np.ndarray:
        """Nearest grid index of parameters ``xi`` (any lap)."""
        m = self.n * GRID_PER_SEGMENT
        return np.round(np.mod(np.asarray(xi, dtype=np.float64), self.n) * GRID_PER_SEGMENT).astype(int) % m

    def corner_mask(self, xi: np.ndarray) -> np.ndarray:
        return self.near[self.index(xi)]


_PATH_INFO: dict = {}


def path_info(path) -> PathInfo:
    """Memoised :class:`PathInfo` of a spline object (the scenarios share one)."""
    key = id(path)
    if key not in _PATH_INFO or _PATH_INFO[key][0] is not path:
        _PATH_INFO[key] = (path, PathInfo(path))
    return _PATH_INFO[key][1]


def corner_mask(path, xi: np.ndarray) -> np.ndarray:
    """True for samples near a high-curvature portion (see :data:`CORNER_RADIUS_PX`)."""
    return path_info(path).corner_mask(xi)


def masked_mean(Y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return Y[:, mask].mean(axis=1) if mask.any() else np.full(Y.shape[0], np.nan)


def corner_breakdown(sc: Scenario, b: Batch) -> dict:
    """Per-seed lap-2 mean contour / tracking error near corners and elsewhere."""
    N = sc.path.n_segments
    lap = lap2(b, N)
    near = path_info(sc.path).corner_mask(b.xi)
    return {
        "contour_corner": masked_mean(b.cont, lap & near), "contour_straight": masked_mean(b.cont, lap & ~near),
        "tracking_corner": masked_mean(b.track, lap & near), "tracking_straight": masked_mean(b.track, lap & ~near),
        "fraction_near_corner": float((lap & near).sum() / max(lap.sum(), 1)),
    }


def per_corner(sc: Scenario, ba: Batch, bb: Batch) -> list:
    """Paired lap-2 mean contour error ``ba − bb`` near each corner region, over the
    whole region and over its error peak (see :data:`PEAK_HALF_PX`)."""
    info = path_info(sc.path)
    N = sc.path.n_segments
    lap = lap2(ba, N)
    idx = info.index(ba.xi)
    region, arc = info.region[idx], info.arc[idx]
    curve = 0.5 * (ba.cont.mean(axis=0) + bb.cont.mean(axis=0))
    L = info.length
    out = []
    for r in range(1, info.n_regions + 1):
        m = lap & (region == r)
        if not m.any():
            continue
        j = np.flatnonzero(m)[int(np.argmax(curve[m]))]
        pk = lap & (np.abs((arc - arc[j] + L / 2) % L - L / 2) <= PEAK_HALF_PX)
        a_r, b_r = masked_mean(ba.cont, m), masked_mean(bb.cont, m)
        a_p, b_p = masked_mean(ba.cont, pk), masked_mean(bb.cont, pk)
        out.append({"corner": r, "radius_px": info.region_radius[r - 1], "arc_px": info.region_arc[r - 1],
                    "peak_arc_px": float(arc[j]), "a": ci95(a_r), "b": ci95(b_r), "a_minus_b": paired(a_r, b_r),
                    "peak_a": ci95(a_p), "peak_b": ci95(b_p), "peak_a_minus_b": paired(a_p, b_p)})
    return out
