r"""Closed C2 Pythagorean-hodograph (PH) quintic spline in the image plane (SPEC §2.2).

Knots ``p_0 … p_{N-1}`` are complex numbers ``u + i v`` (pixels), closed
(``p_N = p_0``). Segment ``k`` (``k = 0 … N-1``) runs from ``p_k`` to ``p_{k+1}``
over the local parameter ``t ∈ [0, 1]`` and has the hodograph

.. math::

    r_k'(t) = w_k(t)^2, \qquad
    w_k(t) = \tfrac12 (z_{k-1} + z_k)(1-t)^2 + z_k\, 2(1-t)t + \tfrac12 (z_k + z_{k+1}) t^2,

so ``w_k(1) = w_{k+1}(0)`` and ``w_k'(1) = w_{k+1}'(0) = z_{k+1} - z_k``: the curve
is C2 by construction, whatever the ``z``. The indices are cyclic **with a sign
flip**, ``z_{k+N} = -z_k`` (``z_{-1} = -z_{N-1}``, ``z_N = -z_0``): the preimage
``w`` turns by half the tangent angle, so on a closed curve of turning number
±1 it comes back negated. ``w ↦ -w`` leaves ``w²`` unchanged, so C1/C2 hold
across the wrap too. (A plainly periodic ``z`` would force a cusp; this is the
wrap sign η = −1 of Dong & Farouki's closed-spline solver.)

Interpolation, ``∫₀¹ w_k² dt = p_{k+1} - p_k``, gives N complex quadratic
equations (Farouki, *Pythagorean-Hodograph Curves: Algebra and Geometry
Inseparable*, Springer 2008, ch. 25 "C2 PH quintic splines"; Farouki & Neff
1995; Albrecht & Farouki 1996):

.. math::

    3 z_{k-1}^2 + 27 z_k^2 + 3 z_{k+1}^2 + z_{k-1} z_{k+1}
    + 13 z_{k-1} z_k + 13 z_k z_{k+1} = 60 (p_{k+1} - p_k).

There are 2^N solutions (up to a global sign); the "good" one is found by
Newton's method started from ``z_k = ±sqrt(c'(k + ½))``, the square root of the
derivative of a periodic C2 cubic spline ``c`` (parametrised by knot index) at
the segment mid-point (``w_k(½) = (z_{k-1} + 6 z_k + z_{k+1})/8 ≈ z_k``). Each
square-root branch is chosen continuously along the curve
(``Re(z_k \bar z_{k-1}) > 0``); for a closed curve of odd turning number the
continuation then ends consistently with the flip. The Newton Jacobian is
cyclic tridiagonal; each step is one banded solve plus a Sherman–Morrison
correction for the two corner entries, O(N).

Everything about the curve is then a polynomial (no quadrature):

* ``r_k(t)``: quintic, ``r_k(0) = p_k`` exactly;
* parametric speed ``σ_k(t) = |r_k'(t)| = |w_k(t)|²``: quartic (the PH property);
* arc length ``s_k(t) = ∫₀ᵗ σ_k``: quintic.

Global parameter ``s``: segment ``k = floor(s) mod N``, local ``t = s - floor(s)``,
so ``point(k) = p_k`` at every integer ``k`` and ``s`` wraps for laps
(``point(s + N) = point(s)``). Derivatives are with respect to ``s``
(``dt/ds = 1``).

Orientation: the fit keeps the order of the points. A curve whose knots run
counter-clockwise in the (u, v) axes (u to the right, v "up" as in
mathematics) has turning number +1 and positive :meth:`PHSpline.curvature`; a
clockwise one has −1 and negative curvature — the flip holds for both.
(In image coordinates, with v pointing down, "counter-clockwise on screen" is
clockwise in these axes.) Choosing the orientation is the caller's business.

The fit runs once, offline, in numpy float64/complex128 (not traced); the
result is a :class:`PHSpline` pytree whose leaves are real coefficient arrays in
the default float dtype, and whose methods are pure ``jnp`` (jit, vmap,
``lax.scan`` and ``jax.grad`` with respect to ``s``).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.interpolate
import scipy.linalg

from ._pytree import as_float, check_finite, pytree_dataclass, static_field

__all__ = ["PHSpline", "FitInfo", "fit_closed", "fit_closed_with_info"]

#: Hard acceptance threshold on the knot residual max_k |∫w_k² − Δp_k|, px.
RESIDUAL_LIMIT_PX = 1e-10


# --------------------------------------------------------------------------- evaluation helpers


def _horner(c: jax.Array, t: jax.Array) -> jax.Array:
    """Power-basis polynomial ``Σ_j c[..., j] t^j`` (scalar values); c (..., D), t (...)."""
    acc = c[..., -1]
    for j in range(c.shape[-1] - 2, -1, -1):
        acc = acc * t + c[..., j]
    return acc


def _horner_vec(c: jax.Array, t: jax.Array) -> jax.Array:
    """Power-basis polynomial with (…, 2) values; c (..., D, 2), t (...)."""
    tt = t[..., None]
    acc = c[..., -1, :]
    for j in range(c.shape[-2] - 2, -1, -1):
        acc = acc * tt + c[..., j, :]
    return acc


def _deriv_coef(c: jax.Array, axis: int) -> jax.Array:
    """Coefficients of the derivative of a power-basis polynomial along ``axis``."""
    d = c.shape[axis]
    j = jnp.arange(1, d, dtype=c.dtype)
    sl = [slice(None)] * c.ndim
    sl[axis] = slice(1, None)
    shape = [1] * c.ndim
    shape[axis] = d - 1
    return c[tuple(sl)] * j.reshape(shape)


def _safe_pos(x: jax.Array) -> jax.Array:
    """``x`` where ``x > 0`` else 1: a divisor that never produces inf/NaN (nor NaN gradients)."""
    return jnp.where(x > 0, x, jnp.ones_like(x))


# --------------------------------------------------------------------------- the spline pytree


@pytree_dataclass
class PHSpline:
    """Closed C2 PH quintic spline; build it with :func:`fit_closed`.

    All array methods accept ``s`` of any shape (…) (global parameter, any real:
    it wraps every ``N``) and are pure ``jnp``.

    Attributes:
      knots: (N, 2) the interpolated points ``p_k``, px.
      z: (N, 2) real and imaginary parts of the complex preimage ``z_k`` (√px).
      coef: (N, 6, 2) power-basis coefficients of ``r_k(t) = Σ_j coef[k, j] t^j``, px.
      speed_coef: (N, 5) power-basis coefficients of ``σ_k(t) = |w_k(t)|²``, px.
      arc_coef: (N, 6) power-basis coefficients of ``s_k(t) = ∫₀ᵗ σ_k``
        (``arc_coef[k, 0] = 0``), px.
      cum_length: (N + 1,) arc length from ``p_0`` to ``p_k``; ``cum_length[N]``
        is the lap length, px.
      n_segments: N (static).
    """

    knots: jax.Array
    z: jax.Array
    coef: jax.Array
    speed_coef: jax.Array
    arc_coef: jax.Array
    cum_length: jax.Array
    n_segments: int = static_field()

    # ----------------------------------------------------------------- locating s

    def _float(self, s) -> jax.Array:
        s = jnp.asarray(s)
        if not jnp.issubdtype(s.dtype, jnp.floating):
            s = s.astype(self.coef.dtype)
        return s

    def _locate(self, s) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``s`` → (segment k (int32), local t ∈ [0, 1), lap = floor(s/N)).

        ``lap`` is taken from the integer ``floor(s)`` (not from ``s/N``) so that
        ``k`` and ``lap`` stay consistent when ``s/N`` rounds up to an integer.
        ``floor`` has zero gradient, so ``dt/ds = 1``.
        """
        s = self._float(s)
        n = self.n_segments
        m = jnp.floor(s)
        lap = jnp.floor(m / n)
        k = jnp.clip((m - lap * n).astype(jnp.int32), 0, n - 1)
        return k, s - m, lap

    # ----------------------------------------------------------------- geometry

    @property
    def length(self) -> jax.Array:
        """() length of one lap, px."""
        return self.cum_length[-1]

    def segment_eval(self, k, t, nu: int = 0) -> jax.Array:
        """``d^ν r_k / dt^ν`` of segment ``k`` at local ``t`` (no wrapping of ``t``).

        Lets callers take one-sided limits at knots (``segment_eval(k-1, 1.0)``
        vs ``segment_eval(k, 0.0)``).

        Args:
          k: (…) int segment index (taken mod N).  t: (…) local parameter.
          nu: derivative order 0–5 (static).
        Returns:
          (…, 2) px / unit t^ν.
        """
        if not (isinstance(nu, int) and 0 <= nu <= 5):
            raise ValueError(f"nu must be an integer in [0, 5]; got {nu!r}.")
        k = jnp.asarray(k) % self.n_segments
        c = self.coef[k]
        for _ in range(nu):
            c = _deriv_coef(c, axis=-2)
        return _horner_vec(c, self._float(t))

    def point(self, s) -> jax.Array:
        """Curve point ``r(s)``; (…) → (…, 2) px."""
        k, t, _ = self._locate(s)
        return _horner_vec(self.coef[k], t)

    def derivative(self, s) -> jax.Array:
        """Hodograph ``dr/ds = w(t)²``; (…) → (…, 2) px per unit s.

        Equivalent to ``jax.jvp(self.point, (s,), (1,))`` away from the (C2) knots.
        """
        k, t, _ = self._locate(s)
        return _horner_vec(_deriv_coef(self.coef[k], axis=-2), t)

    def second_derivative(self, s) -> jax.Array:
        """``d²r/ds² = 2 w w'``; (…) → (…, 2)."""
        k, t, _ = self._locate(s)
        c = _deriv_coef(_deriv_coef(self.coef[k], axis=-2), axis=-2)
        return _horner_vec(c, t)

    def speed(self, s) -> jax.Array:
        """Parametric speed ``σ = |dr/ds| = |w|²`` from the exact quartic; (…) → (…) px."""
        k, t, _ = self._locate(s)
        return _horner(self.speed_coef[k], t)

    def speed_derivative(self, s) -> jax.Array:
        """``dσ/ds`` from the exact quartic (used by the Taylor-2 interpolator); (…) → (…)."""
        k, t, _ = self._locate(s)
        return _horner(_deriv_coef(self.speed_coef[k], axis=-1), t)

    def curvature(self, s) -> jax.Array:
        """Signed curvature ``κ = (r' × r'')/σ³``; (…) → (…) 1/px.

        Positive where the curve turns from +u towards +v (counter-clockwise in
        (u, v) axes). Where ``σ = 0`` (never, for a good fit) it returns 0.
        """
        d1 = self.derivative(s)
        d2 = self.second_derivative(s)
        cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        sig = self.speed(s)
        return jnp.where(sig > 0, cross / _safe_pos(sig) ** 3, jnp.zeros_like(cross))

    def arc_length(self, s) -> jax.Array:
        """Arc length from ``s = 0`` (exact quintic); (…) → (…) px.

        Unwrapped: ``arc_length(s + N) = arc_length(s) + length``, so it is
        monotone over laps (negative for ``s < 0``).
        """
        k, t, lap = self._locate(s)
        return lap * self.length + self.cum_length[k] + _horner(self.arc_coef[k], t)

    def parameter_at(self, arc, n_iter: int = 8) -> jax.Array:
        """Inverse of :meth:`arc_length`: the ``s`` with ``arc_length(s) = arc``.

        The segment comes from a binary search of ``cum_length``; inside it,
        ``s_k(t) = target`` is solved by ``n_iter`` (static) Newton steps
        ``t ← t − (s_k(t) − target)/σ_k(t)`` safeguarded by bisection of the
        bracket [0, 1], started from linear interpolation. The iterations run
        under ``stop_gradient``; one final Newton step outside it gives the exact
        implicit derivative ``ds/darc = 1/σ`` (and correct derivatives w.r.t.
        the spline's leaves).

        Args:
          arc: (…) arc length from ``s = 0``, px; any real (wraps by ``length``).
          n_iter: Newton/bisection iterations (static).
        Returns:
          (…) unwrapped parameter ``s``.
        """
        arc = self._float(arc)
        L = self.length
        lap = jnp.floor(arc / L)
        a = arc - lap * L
        cum = self.cum_length
        k = jnp.clip(jnp.searchsorted(cum, jax.lax.stop_gradient(a), side="right") - 1, 0, self.n_segments - 1)
        ac = self.arc_coef[k]
        sc = self.speed_coef[k]
        target = a - cum[k]

        ac0, sc0, tg0 = jax.lax.stop_gradient((ac, sc, target))
        seg = jax.lax.stop_gradient(cum[k + 1] - cum[k])
        one = jnp.ones_like(tg0)
        t = jnp.clip(tg0 / _safe_pos(seg), 0.0 * one, one)

        def newton(_, state):
            t, lo, hi = state
            f = _horner(ac0, t) - tg0
            lo = jnp.where(f <= 0, t, lo)
            hi = jnp.where(f >= 0, t, hi)
            tn = t - f / _safe_pos(_horner(sc0, t))
            return jnp.where((tn >= lo) & (tn <= hi), tn, 0.5 * (lo + hi)), lo, hi

        t, _, _ = jax.lax.fori_loop(0, n_iter, newton, (t, 0.0 * one, one))
        t = jax.lax.stop_gradient(t)
        # One differentiable Newton step: exact at convergence, carries the implicit gradient.
        t = t - (_horner(ac, t) - target) / _safe_pos(_horner(sc, t))
        return lap * self.n_segments + k.astype(t.dtype) + t

    @property
    def z_complex(self) -> jax.Array:
        """(N,) complex preimage ``z_k`` (for inspection)."""
        return self.z[:, 0] + 1j * self.z[:, 1]


class FitInfo(NamedTuple):
    """Diagnostics of :func:`fit_closed_with_info`.

    n_iter: Newton iterations taken.  residual: max_k |∫w_k² − (p_{k+1} − p_k)|, px.
    turning_number: total tangent turning / 2π of the fitted curve (±1 for a simple closed curve).
    min_speed_ratio: min σ / mean σ over a dense sampling (near 0 means a near-cusp).
    """

    n_iter: int
    residual: float
    turning_number: int
    min_speed_ratio: float


# --------------------------------------------------------------------------- the fit (numpy)


def _neighbours(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z_{k-1}, z_{k+1}) with the closed-spline sign flip z_{k±N} = −z_k."""
    zm = np.empty_like(z)
    zp = np.empty_like(z)
    zm[1:] = z[:-1]
    zm[0] = -z[-1]
    zp[:-1] = z[1:]
    zp[-1] = -z[0]
    return zm, zp


def _residual(z: np.ndarray, dp60: np.ndarray) -> np.ndarray:
    """F_k(z) = 3a² + 27b² + 3c² + ac + 13ab + 13bc − 60Δp_k (complex, 60 × px)."""
    a, c = _neighbours(z)
    b = z
    return 3 * a * a + 27 * b * b + 3 * c * c + a * c + 13 * a * b + 13 * b * c - dp60


def _newton_step(z: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Solve J δ = F for the cyclic tridiagonal complex Jacobian J = ∂F/∂z (O(N)).

    Row k: J[k,k−1] = 6a + c + 13b, J[k,k] = 54b + 13a + 13c, J[k,k+1] = 6c + a + 13b,
    with the corner entries J[0,N−1], J[N−1,0] negated by the sign flip. The
    corners are handled by Sherman–Morrison (Numerical Recipes' ``cyclic``):
    J = T + u vᵀ with u = (γ, 0…, β), v = (1, 0…, α/γ).
    """
    a, c = _neighbours(z)
    b = z
    lower = 6 * a + c + 13 * b  # ∂F_k/∂z_{k-1}
    diag = 54 * b + 13 * a + 13 * c
    upper = 6 * c + a + 13 * b  # ∂F_k/∂z_{k+1}
    n = z.shape[0]
    alpha = -lower[0]  # J[0, N-1]
    beta = -upper[-1]  # J[N-1, 0]
    gamma = -diag[0]
    ab = np.zeros((3, n), dtype=np.complex128)
    ab[0, 1:] = upper[:-1]
    ab[1] = diag
    ab[1, 0] -= gamma
    ab[1, -1] -= alpha * beta / gamma
    ab[2, :-1] = lower[1:]
    rhs = np.zeros((n, 2), dtype=np.complex128)
    rhs[:, 0] = F
    rhs[0, 1] = gamma
    rhs[-1, 1] = beta
    sol = scipy.linalg.solve_banded((1, 1), ab, rhs, check_finite=False)
    x, q = sol[:, 0], sol[:, 1]
    fact = (x[0] + alpha * x[-1] / gamma) / (1.0 + q[0] + alpha * q[-1] / gamma)
    return x - fact * q


def _initial_z(pts: np.ndarray) -> np.ndarray:
    """z_k = ±sqrt(c'(k + ½)) of a periodic cubic spline, branch continuous along the curve."""
    n = pts.shape[0]
    cs = scipy.interpolate.CubicSpline(np.arange(n + 1.0), np.vstack([pts, pts[:1]]), bc_type="periodic")
    d = cs(np.arange(n) + 0.5, 1)
    z = np.sqrt(d[:, 0] + 1j * d[:, 1])
    # ε_k = ε_{k−1} sign(Re(z_k z̄_{k−1})): cumulative product of the pairwise signs.
    pair = np.real(z[1:] * np.conj(z[:-1]))
    eps = np.concatenate([[1.0], np.cumprod(np.where(pair < 0, -1.0, 1.0))])
    z = z * eps
    # Closure: the continuation of z_{N−1} must be z_N = −z_0 (odd turning number).
    closure = float(np.real(z[-1] * np.conj(-z[0])))
    if not closure > 0:
        raise ValueError(
            "points: the square-root branch chosen continuously along the cubic start curve "
            "comes back with z_N = +z_0, i.e. the curve has an even turning number "
            "(a figure-eight or a loop); a closed PH spline with the sign flip z_{k+N} = -z_k "
            f"needs a simple closed curve (turning number ±1). Closure test Re(z_(N-1) conj(-z_0)) = {closure:.3g}."
        )
    return z


def _coefficients(pts: np.ndarray, z: np.ndarray):
    """Power-basis coefficient arrays (numpy float64) of r, σ and s for every segment."""
    zm, zp = _neighbours(z)
    w0, w1, w2 = 0.5 * (zm + z), z, 0.5 * (z + zp)  # Bernstein coefficients of w_k
    c0, c1, c2 = w0, 2.0 * (w1 - w0), w0 - 2.0 * w1 + w2  # power basis of w_k
    h = np.stack([c0 * c0, 2 * c0 * c1, c1 * c1 + 2 * c0 * c2, 2 * c1 * c2, c2 * c2], axis=-1)  # r' = w²
    n = pts.shape[0]
    rc = np.zeros((n, 6), dtype=np.complex128)
    rc[:, 0] = pts[:, 0] + 1j * pts[:, 1]
    rc[:, 1:] = h / np.arange(1, 6)
    coef = np.stack([rc.real, rc.imag], axis=-1)
    # Real copies keep r_k(0) = p_k bit-exact.
    coef[:, 0, :] = pts
    sig = np.stack(
        [
            np.abs(c0) ** 2,
            2 * np.real(c0 * np.conj(c1)),
            np.abs(c1) ** 2 + 2 * np.real(c0 * np.conj(c2)),
            2 * np.real(c1 * np.conj(c2)),
            np.abs(c2) ** 2,
        ],
        axis=-1,
    )
    arc = np.zeros((n, 6))
    arc[:, 1:] = sig / np.arange(1, 6)
    seg_len = arc.sum(axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    return coef, sig, arc, cum


def _turning_and_min_speed(coef: np.ndarray, sig: np.ndarray, per_seg: int = 8) -> tuple[int, float]:
    """Turning number (Σ wrapped Δ tangent angle / 2π) and min σ / mean σ, sampled densely."""
    t = np.arange(per_seg) / per_seg
    d = coef[:, 1:, :] * np.arange(1, 6)[None, :, None]  # r' power coefficients (N, 5, 2)
    tp = t[None, :] ** np.arange(5)[:, None]  # (5, S) powers of t
    dx = (d[:, :, 0] @ tp).ravel()
    dy = (d[:, :, 1] @ tp).ravel()
    ang = np.arctan2(dy, dx)
    dang = np.diff(np.concatenate([ang, ang[:1]]))
    dang = (dang + np.pi) % (2 * np.pi) - np.pi
    turning = int(round(float(dang.sum()) / (2 * np.pi)))
    speed = (sig @ tp).ravel()
    return turning, float(speed.min() / speed.mean())


def _validate(points, tol, max_iter) -> np.ndarray:
    if isinstance(points, (str, bytes)):
        raise TypeError(f"points must be a numeric (N, 2) array; got {points!r}.")
    arr = np.asarray(points)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise TypeError(f"points must be a numeric (N, 2) array; got dtype {arr.dtype}.")
    if np.iscomplexobj(arr):
        raise TypeError("points must be real (N, 2) pixel coordinates; got a complex array.")
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2) (pixels u, v); got shape {arr.shape}.")
    n = arr.shape[0]
    if n < 4:
        raise ValueError(f"points must hold N >= 4 points for a closed spline; got N = {n}.")
    pts = check_finite("points", arr.astype(np.float64))
    chord = np.hypot(*(np.roll(pts, -1, axis=0) - pts).T)
    bad = np.flatnonzero(chord == 0)
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            "points must not repeat consecutively (including last -> first); "
            f"points[{k}] == points[{(k + 1) % n}] = {pts[k].tolist()} ({bad.size} repeated pair(s))."
        )
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating, np.integer)) or not (
        math.isfinite(tol) and tol > 0
    ):
        raise ValueError(f"tol must be a finite float > 0 (relative to the largest chord); got {tol!r}.")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1; got {max_iter!r}.")
    return pts


def fit_closed_with_info(points, *, tol: float = 1e-12, max_iter: int = 50) -> tuple[PHSpline, FitInfo]:
    """:func:`fit_closed` that also returns the :class:`FitInfo` diagnostics."""
    pts = _validate(points, tol, max_iter)
    dp = np.roll(pts, -1, axis=0) - pts
    dp60 = 60.0 * (dp[:, 0] + 1j * dp[:, 1])
    scale = max(1.0, float(np.max(np.hypot(dp[:, 0], dp[:, 1]))))
    stop = tol * scale

    z = _initial_z(pts)
    F = _residual(z, dp60)
    res = float(np.max(np.abs(F))) / 60.0
    n_iter = 0
    while res > stop and n_iter < max_iter:
        delta = _newton_step(z, F)
        step = 1.0
        # Backtracking on max|F| guards against overshoot far from the solution.
        for _ in range(30):
            z_new = z - step * delta
            F_new = _residual(z_new, dp60)
            res_new = float(np.max(np.abs(F_new))) / 60.0
            if np.isfinite(res_new) and res_new < res:
                break
            step *= 0.5
        n_iter += 1
        if not (np.isfinite(res_new) and res_new < res):
            break  # no decrease possible: at the rounding floor (or stuck)
        z, F, res = z_new, F_new, res_new
    if not (res <= max(stop, RESIDUAL_LIMIT_PX)):
        raise RuntimeError(
            f"fit_closed: Newton did not converge after {n_iter} iteration(s) (max_iter = {max_iter}); "
            f"knot residual max|∫w² − Δp| = {res:.3e} px (needed <= {max(stop, RESIDUAL_LIMIT_PX):.1e} px). "
            "The points may be too irregular (sharp reversals, near-repeated points)."
        )

    coef, sig, arc, cum = _coefficients(pts, z)
    turning, min_ratio = _turning_and_min_speed(coef, sig)
    if abs(turning) != 1:
        warnings.warn(
            f"fit_closed: the fitted PH spline has turning number {turning} (expected ±1); "
            "it has loops. Smooth or resample the points.",
            RuntimeWarning,
            stacklevel=3,
        )
    spline = PHSpline(
        knots=as_float(pts),
        z=as_float(np.stack([z.real, z.imag], axis=-1)),
        coef=as_float(coef),
        speed_coef=as_float(sig),
        arc_coef=as_float(arc),
        cum_length=as_float(cum),
        n_segments=int(pts.shape[0]),
    )
    return spline, FitInfo(n_iter=n_iter, residual=res, turning_number=turning, min_speed_ratio=min_ratio)


def fit_closed(points, *, tol: float = 1e-12, max_iter: int = 50) -> PHSpline:
    """Fit the closed C2 PH quintic spline through ``points`` (offline, numpy float64).

    Solves the N complex quadratic interpolation equations (module docstring)
    by Newton's method from the square roots of a periodic cubic spline's
    mid-segment derivatives (continuous branch, sign flip at the wrap); each
    Newton step is an O(N) cyclic tridiagonal solve.

    Args:
      points: (N, 2) pixels (u, v), N >= 4, finite, no two consecutive points
        equal (last → first included). Orientation is kept (module docstring).
      tol: stop when max_k |∫w_k² − Δp_k| <= tol · max(1 px, largest chord).
      max_iter: Newton iteration limit.
    Returns:
      :class:`PHSpline` with leaves in the default float dtype (:func:`as_float`).
    Raises:
      TypeError: non-numeric points.
      ValueError: wrong shape, N < 4, non-finite or repeated points, even
        turning number of the start curve, bad ``tol`` / ``max_iter``.
      RuntimeError: Newton did not reach a residual of max(tol·scale, 1e-10 px).
    """
    return fit_closed_with_info(points, tol=tol, max_iter=max_iter)[0]
