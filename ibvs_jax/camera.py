"""Fixed eye-to-hand pinhole camera watching the robot's plane (SPEC §2.4).

Frames: the world frame is the robot base frame; the robot moves in the plane
``z = 0``. The camera pose in the world is ``(R_wc, t_wc)``: the columns of
``R_wc`` are the camera axes expressed in world coordinates and ``t_wc`` is the
optical centre (m). A world point ``p_w`` has camera coordinates
``P_c = R_cw (p_w - t_wc)`` with ``R_cw = R_wcᵀ`` and pixel coordinates

    u = μ X/Z + u0,   v = μ Y/Z + v0                      (pinhole, paper eq. 12 state)

The measurement model (noise, dropped frames, outliers, field of view) lives
here too; all randomness comes from explicit PRNG keys, drawn before the
closed loop and fed to it as ``lax.scan`` inputs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import (
    as_float,
    check_finite,
    check_nonnegative,
    check_positive,
    pytree_dataclass,
    static_field,
)

#: Default focal length in pixels: 16 mm lens / 9.6 µm effective pixel (paper's
#: FLEA3 + SV-1614V; the 9.6 µm effective pitch is an assumption, SPEC §3).
DEFAULT_MU = 16e-3 / 9.6e-6
DEFAULT_WIDTH = 640
DEFAULT_HEIGHT = 512
#: Centre of the workspace patch the camera looks at (world, m): the default
#: object lies around it, well inside the arm's reach (0.05 m .. 0.55 m).
DEFAULT_TARGET = (0.35, 0.0, 0.0)


@pytree_dataclass
class CameraParams:
    """Pinhole camera, eye-to-hand.

    Attributes:
      mu: () focal length, px.
      u0, v0: () principal point, px.
      R_wc: (3, 3) rotation, camera axes (columns) in the world frame.
      t_wc: (3,) optical centre in the world frame, m.
      width, height: image size, px (static).
    """

    mu: jax.Array
    u0: jax.Array
    v0: jax.Array
    R_wc: jax.Array
    t_wc: jax.Array
    width: int = static_field(default=DEFAULT_WIDTH)
    height: int = static_field(default=DEFAULT_HEIGHT)


def rotation_x(angle: float) -> np.ndarray:
    """Rotation about x by ``angle`` rad (numpy, float64)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def look_down_rotation(tilt_deg: float = 0.0) -> np.ndarray:
    """R_wc of a camera looking straight down, then tilted about its own x axis.

    Untilted: camera x = world x, camera y = world −y, optical axis = world −z,
    so the image is the plane seen from above with v growing towards −y.
    """
    r_down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    return r_down @ rotation_x(math.radians(tilt_deg))


def make_camera(
    *,
    mu: float = DEFAULT_MU,
    u0: float | None = None,
    v0: float | None = None,
    R_wc=None,
    t_wc=None,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
) -> CameraParams:
    """Validated :class:`CameraParams` (raises ``ValueError`` naming the field).

    Args:
      mu: () focal length, px (default 16 mm / 9.6 µm = 1666.7 px).
      u0, v0: () principal point, px (default the image centre, (W−1)/2, (H−1)/2).
      R_wc: (3, 3) rotation, camera axes (columns) in the world frame (default:
        looking straight down at the robot's plane, :func:`look_down_rotation`).
      t_wc: (3,) optical centre in the world frame, m (default (0, 0, 1)).
      width, height: image size, px (integers ≥ 16; default 640 × 512).
    Returns:
      :class:`CameraParams`. The scenario's default camera (tilted 15°, 1.0 m from
      (0.35, 0, 0) m) is :func:`default_camera`.
    """
    for name, val in (("width", width), ("height", height)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 16:
            raise ValueError(f"camera.{name} must be an integer >= 16 px; got {val!r}.")
    mu = float(check_positive("camera.mu", mu, "px"))
    u0 = (width - 1) / 2.0 if u0 is None else float(check_finite("camera.u0", u0))
    v0 = (height - 1) / 2.0 if v0 is None else float(check_finite("camera.v0", v0))
    R = look_down_rotation(0.0) if R_wc is None else check_finite("camera.R_wc", R_wc)
    if R.shape != (3, 3):
        raise ValueError(f"camera.R_wc must have shape (3, 3); got {R.shape}.")
    ortho_err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if ortho_err > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise ValueError(
            "camera.R_wc must be a rotation matrix (orthonormal, det = +1); "
            f"got |RᵀR − I|max = {ortho_err:.2e}, det = {np.linalg.det(R):.6f}."
        )
    t = np.array([0.0, 0.0, 1.0]) if t_wc is None else check_finite("camera.t_wc", t_wc)
    if t.shape != (3,):
        raise ValueError(f"camera.t_wc must have shape (3,); got {t.shape}.")
    return CameraParams(
        mu=as_float(mu), u0=as_float(u0), v0=as_float(v0),
        R_wc=as_float(R), t_wc=as_float(t), width=int(width), height=int(height),
    )


def default_camera(
    *,
    tilt_deg: float = 15.0,
    distance: float = 1.0,
    target=DEFAULT_TARGET,
    mu: float = DEFAULT_MU,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
) -> CameraParams:
    """The default camera of SPEC §3: looks down at ``target`` from ``distance``
    metres along its optical axis, tilted ``tilt_deg`` about the image x axis (so
    depth varies along the contour: rows farther up in the image are deeper)."""
    check_positive("camera distance", distance, "m")
    check_finite("camera tilt_deg", tilt_deg)
    if not abs(tilt_deg) < 80.0:
        raise ValueError(f"camera tilt_deg must be in (-80, 80) degrees; got {tilt_deg!r}.")
    R = look_down_rotation(tilt_deg)
    t = np.asarray(target, dtype=np.float64) - distance * R[:, 2]
    return make_camera(mu=mu, R_wc=R, t_wc=t, width=width, height=height)


def _as_world3(p_world: jax.Array) -> jax.Array:
    """(…, 2) planar points (z = 0) or (…, 3) points → (…, 3)."""
    p = jnp.asarray(p_world)
    if p.shape[-1] == 2:
        p = jnp.concatenate([p, jnp.zeros(p.shape[:-1] + (1,), p.dtype)], axis=-1)
    elif p.shape[-1] != 3:
        raise ValueError(f"p_world must have a last axis of 2 or 3; got shape {p.shape}.")
    return p


def to_camera(cam: CameraParams, p_world: jax.Array) -> jax.Array:
    """``P_c = R_cw (p_w − t_wc)``; (…, 2|3) → (…, 3), m."""
    p = _as_world3(p_world)
    # R_wcᵀ (p − t) written elementwise: inside the loop a tiny `dot` is a
    # separate unfusable kernel on XLA:CPU, a multiply-reduce fuses.
    return jnp.sum((p - cam.t_wc)[..., :, None] * cam.R_wc, axis=-2)


def project(cam: CameraParams, p_world: jax.Array) -> jax.Array:
    """Pixel coordinates of world points; (…, 2|3) m → (…, 2) px."""
    pc = to_camera(cam, p_world)
    inv_z = 1.0 / pc[..., 2]
    return jnp.stack([cam.mu * pc[..., 0] * inv_z + cam.u0, cam.mu * pc[..., 1] * inv_z + cam.v0], axis=-1)


def depth(cam: CameraParams, p_world: jax.Array) -> jax.Array:
    """Depth Z of world points along the optical axis; (…, 2|3) → (…), m."""
    return to_camera(cam, p_world)[..., 2]


def back_project(cam: CameraParams, f: jax.Array, plane_z: float = 0.0) -> jax.Array:
    """Intersection of the viewing ray of pixel ``f`` with the plane ``z = plane_z``.

    Args:
      f: (…, 2) pixels.
    Returns:
      (…, 2) world (x, y), m.
    """
    f = jnp.asarray(f)
    ray_c = jnp.stack([(f[..., 0] - cam.u0) / cam.mu, (f[..., 1] - cam.v0) / cam.mu, jnp.ones_like(f[..., 0])], axis=-1)
    ray_w = ray_c @ cam.R_wc.T
    lam = (plane_z - cam.t_wc[2]) / ray_w[..., 2]
    p = cam.t_wc + lam[..., None] * ray_w
    return p[..., :2]


def point_interaction_matrix(mu: jax.Array, f_bar: jax.Array, Z: jax.Array) -> jax.Array:
    """Standard 2×6 interaction matrix of an image point in pixel units.

    ``ḟ = L_s (v_c, ω_c)`` for a camera moving with velocity screw (v, ω)
    expressed in its own frame (Chaumette & Hutchinson 2006; the matrix of paper
    eq. 12 and machinevision-toolbox ``visjac_p``, scaled by μ):

        L_s = [[−μ/Z, 0, ū/Z,  ūv̄/μ, −(μ + ū²/μ),  v̄],
               [0, −μ/Z, v̄/Z, μ + v̄²/μ,  −ūv̄/μ,   −ū]]

    Args:
      mu: () focal length, px.  f_bar: (…, 2) centred pixels (ū, v̄).  Z: (…) m.
    Returns:
      (…, 2, 6).
    """
    u, v = f_bar[..., 0], f_bar[..., 1]
    iz = 1.0 / Z
    zero = jnp.zeros_like(u)
    row1 = jnp.stack([-mu * iz, zero, u * iz, u * v / mu, -(mu + u * u / mu), v], axis=-1)
    row2 = jnp.stack([zero, -mu * iz, v * iz, mu + v * v / mu, -u * v / mu, -u], axis=-1)
    return jnp.stack([row1, row2], axis=-2)


def interaction_matrix(cam: CameraParams, f: jax.Array, Z: jax.Array) -> jax.Array:
    """Eye-to-hand image Jacobian ``J_I`` (SPEC §2.4): ``ḟ = J_I ṗ``.

    ``J_I = L(ū, v̄, Z) · R_cw[:, :2]`` with ``L = [[μ/Z, 0, −ū/Z], [0, μ/Z, −v̄/Z]]``
    — the first three columns of :func:`point_interaction_matrix` applied to the
    equivalent camera velocity ``V_c = −R_cw ṗ`` (ω = 0).

    Args:
      f: (…, 2) pixels.  Z: (…) depth (true or estimated), m.
    Returns:
      (…, 2, 2) px per m.
    """
    f = jnp.asarray(f)
    ub = f[..., 0] - cam.u0
    vb = f[..., 1] - cam.v0
    iz = 1.0 / Z
    zero = jnp.zeros_like(ub)
    L = jnp.stack(
        [jnp.stack([cam.mu * iz, zero, -ub * iz], -1), jnp.stack([zero, cam.mu * iz, -vb * iz], -1)], axis=-2
    )
    R_cw_xy = cam.R_wc.T[:, :2]  # (3, 2)
    return jnp.sum(L[..., :, :, None] * R_cw_xy, axis=-2)  # L @ R_cw_xy, fusable


def camera_velocity(cam: CameraParams, p_dot: jax.Array) -> jax.Array:
    """Equivalent eye-in-hand camera velocity ``V_c = −R_cw ṗ`` (ω = 0); (…, 2|3) → (…, 3), m/s."""
    pd = _as_world3(p_dot)
    return -jnp.sum(pd[..., :, None] * cam.R_wc, axis=-2)  # −R_wcᵀ ṗ, fusable


def in_view(cam: CameraParams, f: jax.Array, margin: float = 0.0) -> jax.Array:
    """True where pixel ``f`` (…, 2) lies inside the image (with ``margin`` px)."""
    return (
        (f[..., 0] >= margin)
        & (f[..., 0] <= cam.width - 1 - margin)
        & (f[..., 1] >= margin)
        & (f[..., 1] <= cam.height - 1 - margin)
    )


# --------------------------------------------------------------------------- measurement model


@pytree_dataclass
class NoiseParams:
    """Image-measurement model.

    Attributes:
      sigma_px: () std of the Gaussian pixel noise, px.
      drop_prob: () probability a frame is dropped (the last measurement is held).
      outlier_prob: () probability a detection is an outlier.
      outlier_px: () std of the outlier displacement, px.
      delay_steps: measurement delay in visual steps (static).
    """

    sigma_px: jax.Array
    drop_prob: jax.Array
    outlier_prob: jax.Array
    outlier_px: jax.Array
    delay_steps: int = static_field(default=1)


def make_noise(
    *, sigma_px: float = 0.5, drop_prob: float = 0.0, outlier_prob: float = 0.0,
    outlier_px: float = 20.0, delay_steps: int = 1,
) -> NoiseParams:
    """Validated :class:`NoiseParams`: the image-measurement model.

    Args:
      sigma_px: () std of the Gaussian pixel noise on each coordinate, px (≥ 0).
      drop_prob: () probability in [0, 1) that a frame is dropped (the last
        measurement is held).
      outlier_prob: () probability in [0, 1) that a detection is an outlier.
      outlier_px: () std of an outlier's extra displacement, px (≥ 0).
      delay_steps: measurement delay, visual steps of 20 ms (integer 0–50, static).
    Returns:
      :class:`NoiseParams` (``Scenario.noise``).
    """
    check_nonnegative("noise.sigma_px", sigma_px, "px")
    check_nonnegative("noise.outlier_px", outlier_px, "px")
    for name, p in (("noise.drop_prob", drop_prob), ("noise.outlier_prob", outlier_prob)):
        check_finite(name, p)
        if not 0.0 <= float(p) < 1.0:
            raise ValueError(f"{name} must be in [0, 1); got {p!r}.")
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or not 0 <= delay_steps <= 50:
        raise ValueError(f"noise.delay_steps must be an integer in [0, 50] visual steps; got {delay_steps!r}.")
    return NoiseParams(
        sigma_px=as_float(sigma_px), drop_prob=as_float(drop_prob), outlier_prob=as_float(outlier_prob),
        outlier_px=as_float(outlier_px), delay_steps=int(delay_steps),
    )


class MeasurementDraws(NamedTuple):
    """Random draws for ``n`` frames, made before the loop (scan inputs).

    gauss: (n, 2) standard normals; drop_u, outlier_u: (n,) uniforms in [0, 1);
    outlier_dir: (n, 2) standard normals.
    """

    gauss: jax.Array
    drop_u: jax.Array
    outlier_u: jax.Array
    outlier_dir: jax.Array


def draw_measurement(key: jax.Array, n: int, dtype=None, noise: NoiseParams | None = None) -> MeasurementDraws:
    """Standard random draws for ``n`` frames from one PRNG key.

    Scaling by ``sigma_px`` etc. happens in :func:`measure`, so the noise level
    stays a differentiable parameter with the randomness fixed by the key.

    ``noise``: the model the draws are for. Given, the drop uniforms are drawn only when
    ``drop_prob > 0`` and the outlier uniforms and directions only when ``outlier_prob > 0``
    (a ``lax.cond``, decided at run time, so a traced or batched probability works); otherwise
    they are 1.0 and 0.0, which :func:`measure` never turns into a drop or an outlier
    (``1.0 < p`` is false for every ``p <= 0``). Each kind has its own key, so the Gaussian
    noise — and, when they are drawn, the others — are the same numbers either way: the
    measurements are bit for bit those of the full draws. The default scenario (no drops, no
    outliers) then draws 2 of the 6 words per frame (issue 12: the threefry bits were most of
    the visual step; ``python benchmarks/bench_parts.py --slope 256``).
    """
    if noise is not None and not isinstance(noise, NoiseParams):
        raise TypeError(f"draw_measurement: noise must be a NoiseParams (camera.make_noise) or None; "
                        f"got {type(noise).__name__} {noise!r:.60}.")
    dtype = dtype or as_float(0.0).dtype
    k1, k2, k3, k4 = jax.random.split(key, 4)
    # Drawn in float32 whatever the simulation dtype, so a seed means the same
    # noise realisation in float32 and float64 runs (comparable per seed).
    f32 = jnp.float32

    def drops():
        return jax.random.uniform(k2, (n,), f32)

    def outliers():
        return jax.random.uniform(k3, (n,), f32), jax.random.normal(k4, (n, 2), f32)

    if noise is None:
        drop_u, (outlier_u, outlier_dir) = drops(), outliers()
    else:
        drop_u = jax.lax.cond(noise.drop_prob > 0, drops, lambda: jnp.ones((n,), f32))
        outlier_u, outlier_dir = jax.lax.cond(noise.outlier_prob > 0, outliers,
                                              lambda: (jnp.ones((n,), f32), jnp.zeros((n, 2), f32)))
    return MeasurementDraws(
        gauss=jax.random.normal(k1, (n, 2), f32).astype(dtype),
        drop_u=drop_u.astype(dtype),
        outlier_u=outlier_u.astype(dtype),
        outlier_dir=outlier_dir.astype(dtype),
    )


class Measurement(NamedTuple):
    f_meas: jax.Array  # (2,) measured feature, px
    dropped: jax.Array  # () bool, frame dropped (held last)
    outlier: jax.Array  # () bool, detection replaced by an outlier
    out_of_view: jax.Array  # () bool, true feature outside the image


def measure(
    cam: CameraParams, noise: NoiseParams, f_true: jax.Array, f_prev: jax.Array, draw: MeasurementDraws
) -> Measurement:
    """One frame: ``f_meas = f_true + σ n`` (+ outlier), or the held ``f_prev``
    when the frame is dropped or the feature left the field of view.

    Args:
      f_true: (2,) projected true tip, px.  f_prev: (2,) last measurement, px.
      draw: one frame of :class:`MeasurementDraws` (leading axis removed).
    """
    outlier = draw.outlier_u < noise.outlier_prob
    f = f_true + noise.sigma_px * draw.gauss
    f = jnp.where(outlier, f + noise.outlier_px * draw.outlier_dir, f)
    visible = in_view(cam, f_true)
    dropped = draw.drop_u < noise.drop_prob
    hold = dropped | ~visible
    return Measurement(jnp.where(hold, f_prev, f), dropped, outlier & ~hold, ~visible)
