"""Matplotlib figures of a rollout (the paper's Fig. 6/7, 9–11 style).

Headless (Agg). Every function returns the figure path(s) it wrote.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import _io  # noqa: E402
from . import metrics as _metrics  # noqa: E402

DESIRED = dict(color="0.2", lw=1.2, ls="--", label="desired contour")
COLORS = {"pi": "#d95f02", "smc_tanh": "#1b9e77", "smc_sign": "#7570b3", "p": "#e7298a",
          "fixed": "#d95f02", "observer": "#1b9e77"}


def _np(x):
    return np.asarray(x, dtype=np.float64)


def sharpest_point(path) -> float:
    """Parameter s of the largest curvature on the desired contour."""
    s = np.linspace(0.0, path.n_segments, 40 * path.n_segments, endpoint=False)
    kappa = np.abs(_np(path.curvature(s)))
    return float(s[int(np.argmax(kappa))])


def contour_figure(sc, rolls: dict, path_out: str, title: str = "", zoom_px: float = 22.0) -> str:
    """Desired vs actual contour in the image (lap 2), with a zoom on the
    sharpest corner. ``rolls``: label → Rollout (single seed)."""
    spl = sc.path
    s = np.linspace(0, spl.n_segments, 20 * spl.n_segments + 1)
    des = _np(spl.point(s))
    s_c = sharpest_point(spl)
    c = _np(spl.point(np.asarray(s_c)))
    fig, (ax, axz) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw=dict(width_ratios=[1.45, 1]))
    for a in (ax, axz):
        a.plot(des[:, 0], des[:, 1], **DESIRED)
    for i, (label, r) in enumerate(rolls.items()):
        mask = np.asarray(_metrics.lap_mask(sc, r))
        f = _np(r.f)[mask]
        col = COLORS.get(label.split()[0].lower(), f"C{i}")
        for a in (ax, axz):
            a.plot(f[:, 0], f[:, 1], color=col, lw=1.4, label=f"actual ({label})")
    ax.add_patch(plt.Rectangle((c[0] - zoom_px, c[1] - zoom_px), 2 * zoom_px, 2 * zoom_px, fill=False, ec="k", lw=0.8))
    ax.set_xlim(0, sc.camera.width)
    ax.set_ylim(sc.camera.height, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(title or "image-plane contour following (lap 2)")
    ax.legend(loc="lower right", fontsize=8)
    axz.set_xlim(c[0] - zoom_px, c[0] + zoom_px)
    axz.set_ylim(c[1] + zoom_px, c[1] - zoom_px)
    axz.set_aspect("equal")
    axz.set_title("zoom: largest curvature")
    axz.set_xlabel("u (px)")
    axz.grid(alpha=0.3)
    _io.savefig(fig, path_out)
    plt.close(fig)
    return path_out


def error_figure(sc, rolls: dict, path_out: str) -> str:
    """Tracking and contour error against time (lap 2 shaded)."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for i, (label, r) in enumerate(rolls.items()):
        t = _np(r.t)
        track = np.linalg.norm(_np(r.f) - _np(r.f_star), axis=-1)
        cont = _np(_metrics.contour_distance(sc.path, r.f, r.xi))
        col = COLORS.get(label.split()[0].lower(), f"C{i}")
        axes[0].plot(t, track, color=col, lw=0.9, label=label)
        axes[1].plot(t, cont, color=col, lw=0.9, label=label)
    r0 = next(iter(rolls.values()))
    mask = np.asarray(_metrics.lap_mask(sc, r0))
    if mask.any():
        t0, t1 = _np(r0.t)[mask][[0, -1]]
        for a in axes:
            a.axvspan(t0, t1, color="0.92", zorder=0, label=None)
    axes[0].set_ylabel("tracking error (px)")
    axes[1].set_ylabel("contour error (px)")
    axes[1].set_xlabel("time (s)  — shaded: lap 2 (metrics)")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="upper right")
    _io.savefig(fig, path_out)
    plt.close(fig)
    return path_out


def depth_figure(sc, rolls: dict, path_out: str) -> str:
    """Depth used in the interaction matrix against the true tip depth."""
    fig, ax = plt.subplots(figsize=(10, 3.6))
    r0 = next(iter(rolls.values()))
    ax.plot(_np(r0.t), _np(r0.z_true), color="k", lw=1.5, label="true depth Z")
    for i, (label, r) in enumerate(rolls.items()):
        col = COLORS.get(label.split()[0].lower(), f"C{i}")
        ax.plot(_np(r.t), _np(r.z_hat), color=col, lw=1.1, ls="-", label=f"Ẑ ({label})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("depth (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _io.savefig(fig, path_out)
    plt.close(fig)
    return path_out


def torque_figure(sc, roll, path_out: str, label: str = "") -> str:
    """Joint torques (mean per visual step, with the per-step peak) and limits."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 4.8), sharex=True)
    t = _np(roll.t)
    tau = _np(roll.tau)
    peak = _np(roll.tau_peak)
    lim = _np(sc.robot.tau_max)
    for j, a in enumerate(axes):
        a.plot(t, tau[:, j], color=f"C{j}", lw=0.9, label=f"τ{j + 1} (mean per 20 ms)")
        a.fill_between(t, -peak[:, j], peak[:, j], color=f"C{j}", alpha=0.15, lw=0, label="±peak |τ| per 20 ms")
        a.set_ylabel(f"τ{j + 1} (N·m)")
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="upper right")
        a.set_title(f"limit ±{lim[j]:.1f} N·m" if j == 0 else "", fontsize=8, loc="left")
    axes[-1].set_xlabel("time (s)")
    if label:
        axes[0].set_title(label)
    _io.savefig(fig, path_out)
    plt.close(fig)
    return path_out


def rollout_figures(sc, roll, out_dir: str, label: str | None = None) -> list[str]:
    """The four standard figures of one run into ``out_dir``."""
    label = label or f"{sc.controller} / {sc.depth_mode}"
    rolls = {label: roll}
    return [
        contour_figure(sc, rolls, os.path.join(out_dir, "contour.png")),
        error_figure(sc, rolls, os.path.join(out_dir, "errors.png")),
        depth_figure(sc, rolls, os.path.join(out_dir, "depth.png")),
        torque_figure(sc, roll, os.path.join(out_dir, "torques.png"), label),
    ]
