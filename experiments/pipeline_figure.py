"""Default image → extracted contour → closed C2 PH quintic spline (README figure).

    python experiments/pipeline_figure.py --out results/
"""

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ibvs_jax import _io, contour, ph_spline  # noqa: E402


def main(out: str) -> str:
    img = contour.default_image()
    pts_all = contour.from_image(img, mode="all_pixels")
    pts = contour.from_image(img)
    spl = ph_spline.fit_closed(pts)
    s = np.linspace(0, spl.n_segments, 30 * spl.n_segments)
    r = np.asarray(spl.point(s))
    kap = np.asarray(spl.curvature(s))
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    axes[0].imshow(img, cmap="gray", vmin=0, vmax=255)
    axes[0].plot(pts[:, 0], pts[:, 1], "-", color="#1b9e77", lw=1.2,
                 label=f"extracted contour ({len(pts)} pts, smooth mode)")
    axes[0].plot(pts[0, 0], pts[0, 1], "o", color="#d95f02", label="start point")
    axes[0].set_title("built-in object seen by the default camera (640×512)")
    axes[0].legend(loc="lower right", fontsize=8)
    c = r[np.argmax(np.abs(kap))]
    w = 14
    ax = axes[1]
    ax.imshow(img, cmap="gray", vmin=0, vmax=255)
    ax.plot(pts_all[:, 0], pts_all[:, 1], ".", ms=5, color="#7570b3", label="OpenCV pixel chain (all_pixels)")
    ax.plot(pts[:, 0], pts[:, 1], "o", ms=4, mfc="none", color="#1b9e77", label="smoothed, resampled knots")
    ax.plot(r[:, 0], r[:, 1], "-", color="#d95f02", lw=1.5, label="closed C2 PH quintic spline")
    ax.set_xlim(c[0] - w, c[0] + w)
    ax.set_ylim(c[1] + w, c[1] - w)
    ax.set_title(f"zoom on the sharpest corner (κ = {np.abs(kap).max():.3f} 1/px)")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    path = os.path.join(out, "pipeline.png")
    _io.savefig(fig, path, dpi=120)
    plt.close(fig)
    print(f"{len(pts)} knots, lap length {float(spl.length):.1f} px -> {path}")
    return path


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="results")
    main(p.parse_args().out)
