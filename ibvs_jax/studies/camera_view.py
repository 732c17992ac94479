"""Study ``camera_view`` (paper Fig. 12): the simulated camera view every 0.62 s
(a montage) and an animated GIF of the second lap (:mod:`ibvs_jax.camera_view`)."""

from __future__ import annotations

import os

from .base import Context, StudyResult, lap2
from .corners import path_info
from .tables import img

NAME = "camera_view"


def run(ctx: Context) -> StudyResult:
    from .. import camera_view as _cv

    figs = {}
    sc = ctx.scenario("smc_tanh/observer")
    b = ctx.base("smc_tanh", "observer")
    N = sc.path.n_segments
    lap = lap2(b, N)
    t = b.t
    t0, t1 = float(t[lap][0]), float(t[lap][-1]) + 0.02
    ctx.status("camera view")
    view = _cv.ViewData(sc, t, b.q[0], b.f_star[0], image=ctx.image(sc), desired=path_info(sc.path).point[::4])
    mont = _cv.montage(view, ctx.fig_path("fig12_camera_view_montage.png"), start=t0, stop=t1, period=0.62, cols=7,
                       title=f"Simulated camera view every 0.62 s, lap 2 ({t0:.2f}-{t1:.2f} s): SMC-tanh + depth "
                             f"observer, seed 0. Blue: arm; orange: tip; magenta ring: command f*; green: last 3 s")
    figs["fig12"] = ctx.figure(mont["path"], "Fig. 12 analogue: snapshots of the simulated camera view every 0.62 s "
                                             "over lap 2 (arm, tip, command and desired contour).")
    gif = _cv.animate(view, str(ctx.fig_dir / "camera_view_lap2.gif"), start=t0, stop=t1, step_s=ctx.s.gif_step_s)
    figs["gif"] = ctx.figure(gif["path"], f"Animated camera view of lap 2 ({gif['n_frames']} frames, one per "
                                          f"{ctx.s.gif_step_s:g} s, played at {gif['frame_ms']} ms per frame).")
    numbers = {"montage_frames": mont["n_frames"], "montage_times_s": mont["times"], "gif_frames": gif["n_frames"],
               "gif_frame_ms": gif["frame_ms"], "gif_bytes": os.path.getsize(gif["path"])}
    return StudyResult(numbers, figs)


def section(cv: dict, figs: dict) -> list:
    """This study's part of report.md."""
    L = []
    L.append("## Camera view (Fig. 12)\n")
    L.append(img(figs, "fig12"))
    if "gif" in figs:
        L.append(f"Animation: [{figs['gif']['path']}]({figs['gif']['path']}) — {figs['gif']['caption']} "
                 f"({cv['gif_bytes'] / 1e6:.1f} MB).\n")
    return L
