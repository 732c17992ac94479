"""Pinhole camera and measurement model (SPEC §2.4) against independent references.

References: central finite differences and ``jax.jacfwd`` of the projection,
the textbook point interaction matrix (Hutchinson, Hager & Corke 1996) written
out here in normalized coordinates, and binomial / Gaussian statistics for the
noise model.

machinevision-toolbox (``CentralCamera.visjac_p``) is not an oracle here: its
package (2.4.1) pulls in ``opencv-python`` and ``opencv-contrib-python`` beside
the ``opencv-python-headless`` this package depends on (two cv2 builds in one
environment), so it is not in the test extra. The former "golden values" said to
be printed by it were never produced by the toolbox and were removed, with the
test that imported it only when installed. The interaction matrices are checked
instead against central finite differences, float64: J_I of the planar tip by
``test_interaction_matrix_equals_finite_differences_and_jacfwd`` and the 2×6
point matrix L_s of a moving camera by
``test_point_interaction_matrix_equals_fd_of_camera_motion``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ibvs_jax import camera as cm

CAMS = {
    "untilted": cm.default_camera(tilt_deg=0.0),
    "tilted15": cm.default_camera(),
    "tilted-25": cm.default_camera(tilt_deg=-25.0, distance=0.8, target=(0.3, 0.1, 0.0)),
}
PTS = np.array([[0.35, 0.0], [0.25, 0.08], [0.45, -0.07], [0.30, -0.10], [0.42, 0.11]])


def centred(cam, f):
    return f - jnp.stack([cam.u0, cam.v0])


def textbook_L(mu, f_bar, Z):
    """2×6 point interaction matrix from the normalized-coordinate textbook form, × μ."""
    x, y = np.asarray(f_bar) / mu
    Ln = np.array([[-1 / Z, 0, x / Z, x * y, -(1 + x * x), y], [0, -1 / Z, y / Z, 1 + y * y, -x * y, -x]])
    return mu * Ln


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("name", list(CAMS))
def test_interaction_matrix_equals_finite_differences_and_jacfwd(name):
    cam = CAMS[name]
    h = 1e-6
    for p in PTS:
        p = jnp.asarray(p)
        J = cm.interaction_matrix(cam, cm.project(cam, p), cm.depth(cam, p))
        assert J.dtype == jnp.float64 and J.shape == (2, 2)
        fd = np.stack(
            [(cm.project(cam, p + h * e) - cm.project(cam, p - h * e)) / (2 * h) for e in jnp.eye(2)], axis=-1
        )
        np.testing.assert_allclose(J, fd, rtol=1e-7, atol=1e-7 * np.abs(fd).max())
        np.testing.assert_allclose(J, jax.jacfwd(lambda q: cm.project(cam, q))(p), rtol=1e-12, atol=1e-9)
    # batched call equals the per-point calls
    Jb = cm.interaction_matrix(cam, cm.project(cam, PTS), cm.depth(cam, PTS))
    assert Jb.shape == (len(PTS), 2, 2)
    np.testing.assert_allclose(Jb[2], cm.interaction_matrix(cam, cm.project(cam, PTS[2]), cm.depth(cam, PTS[2])))


@pytest.mark.parametrize(
    "f_bar, Z", [((80.0, 44.0), 1.0), ((-150.0, 200.0), 0.7), ((0.0, 0.0), 2.0), ((310.0, -250.0), 1.3)]
)
def test_point_interaction_matrix_textbook_form(f_bar, Z):
    mu = cm.DEFAULT_MU
    L = cm.point_interaction_matrix(mu, jnp.asarray(f_bar), jnp.asarray(Z))
    np.testing.assert_allclose(L, textbook_L(mu, f_bar, Z), rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("name", list(CAMS))
def test_point_interaction_matrix_equals_fd_of_camera_motion(name):
    # A fixed world point seen by a camera moving with the screw (v, ω) in its own
    # frame: ḟ = L_s (v, ω). The pose after time s is R_wc expm(s[ω]×), t_wc + s R_wc v.
    cam = CAMS[name]
    rng = np.random.default_rng(1)
    R0, t0 = np.asarray(cam.R_wc), np.asarray(cam.t_wc)

    def moved(s, v, w):
        R = R0 @ Rotation.from_rotvec(s * w).as_matrix()
        return cam.replace(R_wc=jnp.asarray(R), t_wc=jnp.asarray(t0 + s * R0 @ v))

    h = 1e-6
    for _ in range(5):
        p = np.array([0.35, 0.0, 0.0]) + rng.uniform(-0.12, 0.12, 3)  # off the plane too
        v, w = rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.3
        fd = (cm.project(moved(h, v, w), p) - cm.project(moved(-h, v, w), p)) / (2 * h)
        L = cm.point_interaction_matrix(cam.mu, centred(cam, cm.project(cam, p)), cm.depth(cam, p))
        np.testing.assert_allclose(L @ np.concatenate([v, w]), fd, rtol=1e-7, atol=1e-7 * np.abs(fd).max())


@pytest.mark.parametrize("name", list(CAMS))
def test_camera_velocity_consistent_with_interaction_matrices(name):
    # J_I ṗ = L_s[:, :3] V_c with V_c = −R_cw ṗ (SPEC §2.4), and both equal d/dt project(p + t ṗ).
    cam = CAMS[name]
    rng = np.random.default_rng(2)
    for p in PTS:
        pd = rng.normal(size=2) * 0.05
        f, Z = cm.project(cam, p), cm.depth(cam, p)
        lhs = cm.interaction_matrix(cam, f, Z) @ pd
        Vc = cm.camera_velocity(cam, pd)
        rhs = cm.point_interaction_matrix(cam.mu, centred(cam, f), Z)[:, :3] @ Vc
        np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-10)
        _, jvp = jax.jvp(lambda q: cm.project(cam, q), (jnp.asarray(p),), (jnp.asarray(pd),))
        np.testing.assert_allclose(lhs, jvp, rtol=1e-12, atol=1e-10)
        # V_c in the camera frame: −R_wcᵀ (ṗ, 0)
        np.testing.assert_allclose(Vc, -np.asarray(cam.R_wc).T @ np.r_[pd, 0.0], rtol=1e-14, atol=1e-16)
    # 3-vector input (with a z component) is accepted and linear
    v3 = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(cm.camera_velocity(cam, jnp.asarray(v3)), -np.asarray(cam.R_wc).T @ v3)


@pytest.mark.parametrize("name", list(CAMS))
def test_project_back_project_round_trip(name):
    cam = CAMS[name]
    rng = np.random.default_rng(3)
    p = np.array([0.35, 0.0]) + rng.uniform(-0.15, 0.15, (50, 2))
    np.testing.assert_allclose(cm.back_project(cam, cm.project(cam, p)), p, atol=1e-12)
    f = rng.uniform([0, 0], [639, 511], (50, 2))
    np.testing.assert_allclose(cm.project(cam, cm.back_project(cam, f)), f, atol=1e-9)
    # off the z = 0 plane
    p3 = np.concatenate([p, np.full((50, 1), 0.05)], axis=1)
    np.testing.assert_allclose(cm.back_project(cam, cm.project(cam, p3), plane_z=0.05), p, atol=1e-12)
    # planar (…, 2) input is the z = 0 special case of (…, 3)
    np.testing.assert_allclose(cm.project(cam, p), cm.project(cam, np.c_[p, np.zeros(50)]), rtol=1e-15)


def test_default_camera_geometry():
    cam = cm.default_camera()
    target = np.array(cm.DEFAULT_TARGET)
    assert float(cm.depth(cam, target)) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(cm.project(cam, target), [cam.u0, cam.v0], atol=1e-10)
    np.testing.assert_allclose(cm.project(cam, target[:2]), [319.5, 255.5], atol=1e-10)
    assert (cam.width, cam.height) == (640, 512)
    assert float(cam.mu) == pytest.approx(1666.6667, rel=1e-6)
    np.testing.assert_allclose(np.asarray(cam.R_wc).T @ np.asarray(cam.R_wc), np.eye(3), atol=1e-14)
    assert np.linalg.det(np.asarray(cam.R_wc)) == pytest.approx(1.0)
    # the optical axis makes 15° with the downward vertical
    z_axis = np.asarray(cam.R_wc)[:, 2]
    assert np.degrees(np.arccos(-z_axis[2])) == pytest.approx(15.0)
    # untilted: image x = world x, image v grows towards world −y, 1 m above the target
    c0 = cm.default_camera(tilt_deg=0.0)
    np.testing.assert_allclose(c0.t_wc, [0.35, 0.0, 1.0], atol=1e-15)
    du = cm.project(c0, target[:2] + [0.01, 0.0]) - cm.project(c0, target[:2])
    dv = cm.project(c0, target[:2] + [0.0, -0.01]) - cm.project(c0, target[:2])
    np.testing.assert_allclose(du, [16.666667, 0.0], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(dv, [0.0, 16.666667], rtol=1e-6, atol=1e-12)


def test_tilt_rows_farther_up_are_deeper():
    # Docstring of default_camera: "rows farther up in the image are deeper".
    cam = cm.default_camera()
    v = np.array([5.0, 100.0, 255.5, 400.0, 506.0])
    f = np.stack([np.full_like(v, 319.5), v], axis=-1)
    z = np.asarray(cm.depth(cam, cm.back_project(cam, f)))
    assert np.all(np.diff(z) < 0)  # larger v (lower in the image) → closer
    assert z[0] - z[-1] > 0.05  # 1.043 m at the top row, 0.961 m at the bottom
    # columns do not change the depth (tilt about the image x axis)
    f_row = np.stack([np.array([10.0, 319.5, 630.0]), np.full(3, 100.0)], axis=-1)
    z_row = np.asarray(cm.depth(cam, cm.back_project(cam, f_row)))
    np.testing.assert_allclose(z_row, z_row[1], rtol=1e-12)
    # no tilt: constant depth
    c0 = cm.default_camera(tilt_deg=0.0)
    np.testing.assert_allclose(cm.depth(c0, cm.back_project(c0, f)), 1.0, rtol=1e-12)


def test_in_view():
    cam = cm.default_camera()
    f = jnp.array([[0.0, 0.0], [639.0, 511.0], [-0.01, 100.0], [639.01, 100.0], [100.0, 511.5], [320.0, -1.0]])
    np.testing.assert_array_equal(cm.in_view(cam, f), [True, True, False, False, False, False])
    np.testing.assert_array_equal(cm.in_view(cam, f[:2], margin=1.0), [False, False])


def test_float32_projection():
    cam = cm.default_camera()
    cam32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), cam)
    f = cm.project(cam32, jnp.asarray(PTS, jnp.float32))
    assert f.dtype == jnp.float32
    np.testing.assert_allclose(f, cm.project(cam, PTS), atol=1e-3)
    J = cm.interaction_matrix(cam32, f, cm.depth(cam32, jnp.asarray(PTS, jnp.float32)))
    assert J.dtype == jnp.float32


# --------------------------------------------------------------------------- measurement model

N_DRAWS = 20000
F_TRUE = jnp.array([300.0, 200.0])
F_PREV = jnp.array([-7.0, 9.0])


def measure_many(noise, key=0, f_true=F_TRUE, cam=None):
    cam = cm.default_camera() if cam is None else cam
    draws = cm.draw_measurement(jax.random.key(key), N_DRAWS)
    m = jax.vmap(lambda d: cm.measure(cam, noise, f_true, F_PREV, d))(draws)
    return m, draws


def binomial_ok(count, n, p, z=5.0):
    return abs(count - n * p) <= z * np.sqrt(n * p * (1 - p))


def test_gaussian_noise_statistics():
    m, draws = measure_many(cm.make_noise(sigma_px=0.5))
    err = np.asarray(m.f_meas - F_TRUE)
    assert np.all(np.abs(err.mean(axis=0)) < 5 * 0.5 / np.sqrt(N_DRAWS))
    np.testing.assert_allclose(err.std(axis=0), 0.5, rtol=0.03)
    assert abs(np.corrcoef(err.T)[0, 1]) < 0.04
    np.testing.assert_allclose(err, 0.5 * np.asarray(draws.gauss), rtol=1e-12, atol=1e-12)
    assert not np.any(m.dropped | m.outlier | m.out_of_view)
    # σ = 0: exact
    m0, _ = measure_many(cm.make_noise(sigma_px=0.0))
    np.testing.assert_array_equal(m0.f_meas, np.broadcast_to(F_TRUE, (N_DRAWS, 2)))


def test_dropped_frames_hold_last_value():
    m, draws = measure_many(cm.make_noise(sigma_px=0.5, drop_prob=0.3))
    d = np.asarray(m.dropped)
    assert binomial_ok(d.sum(), N_DRAWS, 0.3)
    np.testing.assert_array_equal(m.f_meas[d], np.broadcast_to(F_PREV, (d.sum(), 2)))
    np.testing.assert_allclose(m.f_meas[~d], F_TRUE + 0.5 * draws.gauss[~d], rtol=1e-12)
    np.testing.assert_array_equal(d, np.asarray(draws.drop_u) < 0.3)


def test_outliers():
    m, draws = measure_many(cm.make_noise(sigma_px=0.5, outlier_prob=0.1, outlier_px=20.0))
    o = np.asarray(m.outlier)
    assert binomial_ok(o.sum(), N_DRAWS, 0.1)
    disp = np.asarray(m.f_meas - F_TRUE)
    np.testing.assert_allclose(disp[o], 0.5 * draws.gauss[o] + 20.0 * draws.outlier_dir[o], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(disp[o].std(axis=0), np.hypot(0.5, 20.0), rtol=0.06)
    np.testing.assert_allclose(disp[~o].std(axis=0), 0.5, rtol=0.03)


def test_drop_takes_precedence_over_outlier():
    m, draws = measure_many(cm.make_noise(sigma_px=0.5, drop_prob=0.5, outlier_prob=0.5))
    d, o = np.asarray(m.dropped), np.asarray(m.outlier)
    assert not np.any(d & o)  # a held frame is not reported as an outlier
    both = (np.asarray(draws.drop_u) < 0.5) & (np.asarray(draws.outlier_u) < 0.5)
    assert binomial_ok(both.sum(), N_DRAWS, 0.25)
    np.testing.assert_array_equal(m.f_meas[both], np.broadcast_to(F_PREV, (both.sum(), 2)))


def test_out_of_view_flag_and_hold():
    noise = cm.make_noise(sigma_px=0.5, outlier_prob=0.5)
    for f_out in ([-3.0, 200.0], [700.0, 200.0], [300.0, -1.0], [300.0, 600.0]):
        m, _ = measure_many(noise, f_true=jnp.asarray(f_out))
        assert np.all(m.out_of_view)
        assert not np.any(m.outlier)
        np.testing.assert_array_equal(m.f_meas, np.broadcast_to(F_PREV, (N_DRAWS, 2)))
    m, _ = measure_many(noise)
    assert not np.any(m.out_of_view)


def test_draws_determinism_and_dtype():
    a = cm.draw_measurement(jax.random.key(5), 64)
    b = cm.draw_measurement(jax.random.key(5), 64)
    c = cm.draw_measurement(jax.random.key(6), 64)
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        assert not np.allclose(x, z)
    assert a.gauss.shape == (64, 2) and a.drop_u.shape == (64,) and a.outlier_dir.shape == (64, 2)
    u = np.asarray(a.drop_u)
    assert np.all((u >= 0) & (u < 1))
    assert cm.draw_measurement(jax.random.key(5), 8, jnp.float32).gauss.dtype == jnp.float32
    # same key → same measurements (through measure)
    m1, _ = measure_many(cm.make_noise(drop_prob=0.2), key=11)
    m2, _ = measure_many(cm.make_noise(drop_prob=0.2), key=11)
    m3, _ = measure_many(cm.make_noise(drop_prob=0.2), key=12)
    np.testing.assert_array_equal(m1.f_meas, m2.f_meas)
    assert not np.allclose(m1.f_meas, m3.f_meas)


def test_draws_for_a_noise_model_skip_only_what_it_cannot_use():
    """draw_measurement(..., noise): the drop / outlier draws only when their probability is > 0,
    decided at run time (jit, vmap over the probability); the measurements are the full draws'."""
    key, n = jax.random.key(7), 4096
    full = cm.draw_measurement(key, n)
    for drop, outl in ((0.0, 0.0), (0.2, 0.0), (0.0, 0.1), (0.3, 0.05)):
        noise = cm.make_noise(sigma_px=0.5, drop_prob=drop, outlier_prob=outl)
        part = jax.jit(cm.draw_measurement, static_argnums=1)(key, n, None, noise)
        np.testing.assert_array_equal(part.gauss, full.gauss)  # same key, same Gaussian noise
        if drop > 0:
            np.testing.assert_array_equal(part.drop_u, full.drop_u)
        else:
            np.testing.assert_array_equal(part.drop_u, np.ones(n))
        if outl > 0:
            np.testing.assert_array_equal(part.outlier_u, full.outlier_u)
            np.testing.assert_array_equal(part.outlier_dir, full.outlier_dir)
        else:
            np.testing.assert_array_equal(part.outlier_u, np.ones(n))
            np.testing.assert_array_equal(part.outlier_dir, np.zeros((n, 2)))
        cam = cm.default_camera()
        meas = jax.vmap(lambda d: cm.measure(cam, noise, F_TRUE, F_PREV, d))
        for x, y in zip(meas(part), meas(full)):
            np.testing.assert_array_equal(x, y)
    # A traced, batched probability: each row as if drawn on its own.
    noise = cm.make_noise(sigma_px=0.5)
    rows = jax.vmap(lambda p: cm.draw_measurement(key, n, None, noise.replace(drop_prob=p)).drop_u)(
        jnp.asarray([0.0, 0.4]))
    np.testing.assert_array_equal(rows[0], np.ones(n))
    np.testing.assert_array_equal(rows[1], full.drop_u)
    with pytest.raises(TypeError, match=r"noise must be a NoiseParams .* got dict"):
        cm.draw_measurement(key, n, None, {"drop_prob": 0.1})


def test_measure_under_jit_and_grad_wrt_sigma():
    cam, d = cm.default_camera(), jax.tree_util.tree_map(lambda x: x[0], cm.draw_measurement(jax.random.key(0), 1))
    noise = cm.make_noise(sigma_px=0.5)
    f = lambda s: cm.measure(cam, noise.replace(sigma_px=s), F_TRUE, F_PREV, d).f_meas[0]
    np.testing.assert_allclose(jax.jit(f)(0.5), f(0.5))
    np.testing.assert_allclose(jax.grad(f)(0.5), d.gauss[0])  # d f_meas / dσ = n


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(mu=0.0), "camera.mu"),
        (dict(mu=-1000.0), "camera.mu"),
        (dict(mu=float("nan")), "camera.mu"),
        (dict(R_wc=1.1 * np.eye(3)), "camera.R_wc"),
        (dict(R_wc=np.diag([1.0, 1.0, -1.0])), "camera.R_wc"),  # a reflection
        (dict(R_wc=np.eye(2)), "camera.R_wc"),
        (dict(R_wc=np.full((3, 3), np.nan)), "camera.R_wc"),
        (dict(t_wc=[0.0, float("nan"), 1.0]), "camera.t_wc"),
        (dict(t_wc=[0.0, 1.0]), "camera.t_wc"),
        (dict(width=0), "camera.width"),
        (dict(width=640.5), "camera.width"),
        (dict(width=True), "camera.width"),
        (dict(height=-512), "camera.height"),
        (dict(u0=float("inf")), "camera.u0"),
        (dict(v0=float("nan")), "camera.v0"),
    ],
)
def test_make_camera_bad_inputs(kwargs, field):
    with pytest.raises(ValueError, match=field):
        cm.make_camera(**kwargs)


def test_make_camera_accepts_valid_rotation():
    R = Rotation.from_euler("xyz", [170.0, 10.0, 30.0], degrees=True).as_matrix()
    cam = cm.make_camera(R_wc=R, t_wc=[0.1, 0.2, 1.0], width=320, height=240)
    np.testing.assert_allclose(cam.R_wc, R)
    assert (float(cam.u0), float(cam.v0)) == (159.5, 119.5)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(sigma_px=-0.1), "noise.sigma_px"),
        (dict(sigma_px=float("nan")), "noise.sigma_px"),
        (dict(drop_prob=1.0), "noise.drop_prob"),
        (dict(drop_prob=-0.1), "noise.drop_prob"),
        (dict(drop_prob=float("nan")), "noise.drop_prob"),
        (dict(outlier_prob=1.5), "noise.outlier_prob"),
        (dict(outlier_px=-1.0), "noise.outlier_px"),
        (dict(delay_steps=-1), "noise.delay_steps"),
        (dict(delay_steps=1.5), "noise.delay_steps"),
        (dict(delay_steps=51), "noise.delay_steps"),
    ],
)
def test_make_noise_bad_inputs(kwargs, field):
    with pytest.raises(ValueError, match=field):
        cm.make_noise(**kwargs)


@pytest.mark.parametrize(
    "kwargs", [dict(tilt_deg=85.0), dict(distance=0.0), dict(distance=-1.0), dict(tilt_deg=float("nan"))]
)
def test_default_camera_bad_inputs(kwargs):
    with pytest.raises(ValueError, match="camera"):
        cm.default_camera(**kwargs)
