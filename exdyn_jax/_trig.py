"""Trigonometry for the inner loop: one range reduction for sin and cos.

Why: XLA:CPU evaluates ``sin`` and ``cos`` separately, each with a long generic
range reduction, and in a batched scan body it copies them into every fusion
that consumes them (measured: 3 sine/cosine pairs in the jaxpr became 24 + 24 in
the optimised HLO of the digging model's forward dynamics). :func:`sincos`
shares the quadrant and the reduced argument between the two and evaluates the
fdlibm kernels on [-pi/4, pi/4] (measured: a 5 s dig 177 -> 132 ms, a batch of
1024 digs 0.33 -> 0.55 M steps/s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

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
    of the polynomials and of the quadrant selection (measured on the
    checkpointed gradient of a 1 s dig, interleaved: 42.4 ms with neither
    this rule nor that of ``dynamics.cholesky_solve_scalar``, 39.7 ms with
    the solve's, 38.2 ms with both).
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


def runtime_identity(flag, tree):
    """An identity XLA cannot see through: a fusion barrier on CPU.

    ``lax.cond`` on a run-time predicate that is always true, with branches that
    are not pure pass-throughs (JAX would forward those and drop the cond);
    floating, integer and boolean leaves keep their dtype.
    Every value crossing it is materialised once, so downstream fusions read it
    instead of recomputing it. It costs microseconds per evaluation, so it pays
    only for large batches; ``flag=None`` makes it a no-op.
    """
    if flag is None:
        return tree
    return lax.cond(flag, lambda t: jax.tree_util.tree_map(_touch, t), lambda t: t, tree)


def _touch(v):
    # an operation that is the identity but that neither JAX nor XLA folds away
    # (x + 0.0 is not x for x = -0.0; x ^ 0 on booleans and integers keeps the dtype)
    if jnp.issubdtype(jnp.result_type(v), jnp.inexact):
        return v + 0.0
    return v ^ jnp.zeros_like(v)


@jax.custom_jvp
def primal_identity(flag, tree):
    """:func:`runtime_identity` on the values only: in forward mode the
    tangents pass straight through (no barrier), so that a batch of tangent
    directions reads the values materialised once per trajectory instead of
    recomputing them in every direction's lane, while the tangent arithmetic
    still fuses freely."""
    return runtime_identity(flag, tree)


@primal_identity.defjvp
def _primal_identity_jvp(primals, tangents):
    flag, tree = primals
    return runtime_identity(flag, tree), tangents[1]
