"""Derived facts of the default scenario that README.md and docs/ quote.

No closed-loop run: the built-in object and its contour, the PH spline, the
horizon, the camera's depth range and the arm's inertias, all computed from
the defaults (float64). Prints one markdown table.

    python experiments/scenario_facts.py [--out results/scenario_facts]

A few seconds (the contour extraction and spline fit dominate).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _tables as T

NAME = "scenario_facts"


def main(argv=None) -> dict:
    ap = T.parser(__doc__, NAME)
    args = ap.parse_args(argv)
    T.host_devices(1)
    t0 = time.perf_counter()

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from scipy.spatial import cKDTree

    import ibvs_jax as ij
    from ibvs_jax import camera as cm
    from ibvs_jax import contour as C
    from ibvs_jax import ph_spline as ph
    from ibvs_jax import robot as R

    cam = cm.default_camera()
    sc = ij.default_scenario()
    facts = {}

    def dense(P, step=0.02):
        P = np.asarray(P, np.float64)
        B = np.roll(P, -1, 0)
        k = np.maximum(1, np.ceil(np.linalg.norm(B - P, axis=1) / step).astype(int))
        return np.concatenate([P[i] + (np.arange(k[i]) / k[i])[:, None] * (B[i] - P[i]) for i in range(len(P))])

    def hausdorff(a, b):
        da, db = dense(a), dense(b)
        return float(max(cKDTree(db).query(da)[0].max(), cKDTree(da).query(db)[0].max()))

    # ------------------------------------------------------------ object and contour
    truth_px = np.asarray(cm.project(cam, jnp.asarray(C.default_object(8192))))
    img = C.default_image()
    smooth = C.from_image(img)
    pix = C.from_image(img, mode="all_pixels")
    world = np.asarray(C.default_object(8192))
    r = np.hypot(world[:, 0], world[:, 1])
    per = lambda P: float(np.linalg.norm(np.diff(np.vstack([P, P[:1]]), axis=0), axis=1).sum())
    facts["object perimeter in the image (px)"] = f"{per(truth_px):.1f}"
    facts["object extent u × v (px)"] = (f"{truth_px[:, 0].min():.0f}–{truth_px[:, 0].max():.0f} × "
                                          f"{truth_px[:, 1].min():.0f}–{truth_px[:, 1].max():.0f}")
    facts["object distance from the arm base (m)"] = f"{r.min():.2f}–{r.max():.2f}"
    facts["contour points, smooth / all_pixels"] = f"{len(smooth)} / {len(pix)}"
    facts["Hausdorff to the true outline, default_image(): smooth / all_pixels (px)"] = (
        f"{hausdorff(smooth, truth_px):.2f} / {hausdorff(pix, truth_px):.2f}")

    # ------------------------------------------------------------ splines
    sp, info = ph.fit_closed_with_info(smooth)
    spp = ph.fit_closed(pix)
    s = jnp.linspace(0.0, sp.n_segments, 40 * sp.n_segments, endpoint=False)
    sq = jnp.linspace(0.0, spp.n_segments, 40 * spp.n_segments, endpoint=False)
    kap = np.abs(np.asarray(sp.curvature(s)))
    kapp = np.abs(np.asarray(spp.curvature(sq)))
    facts["lap length, smooth contour spline (px)"] = f"{float(sp.length):.1f}"
    facts["spline fit of the default contour: Newton iterations / knot residual (px)"] = (
        f"{info.n_iter} / {info.residual:.1e}")
    facts["max curvature, smooth / all_pixels spline (1/px)"] = f"{kap.max():.3f} / {kapp.max():.2f}"
    facts["all_pixels spline length vs smooth"] = f"{100 * (float(spp.length) / float(sp.length) - 1):+.1f} %"

    # ------------------------------------------------------------ horizon
    facts["scenario lap (px) / knots"] = f"{float(sc.path.length):.1f} / {sc.path.n_segments}"
    facts["horizon: visual steps × joint steps per visual step = joint steps"] = (
        f"{sc.n_steps} × {sc.joint_steps_per_visual} = {sc.n_steps * sc.joint_steps_per_visual:,}")
    facts["simulated time (s)"] = f"{sc.n_steps * float(sc.Tv):.2f}"
    facts["lap time at 60 px/s (s)"] = f"{float(sc.path.length) / 60.0:.2f}"

    # ------------------------------------------------------------ camera depth range
    rows = np.arange(int(cam.height))
    mid_u = np.full_like(rows, (int(cam.width) - 1) // 2, dtype=np.float64)
    f = np.stack([mid_u, rows.astype(np.float64)], -1)
    pw = np.asarray(cm.back_project(cam, jnp.asarray(f)))
    Z = np.asarray(cm.depth(cam, jnp.asarray(pw)))
    facts["depth of the plane z = 0, top row / bottom row (m)"] = f"{Z[0]:.3f} / {Z[-1]:.3f}"
    facts["fixed depth (m), = 0.85 × depth at the image centre"] = f"{float(sc.fixed_depth):.4f}"

    # ------------------------------------------------------------ arm
    p = R.default_robot()
    M = lambda q2: np.asarray(R.mass_matrix(p, jnp.array([0.0, q2])))
    M90 = M(np.pi / 2)
    refl = np.asarray(p.G) ** 2 * np.asarray(p.Jm)
    facts["reflected rotor inertia G²Jm (kg·m²)"] = f"({refl[0]:.4f}, {refl[1]:.4f})"
    facts["G²Jm as a share of M11(π/2) / M22"] = f"{100 * refl[0] / M90[0, 0]:.0f} % / {100 * refl[1] / M90[1, 1]:.0f} %"
    facts["decoupled inertias M11(π/2), M22 (kg·m²)"] = f"({M90[0, 0]:.4f}, {M90[1, 1]:.4f})"
    m11 = np.array([M(q)[0, 0] for q in np.linspace(-np.pi, np.pi, 361)])
    facts["M11 over the elbow range vs M11(π/2)"] = (f"{100 * (m11.min() / M90[0, 0] - 1):+.0f} % … "
                                                     f"{100 * (m11.max() / M90[0, 0] - 1):+.0f} %")
    res = float(np.asarray(R.joint_resolution(p))[0])
    facts["joint encoder resolution (rad) / velocity quantum at 1 kHz (rad/s)"] = f"{res:.4e} / {res / 1e-3:.4f}"
    facts["joint PI Kp (N·m·s/rad), Ki (N·m/rad), Ti = Kp/Ki (ms)"] = (
        f"({float(p.Kp[0]):.2f}, {float(p.Kp[1]):.2f}), ({float(p.Ki[0]):.1f}, {float(p.Ki[1]):.1f}), "
        f"{1e3 * float(p.Kp[0] / p.Ki[0]):.0f}")
    q_home = np.asarray(R.inverse_kinematics(p, np.array([0.35, 0.0]), "up"))
    facts["home pose (tip at (0.35, 0) m), q (rad)"] = f"({q_home[0]:.3f}, {q_home[1]:.3f})"

    md = "Derived facts of the default scenario (float64):\n\n" + T.table(("quantity", "value"), list(facts.items()))
    T.write(args.out, NAME, md, {"facts": facts}, t0)
    return facts


if __name__ == "__main__":
    main(sys.argv[1:])
