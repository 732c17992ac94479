"""Fast ``sin``/``cos`` for the 1 kHz inner loop.

XLA:CPU's float32 ``sin``/``cos`` are expensive; the lean visual step
(``ibvs_jax._lean``) uses these in its kinematics too (282 vs 330 ns per seed
and visual step for the readable step with XLA's, ``benchmarks/bench_parts.py``). Joint angles are moderate (|q| ≲ 10³
rad), so a Cody–Waite reduction to r ∈ [−π/4, π/4] and Taylor polynomials
suffice: |error| ≤ 2 ulp-ish in float64 (terms to r¹⁷/r¹⁸) and in float32
(terms to r⁹/r¹⁰). The derivative is the closed form (:data:`EXACT_JVP`):
``d sin = cos dx``, ``d cos = −sin dx`` with the same polynomial values.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_PIO2_HI = 1.5707963267948966  # float64(π/2)
_PIO2_LO = 6.123233995736766e-17  # π/2 − _PIO2_HI
# float32: three-part split whose leading parts have short mantissas, so n·part is exact for |n| < 2¹⁵.
_PIO2_32 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)


#: Differentiate :func:`sincos` by its closed form, ``d sin x = cos x dx`` and ``d cos x = −sin x dx``
#: (a ``jax.custom_jvp`` whose tangents reuse the two values), instead of through the Horner
#: polynomials (their derivative is the same to a few ulp, and a reverse pass had to recompute
#: and transpose each step of both). Read when a program is traced; the forward value is the same
#: bit for bit either way.
EXACT_JVP = True


def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin x, cos x)`` elementwise, same dtype as ``x`` (float32 or float64)."""
    x = jnp.asarray(x)
    return _sincos_exact_jvp(x) if EXACT_JVP else _sincos(x)


def _sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    f64 = x.dtype == jnp.float64
    n = jnp.floor(x * (2.0 / math.pi) + 0.5)
    if f64:
        r = (x - n * _PIO2_HI) - n * _PIO2_LO
    else:
        a, b, c = _PIO2_32
        r = ((x - n * a) - n * b) - n * c
    r2 = r * r
    n_terms = 9 if f64 else 5
    # Horner: sin r = r (1 − r²/(2·3) (1 − r²/(4·5) (…))), cos r = 1 − r²/(1·2) (1 − r²/(3·4) (…))
    s = jnp.ones_like(r)
    c = jnp.ones_like(r)
    for k in range(n_terms, 0, -1):
        s = 1.0 - r2 / ((2 * k) * (2 * k + 1)) * s
        c = 1.0 - r2 / ((2 * k - 1) * (2 * k)) * c
    s = r * s
    q = (n - 4.0 * jnp.floor(n * 0.25)).astype(jnp.int32)  # quadrant 0..3
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


@jax.custom_jvp
def _sincos_exact_jvp(x):
    return _sincos(x)


@_sincos_exact_jvp.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return (s, c), (c * dx, -s * dx)
