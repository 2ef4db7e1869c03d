"""Normal equations of multiple shooting, kept in their block structure.

In the simulation-error fit every window ``w`` has its own start state
``s_w`` (``n_s`` entries), and all windows share the parameters ``p``
(``n_p``). A window's angle rows depend on ``(p, s_w)`` only; its continuity
rows tie its end state (a function of ``p`` and ``s_w``) to ``s_{w+1}``. So the
Gauss-Newton matrix ``H = J^T J`` is block tridiagonal in the states with a
dense border for the parameters:

    H = [[H_pp,   C_0,   C_1,  ...  ],
         [C_0^T,  D_0,   U_0,       ],
         [C_1^T,  U_0^T, D_1,   U_1 ],
         [...                    ...]]

:class:`BlockNormal` holds these blocks (``H_pp`` ``(n_p, n_p)``, ``C``
``(W, n_p, n_s)``, ``D`` and ``U`` ``(W, n_s, n_s)``) and the gradient. Storing
them costs ``O(W)`` instead of ``O(W^2)``, and :func:`solve` eliminates the
states by a block-tridiagonal Cholesky factorisation (a forward and a backward
``lax.scan`` over the windows) before the dense ``n_p x n_p`` Schur complement:
``O(W (n_s^3 + n_s^2 n_p) + n_p^3)`` instead of the dense ``O((n_p + W n_s)^3)``.
With 600 windows of 7 states that is the difference between a millisecond and
seconds per step.

:class:`BlockSolve` is this module's normal-equations solve for the shared
Levenberg-Marquardt (:mod:`exdyn_jax.levenberg_marquardt`): the solver sees
flat vectors ``(n_p + W n_s,)``, parameters first, then the window states
window by window.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular


class BlockNormal(NamedTuple):
    """Block form of ``H`` ``(n_p + W n_s)^2`` and ``g`` (see the module docstring).

    Attributes:
        hpp: ``(n_p, n_p)`` parameter block.
        hps: ``(W, n_p, n_s)``: ``C_w``, parameters against window ``w``'s state.
        hss: ``(W, n_s, n_s)``: ``D_w``, the diagonal state blocks.
        hsn: ``(W, n_s, n_s)``: ``U_w``, window ``w``'s state against window
            ``w + 1``'s (the last is unused and zero).
        gp: ``(n_p,)`` and gs: ``(W, n_s)``: the gradient.
    """

    hpp: jax.Array
    hps: jax.Array
    hss: jax.Array
    hsn: jax.Array
    gp: jax.Array
    gs: jax.Array


def diagonal(normal: BlockNormal):
    """``diag(H)`` as ``((n_p,), (W, n_s))``."""
    return jnp.diag(normal.hpp), jnp.diagonal(normal.hss, axis1=1, axis2=2)


def matvec(normal: BlockNormal, vp, vs):
    """``H v`` for ``v = (vp (n_p,), vs (W, n_s))``, in the same split."""
    nxt = jnp.concatenate([vs[1:], jnp.zeros_like(vs[:1])])
    prev_u = jnp.concatenate([jnp.zeros_like(normal.hsn[:1]), normal.hsn[:-1]])  # U_{w-1}
    prev = jnp.concatenate([jnp.zeros_like(vs[:1]), vs[:-1]])
    hp = normal.hpp @ vp + jnp.einsum("wps,ws->p", normal.hps, vs)
    hs = (jnp.einsum("wps,p->ws", normal.hps, vp) + jnp.einsum("wab,wb->wa", normal.hss, vs)
          + jnp.einsum("wab,wb->wa", normal.hsn, nxt) + jnp.einsum("wba,wb->wa", prev_u, prev))
    return hp, hs


def tridiagonal_solve(diag_blocks, upper_blocks, rhs):
    """Solve the symmetric positive definite block-tridiagonal system ``T x = rhs``.

    Args:
        diag_blocks: ``(W, n, n)`` diagonal blocks ``D_w``.
        upper_blocks: ``(W, n, n)`` ``U_w = T[w, w + 1]`` (the last is ignored).
        rhs: ``(W, n, k)`` right-hand sides.

    Returns:
        ``(W, n, k)``. Block Cholesky ``T = L L^T`` with ``L`` block lower
        bidiagonal (diagonal blocks ``L_w``, sub-diagonal ``M_w``), then the
        two triangular sweeps. Not positive definite: NaN.
    """
    zero = jnp.zeros_like(upper_blocks[:1])
    u_prev = jnp.concatenate([zero, upper_blocks[:-1]])  # U_{w-1}; none before the first

    def forward(carry, inputs):
        l_prev, y_prev = carry
        d, u, r = inputs
        m = solve_triangular(l_prev, u, lower=True).T  # M_w L_{w-1}^T = U_{w-1}^T
        low = jnp.linalg.cholesky(d - m @ m.T)
        y = solve_triangular(low, r - m @ y_prev, lower=True)
        return (low, y), (low, m, y)

    n = diag_blocks.shape[1]
    eye = jnp.eye(n, dtype=diag_blocks.dtype)
    _, (low, m, y) = jax.lax.scan(forward, (eye, jnp.zeros_like(rhs[0])), (diag_blocks, u_prev, rhs))
    m_next = jnp.concatenate([m[1:], jnp.zeros_like(m[:1])])  # M_{w+1}

    def backward(x_next, inputs):
        low_w, y_w, m_w1 = inputs
        x = solve_triangular(low_w, y_w - m_w1.T @ x_next, lower=True, trans="T")
        return x, x

    _, x = jax.lax.scan(backward, jnp.zeros_like(rhs[0]), (low, y, m_next), reverse=True)
    return x


def solve(normal: BlockNormal, damping_p, damping_s):
    """The Newton step ``-(H + diag(damping))^{-1} g``, as ``((n_p,), (W, n_s))``.

    ``damping_p`` ``(n_p,)`` and ``damping_s`` ``(W, n_s)`` are added to the
    diagonal (Levenberg-Marquardt). The system is first scaled to unit
    diagonal (the continuity rows make state entries many orders of magnitude
    stiffer than the rest). Then the states are eliminated: with
    ``Y = T^{-1} [C^T, g_s]``, the parameters solve the Schur complement
    ``S dp = -(g_p - sum_w C_w Y_g,w)``, ``S = H_pp - sum_w C_w Y_C,w``, and
    ``ds = -(Y_g + Y_C dp)``. ``S`` is small (``n_p x n_p``) and is solved by
    its eigendecomposition, with eigenvalues floored at ``1e-12`` of the
    largest: where the parameters are nearly undetermined, rounding in the
    subtraction can leave ``S`` slightly indefinite, and a Cholesky
    factorisation would then return NaN.
    """
    dp_diag, ds_diag = diagonal(normal)
    dp_diag, ds_diag = dp_diag + damping_p, ds_diag + damping_s
    sp = 1.0 / jnp.sqrt(jnp.where(dp_diag > 0, dp_diag, 1.0))
    ss = 1.0 / jnp.sqrt(jnp.where(ds_diag > 0, ds_diag, 1.0))
    ss_next = jnp.concatenate([ss[1:], jnp.ones_like(ss[:1])])
    hpp = normal.hpp * sp[:, None] * sp[None, :] + jnp.diag(damping_p * sp**2)
    hps = normal.hps * sp[None, :, None] * ss[:, None, :]
    t_diag = normal.hss * ss[:, :, None] * ss[:, None, :] + jax.vmap(jnp.diag)(damping_s * ss**2)
    t_up = normal.hsn * ss[:, :, None] * ss_next[:, None, :]
    gp, gs = normal.gp * sp, normal.gs * ss

    rhs = jnp.concatenate([jnp.swapaxes(hps, 1, 2), gs[:, :, None]], axis=2)  # (W, n_s, n_p + 1)
    y = tridiagonal_solve(t_diag, t_up, rhs)
    y_c, y_g = y[:, :, :-1], y[:, :, -1]
    schur = hpp - jnp.einsum("wps,wsq->pq", hps, y_c)
    schur = 0.5 * (schur + schur.T)
    r = gp - jnp.einsum("wps,ws->p", hps, y_g)
    lam, vec = jnp.linalg.eigh(schur)
    lam = jnp.maximum(lam, 1e-12 * jnp.max(lam))
    dp = -(vec @ ((vec.T @ r) / lam))
    ds = -(y_g + jnp.einsum("wsp,p->ws", y_c, dp))
    return dp * sp, ds * ss


def dense(normal: BlockNormal):
    """``(H, g)`` as dense arrays (for tests and small problems)."""
    w, n_p, n_s = normal.hps.shape
    eye_w = jnp.eye(w, dtype=normal.hpp.dtype)
    diag = jnp.einsum("wab,wv->wavb", normal.hss, eye_w).reshape(w * n_s, w * n_s)
    upper = jnp.einsum("wab,wv->wavb", normal.hsn, jnp.eye(w, k=1, dtype=eye_w.dtype)).reshape(w * n_s, w * n_s)
    h_ss = diag + upper + upper.T
    h_ps = jnp.transpose(normal.hps, (1, 0, 2)).reshape(n_p, w * n_s)
    H = jnp.block([[normal.hpp, h_ps], [h_ps.T, h_ss]])
    return H, jnp.concatenate([normal.gp, normal.gs.reshape(-1)])


def _split(normal: BlockNormal, v):
    """A flat vector ``(n_p + W n_s,)`` as ``((n_p,), (W, n_s))``."""
    n_p, (w, n_s) = normal.hpp.shape[0], normal.gs.shape
    return v[:n_p], v[n_p:].reshape(w, n_s)


def hold(normal: BlockNormal, held_p, held_s):
    """``normal`` with the unknowns where ``held_p`` ``(n_p,)`` and ``held_s``
    ``(W, n_s)`` (bool) are true held: their rows and columns those of the
    identity, their gradient zero, so that a step leaves them where they are."""
    n_p, n_s = normal.hpp.shape[0], normal.gs.shape[1]
    eye_p = jnp.eye(n_p, dtype=normal.hpp.dtype)
    eye_s = jnp.eye(n_s, dtype=normal.hss.dtype)
    held_next = jnp.concatenate([held_s[1:], jnp.zeros_like(held_s[:1])])
    return normal._replace(
        hpp=jnp.where(held_p[:, None] | held_p[None, :], eye_p, normal.hpp),
        hps=jnp.where(held_p[None, :, None] | held_s[:, None, :], 0.0, normal.hps),
        hss=jnp.where(held_s[:, :, None] | held_s[:, None, :], eye_s, normal.hss),
        hsn=jnp.where(held_s[:, :, None] | held_next[:, None, :], 0.0, normal.hsn),
        gp=jnp.where(held_p, 0.0, normal.gp), gs=jnp.where(held_s, 0.0, normal.gs),
    )


@dataclasses.dataclass(frozen=True)
class BlockSolve:
    """The normal-equations solve of :mod:`exdyn_jax.levenberg_marquardt` for
    :class:`BlockNormal`: :func:`solve`'s block elimination, on flat vectors
    ``(n_p + W n_s,)`` (parameters, then each window's state)."""

    def diagonal(self, normal: BlockNormal):
        d_p, d_s = diagonal(normal)
        return jnp.concatenate([d_p, d_s.reshape(-1)])

    def gradient(self, normal: BlockNormal):
        return jnp.concatenate([normal.gp, normal.gs.reshape(-1)])

    def curvature(self, normal: BlockNormal, v):
        vp, vs = _split(normal, v)
        hp, hs = matvec(normal, vp, vs)
        return vp @ hp + jnp.sum(vs * hs)

    def solve(self, normal: BlockNormal, damping):
        d_p, d_s = _split(normal, damping)
        dp, ds = solve(normal, d_p, d_s)
        return jnp.concatenate([dp, ds.reshape(-1)])

    def hold(self, normal: BlockNormal, held):
        held_p, held_s = _split(normal, held)
        return hold(normal, held_p, held_s)


__all__ = ["BlockNormal", "BlockSolve", "dense", "diagonal", "hold", "matvec", "solve", "tridiagonal_solve"]
