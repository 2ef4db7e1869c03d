"""Elementary functions for the inner loop, written for what XLA:CPU does with them.

* :func:`sincos`: one range reduction for sin and cos. XLA:CPU evaluates
  ``sin`` and ``cos`` separately, each with a long generic range reduction,
  and in a batched scan body copies them into every fusion that consumes
  them; sharing the quadrant and the reduced argument and evaluating the
  fdlibm kernels on [-pi/4, pi/4] keeps each copy short (docs/benchmarks.md,
  "The single dig and its gradient").
* :func:`atan2`: selects and polynomials, which vectorise where XLA:CPU's
  ``atan2`` does not.
* :func:`inv_sqrt`, :func:`vector_sqrt`: square roots that XLA does not turn
  into a float64 ``rsqrt``, which XLA:CPU leaves scalar without AVX-512.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["atan2", "inv_sqrt", "sincos", "vector_sqrt"]

# Cody-Waite split of pi/2 and the fdlibm kernel coefficients of sin and cos on
# [-pi/4, pi/4] (|error| < 1 ulp there).
_PIO2_HI = 1.57079632673412561417e00
_PIO2_LO = 6.07710050650619224932e-11
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


@jax.custom_jvp
def sincos(x):
    """``(sin x, cos x)`` from one shared range reduction and two short polynomials.

    Accurate to about 1 ulp for ``|x| < 1e5`` rad in float64 (joint angles are a
    few rad). Not a general-purpose replacement. Its derivative is the exact
    one, ``(cos x, -sin x) dx``, by a custom rule, instead of the derivative
    of the polynomials and of the quadrant selection: the exact rule is a
    couple of multiplies where differentiating the arithmetic would carry
    every step of the kernels into the tangent and reverse passes, and it
    shortens the gradient of the dig, alone and more so together with the
    rule of ``dynamics.cholesky_solve_scalar`` (``docs/benchmarks.md``, "The
    single dig and its gradient").
    """
    return _sincos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def _sincos(x):
    x = jnp.asarray(x)
    n = jnp.round(x * (2.0 / np.pi))
    r = (x - n * _PIO2_HI) - n * _PIO2_LO
    z = r * r
    ps = _SIN[5]
    for c in _SIN[4::-1]:
        ps = ps * z + c
    pc = _COS[5]
    for c in _COS[4::-1]:
        pc = pc * z + c
    s = r + r * z * ps
    c = 1.0 - 0.5 * z + z * z * pc
    k = n.astype(jnp.int32) & 3
    sin = jnp.where(k == 0, s, jnp.where(k == 1, c, jnp.where(k == 2, -s, -c)))
    cos = jnp.where(k == 0, c, jnp.where(k == 1, -s, jnp.where(k == 2, -c, s)))
    return sin, cos


# fdlibm's atan: the breakpoints' arctangents (high and low parts) and the
# odd polynomial on |t| < 7/16
_ATAN_HI = (4.63647609000806093515e-01, 7.85398163397448278999e-01, 9.82793723247329054082e-01, 1.57079632679489655800e00)
_ATAN_LO = (2.26987774529616870924e-17, 3.06161699786838301793e-17, 1.39033110312309984516e-17, 6.12323399573676603587e-17)
_ATAN = (3.33333333333329318027e-01, -1.99999999998764832476e-01, 1.42857142725034663711e-01,
         -1.11111104054623557880e-01, 9.09088713343650656196e-02, -7.69187620504482999495e-02,
         6.66107313738753120669e-02, -5.83357013379057348645e-02, 4.97687799461593236017e-02,
         -3.65315727442169155270e-02, 1.62858201153657823623e-02)
_PI_LO = 1.2246467991473531772e-16


def _atan_positive(a):
    """``atan(a)`` for ``a >= 0`` (``inf`` included): fdlibm's reduction to one of
    five intervals, done with selects and one division so that it vectorises."""
    one = jnp.ones_like(a)
    i = (a >= 7 / 16).astype(jnp.int32) + (a >= 11 / 16) + (a >= 19 / 16) + (a >= 39 / 16)  # 0: no reduction
    num = jnp.select([i == 0, i == 1, i == 2, i == 3], [a, 2 * a - 1, a - 1, a - 1.5], -one)
    den = jnp.select([i == 0, i == 1, i == 2, i == 3], [one, 2 + a, a + 1, 1 + 1.5 * a], a)
    t = num / den
    z = t * t
    w = z * z
    s1 = z * (_ATAN[0] + w * (_ATAN[2] + w * (_ATAN[4] + w * (_ATAN[6] + w * (_ATAN[8] + w * _ATAN[10])))))
    s2 = w * (_ATAN[1] + w * (_ATAN[3] + w * (_ATAN[5] + w * (_ATAN[7] + w * _ATAN[9]))))
    hi = jnp.select([i == 1, i == 2, i == 3], [jnp.full_like(a, c) for c in _ATAN_HI[:3]], jnp.full_like(a, _ATAN_HI[3]))
    lo = jnp.select([i == 1, i == 2, i == 3], [jnp.full_like(a, c) for c in _ATAN_LO[:3]], jnp.full_like(a, _ATAN_LO[3]))
    return jnp.where(i == 0, t - t * (s1 + s2), hi - ((t * (s1 + s2) - lo) - t))


@jax.custom_jvp
def atan2(y, x):
    """``arctan2(y, x)`` in (-pi, pi] from fdlibm's arctangent kernel (about
    1 ulp in float64), written as selects and polynomials.

    Why: XLA:CPU's ``atan2`` (and ``acos``, which it rewrites to one) runs about
    twenty times slower per element than a multiply-add chain, and ``atan2``
    sits in the inner loop of a batch that evaluates each sample's reference in
    its time loop. The derivative is the exact one by a custom rule.
    """
    y, x = jnp.asarray(y), jnp.asarray(x)
    ay, ax = jnp.abs(y), jnp.abs(x)
    both_zero = (ay == 0) & (ax == 0)
    a = _atan_positive(jnp.where(both_zero, 0.0, ay / jnp.where(both_zero, 1.0, ax)))
    # x < 0 (or -0): the angle from the negative axis, pi - a, with pi's low part
    r = jnp.where(jnp.signbit(x), np.pi - (a - _PI_LO), a)
    return jnp.where(jnp.signbit(y), -r, r)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    return atan2(y, x), (x * dy - y * dx) / (x * x + y * y)


def inv_sqrt(x):
    """``1 / sqrt(x)``, written so that XLA:CPU vectorises it in float64.

    Why: XLA rewrites ``1 / sqrt(x)`` and ``a / sqrt(x)`` into ``rsqrt``, and
    XLA:CPU emits a float64 ``rsqrt`` as a call that LLVM's loop vectoriser
    cannot widen without AVX-512: every kernel that holds one then runs one
    element at a time on AVX2 hosts (docs/benchmarks.md, "Batched digs").
    ``sqrt(x) / x`` is a vector square root and a vector division on every x86
    extension (within an ulp of ``rsqrt``); float32 keeps ``rsqrt``, which is
    vectorised everywhere. ``x`` must be positive and finite.
    """
    x = jnp.asarray(x)
    if x.dtype == jnp.float64:
        return jnp.sqrt(x) / x
    return lax.rsqrt(x)


@jax.custom_jvp
def vector_sqrt(x):
    """``sqrt(x)`` whose derivative XLA:CPU vectorises in float64.

    JAX's derivative of ``sqrt`` divides by the root, which XLA turns into an
    ``rsqrt`` (see :func:`inv_sqrt`); this one multiplies by ``0.5 sqrt(x) / x``
    instead. ``x`` must be positive where it is differentiated.
    """
    return jnp.sqrt(x)


@vector_sqrt.defjvp
def _vector_sqrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return jnp.sqrt(x), dx * (0.5 * inv_sqrt(x))
