"""Closed C2 PH quintic spline (ibvs_jax.ph_spline), SPEC §2.2.

References are independent of the fit: the interpolation equations evaluated
from z in numpy, one-sided limits of the segment polynomials, Gauss–Legendre
quadrature of |r'|, the tangent angle integrated on a dense sampling,
``jax.jvp`` of ``point``, closed-form circle geometry.

Evaluations go through a few jitted helpers with module-scoped fixtures so
the file stays fast (eager dispatch would compile every primitive per shape).
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ibvs_jax.ph_spline import PHSpline, fit_closed, fit_closed_with_info

NS = (8, 37, 200, 1000)
METHODS = ("point", "derivative", "second_derivative", "speed", "speed_derivative", "arc_length", "curvature")


def star_points(n: int, seed: int = 0, clockwise: bool = False) -> np.ndarray:
    """Random star-shaped closed point set: smooth random radius r(θ), uneven angular spacing."""
    rng = np.random.default_rng(seed + 17 * n)
    gaps = rng.uniform(0.4, 1.6, n)
    th = np.concatenate([[0.0], np.cumsum(gaps[:-1])]) / gaps.sum() * 2 * np.pi + rng.uniform(0, 2 * np.pi)
    amp = rng.normal(size=4) * 0.06
    ph = rng.uniform(0, 2 * np.pi, 4)
    r = 250.0 * (1.0 + sum(amp[j] * np.cos((j + 2) * th + ph[j]) for j in range(4)))
    pts = np.stack([320.0 + r * np.cos(th), 256.0 + r * np.sin(th)], axis=-1)
    return pts[::-1].copy() if clockwise else pts


@jax.jit
def evaluate_all(sp, s):
    """Every evaluation method at ``s`` in one compiled call."""
    return {name: getattr(sp, name)(s) for name in METHODS}


@jax.jit
def segment_ends(sp):
    """(left, right), each (4, N, 2): r, r', r'', r''' of segment k−1 at t = 1 and of segment k at t = 0."""
    n = sp.n_segments
    k = jnp.arange(n)
    left = jnp.stack([sp.segment_eval(k - 1, jnp.ones(n), nu=nu) for nu in range(4)])
    right = jnp.stack([sp.segment_eval(k, jnp.zeros(n), nu=nu) for nu in range(4)])
    return left, right


@jax.jit
def segment_local(sp, k, t):
    return jnp.stack([sp.segment_eval(k, t, nu=nu) for nu in range(3)])


@jax.jit
def derivative(sp, s):
    return sp.derivative(s)


@jax.jit
def roundtrip(sp, s, a):
    """parameter_at(arc_length(s)), arc_length(parameter_at(a)), parameter_at(cum_length),
    d parameter_at/da and σ(parameter_at(a))."""
    grad = jax.vmap(jax.grad(sp.parameter_at))(a)
    s_a = sp.parameter_at(a)
    return sp.parameter_at(sp.arc_length(s)), sp.arc_length(s_a), sp.parameter_at(sp.cum_length), grad, sp.speed(s_a)


def dense_s(n: int, per_seg: int = 16) -> np.ndarray:
    return np.arange(n * per_seg) / per_seg


def tangent_turning(d: np.ndarray) -> tuple[float, float]:
    """(Σ wrapped Δ tangent angle / 2π, largest |Δ angle|) of a closed sampling of r'."""
    ang = np.arctan2(d[:, 1], d[:, 0])
    dang = (np.diff(np.concatenate([ang, ang[:1]])) + np.pi) % (2 * np.pi) - np.pi
    return float(dang.sum() / (2 * np.pi)), float(np.max(np.abs(dang)))


def interp_residual(pts: np.ndarray, z: np.ndarray) -> np.ndarray:
    """|F_k|/60 of the quadratic interpolation equations, written out with the flip z_{k±N} = −z_k."""
    zm = np.concatenate([[-z[-1]], z[:-1]])
    zp = np.concatenate([z[1:], [-z[0]]])
    dp = np.roll(pts, -1, axis=0) - pts
    F = 3 * zm**2 + 27 * z**2 + 3 * zp**2 + zm * zp + 13 * zm * z + 13 * z * zp - 60 * (dp[:, 0] + 1j * dp[:, 1])
    return np.abs(F) / 60.0


@pytest.fixture(scope="module", params=NS, ids=[f"N{n}" for n in NS])
def fitted(request):
    pts = star_points(request.param)
    spline, info = fit_closed_with_info(pts)
    return pts, spline, info


@pytest.fixture(scope="module", params=(8, 1000), ids=["N8", "N1000"])
def fitted_ends(request):
    """The sparsest and the densest case, for the tests that compile heavier functions."""
    pts = star_points(request.param)
    return pts, fit_closed(pts)


@pytest.fixture(scope="module")
def dense(fitted):
    """All methods on a dense sampling: 16 per segment, offset off the knots."""
    pts, sp, _ = fitted
    s = dense_s(pts.shape[0]) + 1.0 / 64
    return s, {k: np.asarray(v) for k, v in evaluate_all(sp, s).items()}


@pytest.fixture(scope="module")
def mid_spline():
    pts = star_points(37)
    return pts, fit_closed(pts)


# --------------------------------------------------------------------------- interpolation and continuity


def test_knot_residual(fitted):
    pts, sp, info = fitted
    assert np.max(interp_residual(pts, np.asarray(sp.z_complex))) < 1e-10
    assert info.residual < 1e-10
    left, _ = segment_ends(sp)  # the end of segment k−1 lands on knot k
    assert np.max(np.abs(np.asarray(left[0]) - pts)) < 1e-10


def test_point_at_integer_parameters_is_exact_knot(fitted):
    pts, sp, _ = fitted
    n = pts.shape[0]
    k = np.arange(n, dtype=np.float64)
    laps = np.concatenate([k + lap * n for lap in (0, 1, 2, -1)])
    out = np.asarray(evaluate_all(sp, laps)["point"])
    np.testing.assert_array_equal(out, np.tile(pts, (4, 1)))
    np.testing.assert_array_equal(np.asarray(sp.knots), pts)


def test_c2_at_every_knot_but_not_c3(fitted):
    pts, sp, _ = fitted
    left, right = (np.asarray(x) for x in segment_ends(sp))
    for nu in range(3):
        scale = max(np.max(np.abs(right[nu])), 1.0)
        assert np.max(np.abs(left[nu] - right[nu])) <= 1e-10 * scale, f"C{nu} broken"
    # Sanity check of the comparison itself: the third derivative does jump.
    assert np.max(np.abs(left[3] - right[3])) > 1e-6 * np.max(np.abs(right[3]))


def test_methods_agree_with_segment_polynomials(fitted, dense):
    pts, sp, _ = fitted
    s, ev = dense
    k, t = np.floor(s).astype(int), s - np.floor(s)
    loc = np.asarray(segment_local(sp, k, t))
    for nu, name in enumerate(("point", "derivative", "second_derivative")):
        np.testing.assert_allclose(ev[name], loc[nu], rtol=0, atol=1e-9, err_msg=name)


# --------------------------------------------------------------------------- PH property, arc length, shape


def test_speed_equals_norm_of_derivative(dense):
    """The Pythagorean-hodograph property: |r'| is the polynomial σ = |w|²."""
    _, ev = dense
    np.testing.assert_allclose(ev["speed"], np.linalg.norm(ev["derivative"], axis=-1), rtol=1e-12, atol=0)


def test_arc_length_matches_gauss_legendre(fitted):
    pts, sp, _ = fitted
    n = pts.shape[0]
    x, w = np.polynomial.legendre.leggauss(12)
    k = np.arange(n, dtype=np.float64)
    t = np.random.default_rng(2).uniform(0, 1, n)
    # Nodes of [k, k+1) and of [k, k+t] in one call.
    a = np.concatenate([k, k])
    b = np.concatenate([k + 1.0 - 1e-15, k + t])
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    nodes = mid[:, None] + half[:, None] * x[None, :]
    quad = half * (np.linalg.norm(np.asarray(derivative(sp, nodes)), axis=-1) @ w)
    seg, part = quad[:n], quad[n:]
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    arc = np.asarray(evaluate_all(sp, np.concatenate([k, k + t]))["arc_length"])
    np.testing.assert_allclose(arc[:n], cum[:-1], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(arc[n:], cum[:-1] + part, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(float(sp.length), cum[-1], rtol=1e-10)


def test_turning_number_one_and_no_cusp(fitted, dense):
    _, _, info = fitted
    _, ev = dense
    turning, max_step = tangent_turning(ev["derivative"])
    assert max_step < 1.0  # sampling fine enough for the unwrapping to be unambiguous
    assert abs(turning - 1.0) < 1e-9
    assert info.turning_number == 1
    assert ev["speed"].min() > 0.05 * ev["speed"].mean()


def test_curvature_integrates_to_turning(dense):
    """∫κ ds = 2π (turning number 1), and κ = (r'×r'')/σ³ matches its definition."""
    _, ev = dense
    d1, d2, sig = ev["derivative"], ev["second_derivative"], ev["speed"]
    np.testing.assert_allclose(ev["curvature"], (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / sig**3, rtol=1e-10)
    total = np.sum(ev["curvature"] * sig) / 16  # periodic rectangle rule, 16 samples per unit s
    assert abs(total - 2 * np.pi) < 1e-3


def test_clockwise_points_give_turning_number_minus_one():
    n = 37
    pts = star_points(n, clockwise=True)
    sp, info = fit_closed_with_info(pts)
    ev = {k: np.asarray(v) for k, v in evaluate_all(sp, dense_s(n) + 1.0 / 64).items()}
    turning, _ = tangent_turning(ev["derivative"])
    assert abs(turning + 1.0) < 1e-9 and info.turning_number == -1
    assert np.max(interp_residual(pts, np.asarray(sp.z_complex))) < 1e-10
    assert abs(np.sum(ev["curvature"] * ev["speed"]) / 16 + 2 * np.pi) < 1e-3
    assert ev["speed"].min() > 0.05 * ev["speed"].mean()
    # Same curve as the counter-clockwise fit, traversed backwards: same length.
    np.testing.assert_allclose(float(sp.length), float(fit_closed(pts[::-1]).length), rtol=1e-12)


def test_pixel_staircase_contour():
    """An 8-connected digital circle (what CHAIN_APPROX_NONE returns): fits, no cusp, one turn."""
    R = 60.0
    th = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    pix = np.round(np.stack([100 + R * np.cos(th), 100 + R * np.sin(th)], -1))
    pix = pix[np.any(pix != np.roll(pix, 1, axis=0), axis=1)]
    sp, info = fit_closed_with_info(pix)
    assert info.residual < 1e-10 and info.turning_number == 1
    ev = {k: np.asarray(v) for k, v in evaluate_all(sp, dense_s(pix.shape[0]) + 1.0 / 64).items()}
    assert ev["speed"].min() > 0.05 * ev["speed"].mean()
    assert abs(tangent_turning(ev["derivative"])[0] - 1.0) < 1e-9
    polygon = np.sum(np.linalg.norm(np.roll(pix, -1, axis=0) - pix, axis=-1))
    assert polygon <= float(sp.length) < 1.1 * polygon  # arc ≥ chord, and no big detours


def test_circle_curvature_and_radius():
    R, n = 150.0, 100
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    sp = fit_closed(np.stack([R * np.cos(th), R * np.sin(th)], -1))
    ev = evaluate_all(sp, dense_s(n, 8) + 0.01)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(ev["point"]), axis=-1), R, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ev["curvature"]), 1.0 / R, rtol=1e-3)
    np.testing.assert_allclose(float(sp.length), 2 * np.pi * R, rtol=1e-8)


# --------------------------------------------------------------------------- autodiff, inverse, wrapping


@jax.jit
def _jvps(sp, s):
    ones = jnp.ones_like(s)
    d1 = jax.jvp(sp.point, (s,), (ones,))[1]
    d2 = jax.jvp(sp.derivative, (s,), (ones,))[1]
    ds = jax.jvp(sp.speed, (s,), (ones,))[1]
    g_arc = jax.vmap(jax.grad(sp.arc_length))(s)
    g_knot = jax.vmap(jax.grad(lambda x: sp.point(x)[0]))(jnp.arange(4.0))
    return d1, d2, ds, g_arc, g_knot


def test_derivatives_match_jvp(fitted):
    pts, sp, _ = fitted
    n = pts.shape[0]
    s = np.random.default_rng(3).uniform(-n, 2 * n, 64)
    d1, d2, ds, g_arc, g_knot = (np.asarray(x) for x in _jvps(sp, s))
    ev = {k: np.asarray(v) for k, v in evaluate_all(sp, s).items()}
    np.testing.assert_allclose(d1, ev["derivative"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(d2, ev["second_derivative"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(ds, ev["speed_derivative"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(g_arc, ev["speed"], rtol=1e-12)
    # At integer s (floor switches segment) the gradient is finite: the right-hand derivative.
    np.testing.assert_allclose(g_knot, np.asarray(derivative(sp, jnp.arange(4.0)))[:, 0], rtol=1e-12)


def test_parameter_at_inverts_arc_length(fitted_ends):
    pts, sp = fitted_ends
    n = pts.shape[0]
    L = float(sp.length)
    s = np.random.default_rng(4).uniform(-n, 3 * n, 400)
    a = np.random.default_rng(5).uniform(-L, 3 * L, 400)
    s_back, a_back, knots_s, grad, sig_a = (np.asarray(x) for x in roundtrip(sp, s, a))
    np.testing.assert_allclose(s_back, s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a_back, a, rtol=0, atol=1e-11 * L)
    np.testing.assert_allclose(knots_s, np.arange(n + 1.0), atol=1e-9)
    np.testing.assert_allclose(grad, 1.0 / sig_a, rtol=1e-9)  # implicit derivative ds/darc = 1/σ


def test_wraps_over_laps(mid_spline):
    pts, sp = mid_spline
    n = pts.shape[0]
    s = np.random.default_rng(6).uniform(0, n, 200)
    base = evaluate_all(sp, s)
    for lap in (1, 3, -2):
        ev = evaluate_all(sp, s + lap * n)
        np.testing.assert_allclose(np.asarray(ev["point"]), np.asarray(base["point"]), atol=1e-9)
        np.testing.assert_allclose(
            np.asarray(ev["arc_length"]), np.asarray(base["arc_length"]) + lap * float(sp.length), atol=1e-8
        )
    a = np.asarray(evaluate_all(sp, np.linspace(-n, 2 * n, 3001))["arc_length"])
    assert np.all(np.diff(a) > 0)  # monotone over laps
    assert sp.n_segments == n


def test_jit_vmap_scan_agree_with_eager(mid_spline):
    pts, sp = mid_spline
    n = pts.shape[0]
    s = jnp.asarray(np.random.default_rng(7).uniform(0, 2 * n, (4, 25)))
    jitted = evaluate_all(sp, s)
    eager = np.asarray(sp.point(s))  # op-by-op dispatch
    np.testing.assert_allclose(np.asarray(jitted["point"]), eager, rtol=1e-13, atol=1e-12)
    vm = jax.jit(jax.vmap(lambda x: (sp.point(x), sp.arc_length(x))))(s)
    np.testing.assert_allclose(np.asarray(vm[0]), np.asarray(jitted["point"]), rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(np.asarray(vm[1]), np.asarray(jitted["arc_length"]), rtol=1e-13, atol=1e-12)
    scanned = jax.jit(lambda spl, x: jax.lax.scan(lambda c, xi: (c, spl.point(xi)), 0.0, x)[1])(sp, s.ravel())
    np.testing.assert_allclose(np.asarray(scanned), np.asarray(jitted["point"]).reshape(-1, 2), rtol=1e-13, atol=1e-12)
    assert isinstance(jax.tree_util.tree_map(lambda x: x, sp), PHSpline)
    assert jitted["point"].shape == (4, 25, 2) and jitted["speed"].shape == (4, 25)
    assert sp.point(0.5).shape == (2,)


def test_float32_evaluation_close_to_float64(mid_spline):
    pts, sp = mid_spline
    n = pts.shape[0]
    sp32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), sp)
    s32 = jnp.asarray(np.random.default_rng(8).uniform(0, n, 200), jnp.float32)
    s64 = np.asarray(s32, np.float64)
    ev32 = evaluate_all(sp32, s32)
    ev64 = {k: np.asarray(v) for k, v in evaluate_all(sp, s64).items()}
    for name in METHODS:
        assert ev32[name].dtype == jnp.float32, name
    np.testing.assert_allclose(np.asarray(ev32["point"], np.float64), ev64["point"], atol=2e-3)
    for name in ("derivative", "speed"):
        scale = np.max(np.abs(ev64[name]))
        np.testing.assert_allclose(np.asarray(ev32[name], np.float64), ev64[name], atol=1e-5 * scale, err_msg=name)
    np.testing.assert_allclose(np.asarray(ev32["arc_length"], np.float64), ev64["arc_length"], rtol=1e-5, atol=1e-3)
    back = jax.jit(lambda spl, a: spl.parameter_at(a))(sp32, ev32["arc_length"])
    assert back.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(back, np.float64), s64, atol=2e-3)
    knots = evaluate_all(sp32, jnp.arange(n, dtype=jnp.float32))["point"]
    np.testing.assert_array_equal(np.asarray(knots), pts.astype(np.float32))


def test_float32_default_mode_subprocess():
    """With x64 off, fit_closed gives float32 leaves and evaluation stays float32."""
    code = textwrap.dedent(
        """
        import json, numpy as np, jax, jax.numpy as jnp
        from ibvs_jax.ph_spline import fit_closed
        th = np.linspace(0, 2 * np.pi, 50, endpoint=False)
        sp = fit_closed(np.stack([300 + 120 * np.cos(th), 250 + 80 * np.sin(th)], -1))
        s = jnp.linspace(0.0, 100.0, 7)
        f = jax.jit(lambda spl, s: (spl.point(s), spl.arc_length(s), spl.parameter_at(spl.arc_length(s))))
        p, a, back = f(sp, s)
        print(json.dumps({
            "dtypes": sorted({str(x.dtype) for x in jax.tree_util.tree_leaves(sp)}),
            "pdtype": str(p.dtype), "point": np.asarray(p).tolist(), "arc": np.asarray(a).tolist(),
            "par": np.asarray(back).tolist(), "length": float(sp.length),
        }))
        """
    )
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["dtypes"] == ["float32"] and out["pdtype"] == "float32"
    th = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    sp = fit_closed(np.stack([300 + 120 * np.cos(th), 250 + 80 * np.sin(th)], -1))
    s = np.linspace(0.0, 100.0, 7)
    ev = evaluate_all(sp, s)
    np.testing.assert_allclose(out["point"], np.asarray(ev["point"]), atol=1e-3)
    np.testing.assert_allclose(out["arc"], np.asarray(ev["arc_length"]), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(out["par"], s, atol=1e-3)
    np.testing.assert_allclose(out["length"], float(sp.length), rtol=1e-6)


# --------------------------------------------------------------------------- fit diagnostics and bad input


def test_fit_info_and_tolerance():
    pts = star_points(1000)
    _, info = fit_closed_with_info(pts)
    assert 1 <= info.n_iter <= 10 and info.residual < 1e-10
    assert 0.05 < info.min_speed_ratio <= 1.0
    # A looser tolerance never takes more iterations.
    _, loose = fit_closed_with_info(pts, tol=1e-11)
    assert loose.n_iter <= info.n_iter and loose.residual < 1e-10


GOOD = star_points(8)


@pytest.mark.parametrize(
    "points, match",
    [
        (np.zeros((10, 3)), r"shape \(N, 2\)"),
        (np.zeros(10), r"shape \(N, 2\)"),
        (np.zeros((2, 5, 2)), r"shape \(N, 2\)"),
        (GOOD[:3], r"N >= 4"),
        (np.vstack([GOOD[:4], [[np.nan, 1.0]], GOOD[4:]]), r"points must be finite"),
        (np.vstack([GOOD[:4], [[np.inf, 1.0]], GOOD[4:]]), r"points must be finite"),
        (np.vstack([GOOD[:3], GOOD[2:3], GOOD[3:]]), r"repeat consecutively.*points\[2\] == points\[3\]"),
        (np.vstack([GOOD, GOOD[:1]]), r"repeat consecutively.*points\[8\] == points\[0\]"),
    ],
    ids=["3cols", "1d", "3d", "too-few", "nan", "inf", "repeat", "repeat-wrap"],
)
def test_bad_points_raise(points, match):
    with pytest.raises(ValueError, match=match):
        fit_closed(points)


def test_bad_options_raise():
    for tol in (0.0, -1.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="tol must be"):
            fit_closed(GOOD, tol=tol)
    for mi in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="max_iter must be"):
            fit_closed(GOOD, max_iter=mi)
    with pytest.raises(TypeError, match="numeric"):
        fit_closed([["a", "b"]] * 5)
    with pytest.raises(TypeError, match="complex"):
        fit_closed(GOOD + 1j)
    with pytest.raises(ValueError, match="nu must be"):
        fit_closed(GOOD).segment_eval(0, 0.5, nu=6)


def test_figure_eight_rejected():
    """Turning number 0: the continuous square-root branch comes back un-negated."""
    th = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    pts = np.stack([100 * np.sin(th), 60 * np.sin(2 * th)], -1) + 1e-3 * np.arange(40)[:, None]
    with pytest.raises(ValueError, match="even turning number"):
        fit_closed(pts)


def test_newton_non_convergence_raises():
    with pytest.raises(RuntimeError, match=r"did not converge.*residual"):
        fit_closed(star_points(200), max_iter=1)
