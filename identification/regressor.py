"""The dynamic regressor of the digging model and its base parameters.

The joint torque the rams deliver is linear in the machine's planar inertial
parameters, in its friction coefficients and, while the bucket digs, in the
three identifiable products of the Alekseeva soil force (eq. 86)::

    Gamma(q) F_ram = D qdd + C qd + G + B(qd) - J_tip^T F_tip = Y(q, qd, qdd, s) theta

Parameter vector ``theta`` ``(21,)`` (SI units; :func:`parameter_names`):

* inertial, per link i = 2, 3, 4 (boom, arm, bucket), 12 entries:
  ``m_i`` (kg), ``m_i x_i`` and ``m_i y_i`` (kg m; first moments in the link
  frame: x along the link line O_{i-1} -> O_i, y a quarter turn
  counter-clockwise from it, so ``x_i = L cos(sigma)``, ``y_i = L sin(sigma)``
  with L = ``com_distance`` and sigma = ``com_angle``), and ``I_i`` (kg m^2),
  the moment of inertia about the proximal joint axis,
  ``I_i = inertia_zz + m_i L^2``;
* friction, 6 entries: ``viscous2..4`` (N m s/rad) and ``coulomb2..4`` (N m),
  with the Coulomb shape ``tanh(qd / velocity_scale)`` fixed by the machine;
* soil, 3 entries: ``k_p k_s`` (N/m^2), ``k_p mu N`` (N), ``k_p eps`` (N/m^3).

The inertial and friction columns are built by forward-mode autodiff of
:func:`exdyn_jax.dynamics.inverse_dynamics` through
:func:`machine_with_inertial`: that map is nonlinear in its arguments but the
torque it produces is exactly linear in ``pi`` (mass times centre-of-mass
position is ``m x``; the parallel-axis term rebuilds ``I_O``), so its Jacobian
is the regressor, whatever point it is taken at. The soil columns are the
simulator's own force (:func:`exdyn_jax.soil.tip_force`) differentiated with
respect to the products, mapped to the joints by ``-J_tip^T``: eq. (86) is
``F_r = [k_p k_s] b h + [k_p mu N] + [k_p eps] (1 + V_s / V_b) b h sum(dx)``,
so the columns are ``-J_tip^T u e [b h, 1, (1 + fill) b h sum(dx)]`` with ``e``
the engagement and ``u`` the regularised force direction of
:func:`exdyn_jax.soil.tip_force_xz`. What is taken as known there: the soil's
``b``, ``h``, ``V_b`` and ``direction_offset``, the whole
:class:`~exdyn_jax.soil.SoilContact` (ground line, sharpness, velocity scale,
mode) and the cut length ``sum(dx)`` of every sample (from the simulator, or
:func:`cut_length_from_motion`); the soil's ``k_p``, ``k_s``, ``mu``, ``N``,
``eps`` are ignored (they are what is fitted). A soil payload
(``contact.payload``) adds the mass of the soil at the bucket's centre of mass,
which is not linear in ``theta``: it is refused.

Base parameters. Not every entry of ``theta`` changes the torques: the
boom's mass does not (it only rotates about a fixed axis), the masses of the
arm and the bucket act only through the first moment and the inertia of the
links inboard of them, and with one cut slice ``b h`` the cutting and friction
terms of eq. (86) are one constant force. :func:`find_base_parameters` finds
the independent combinations ``beta = theta_indep + K theta_dep`` from a
stacked regressor (numerically, by a QR factorisation of the column-scaled
matrix in a preferred column order, cross-checked by its singular values);
:func:`structural_base_parameters` does it over random states. For this planar
chain of n = 3 revolute joints with horizontal axes (gravity in the plane of
motion) the count is 3 n = 9 inertial base parameters, plus 2 n = 6 friction
coefficients, plus 2 soil combinations for one slice ``b h`` (3 when the data
hold digs with different ``b h``): 17 (18) while digging, 15 in free air.

Shapes: ``q``, ``qd``, ``qdd`` ``(3,)`` per sample or ``(N, 3)`` for a batch
(rad, rad/s, rad/s^2); ``cut_length`` a scalar or ``(N,)`` (m). Run in float64
(``jax.config.update("jax_enable_x64", True)``): the identities above hold to
rounding, which float32 makes 1e-7.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.dynamics import inverse_dynamics
from exdyn_jax.kinematics import tip_jacobian, tip_position, tip_velocity
from exdyn_jax.machine import Machine
from exdyn_jax.soil import (
    AlekseevaSoil,
    SoilContact,
    cut_length_rate,
    soil_model_name,
    tip_force,
)
from identification.sample_chunks import in_chunks, per_sample_leaves

LINK_LABELS = ("2", "3", "4")  # the paper's numbering: boom, arm, bucket (theta2..theta4)

INERTIAL_NAMES = tuple(name for i in LINK_LABELS for name in (f"m{i}", f"m{i} x{i}", f"m{i} y{i}", f"I{i}"))
FRICTION_NAMES = tuple(f"viscous{i}" for i in LINK_LABELS) + tuple(f"coulomb{i}" for i in LINK_LABELS)
SOIL_NAMES = ("k_p k_s", "k_p mu N", "k_p eps")
PARAMETER_NAMES = INERTIAL_NAMES + FRICTION_NAMES + SOIL_NAMES
PARAMETER_UNITS = (
    tuple(u for _ in LINK_LABELS for u in ("kg", "kg m", "kg m", "kg m^2"))
    + ("N m s/rad",) * 3
    + ("N m",) * 3
    + ("N/m^2", "N", "N/m^3")
)
N_INERTIAL, N_FRICTION, N_SOIL = len(INERTIAL_NAMES), len(FRICTION_NAMES), len(SOIL_NAMES)
N_PARAMETERS = len(PARAMETER_NAMES)  # 21


class TooFewEquations(ValueError):
    """The data give no more equations than parameters (logs too short, or
    resampled to too low a rate, or most samples left out): a property of the
    input, so the command line reports it as a bad input."""
INERTIAL = slice(0, N_INERTIAL)
FRICTION = slice(N_INERTIAL, N_INERTIAL + N_FRICTION)
SOIL = slice(N_INERTIAL + N_FRICTION, N_PARAMETERS)

# Order in which find_base_parameters keeps columns: the first column that is
# not a combination of the ones already kept is kept. Inertias and first
# moments go before the masses, so the masses are the ones folded into the
# links inboard of them (the classical regrouping, with readable names);
# k_p mu N goes last, so with one slice b h it folds into k_p k_s.
PREFERRED_ORDER = (
    tuple(4 * link + k for link in range(3) for k in (3, 1, 2))  # I, m x, m y of links 2, 3, 4
    + tuple(4 * link for link in range(3))  # the masses
    + tuple(range(N_INERTIAL, N_INERTIAL + N_FRICTION))
    + tuple(N_INERTIAL + N_FRICTION + k for k in (0, 2, 1))  # k_p k_s, k_p eps, k_p mu N
)


def parameter_names() -> tuple[str, ...]:
    """Names of the 21 entries of ``theta``, in order (see the module docstring)."""
    return PARAMETER_NAMES


# ----------------------------------------------------------------------------- parameter vectors


def inertial_vector(machine: Machine):
    """The planar inertial parameters of boom, arm and bucket, ``(12,)``.

    Per link i = 2, 3, 4: ``[m_i, m_i x_i, m_i y_i, I_i]`` in kg, kg m, kg m,
    kg m^2, with ``x_i = com_distance cos(com_angle)``, ``y_i = com_distance
    sin(com_angle)`` (link frame: x along O_{i-1} -> O_i) and ``I_i =
    inertia_zz + m_i com_distance^2`` about the proximal joint axis.
    """
    lk = machine.links
    m, r, sig = jnp.asarray(lk.mass), jnp.asarray(lk.com_distance), jnp.asarray(lk.com_angle)
    per_link = jnp.stack([m, m * r * jnp.cos(sig), m * r * jnp.sin(sig), lk.inertia_zz + m * r * r], axis=-1)
    return per_link.reshape(per_link.shape[:-2] + (N_INERTIAL,))


def _planar_links(pi):
    """Mass, com_distance, com_angle and inertia_zz ``(3,)`` each from ``pi`` ``(12,)``."""
    pi = jnp.asarray(pi).reshape(3, 4)
    m, mx, my, inertia_o = pi[:, 0], pi[:, 1], pi[:, 2], pi[:, 3]
    first2 = mx * mx + my * my
    return m, jnp.sqrt(first2) / m, jnp.arctan2(my, mx), inertia_o - first2 / m


def machine_with_inertial(machine: Machine, pi) -> Machine:
    """``machine`` with the planar inertial parameters ``pi`` ``(12,)``.

    The exact inverse of :func:`inertial_vector`: ``mass = m``,
    ``com_distance = |(m x, m y)| / m``, ``com_angle = atan2(m y, m x)``,
    ``inertia_zz = I - |(m x, m y)|^2 / m``. The 3-D moments ``inertia_xx``
    and ``inertia_yy`` (unused by the digging model) keep their ratios to
    ``inertia_zz``, so that a physical machine stays one (triangle
    inequality) when saved. Masses must be positive; the result is not
    validated (``exdyn_jax.machine.validate_machine`` does that).
    """
    lk = machine.links
    mass, dist, angle, izz = _planar_links(pi)
    ratio = izz / lk.inertia_zz
    links = dataclasses.replace(
        lk, mass=mass, com_distance=dist, com_angle=angle, inertia_zz=izz,
        inertia_xx=lk.inertia_xx * ratio, inertia_yy=lk.inertia_yy * ratio,
    )
    return dataclasses.replace(machine, links=links)


def _with_rigid_body_parameters(machine: Machine, theta18) -> Machine:
    """The machine the torque function of the regressor is differentiated
    through: planar inertial parameters and friction from ``theta18`` ``(18,)``
    (the 3-D moments are left alone: the digging model does not read them)."""
    mass, dist, angle, izz = _planar_links(theta18[:N_INERTIAL])
    links = dataclasses.replace(machine.links, mass=mass, com_distance=dist, com_angle=angle, inertia_zz=izz)
    friction = dataclasses.replace(
        machine.friction, viscous=theta18[N_INERTIAL:N_INERTIAL + 3], coulomb=theta18[N_INERTIAL + 3:N_INERTIAL + 6]
    )
    return dataclasses.replace(machine, links=links, friction=friction)


def parameter_vector(machine: Machine, soil: AlekseevaSoil | None = None) -> np.ndarray:
    """``theta`` ``(21,)`` of a machine and (optionally) an Alekseeva soil.

    The soil entries are :func:`exdyn_jax.soil.identifiable_products` of
    ``soil`` (zero without one). Returns a float64 numpy array (SI units).
    """
    fr = machine.friction
    parts = [np.asarray(inertial_vector(machine), np.float64), np.asarray(fr.viscous, np.float64), np.asarray(fr.coulomb, np.float64)]
    if soil is None:
        parts.append(np.zeros(N_SOIL))
    else:
        _check_soil(soil)
        k = [np.asarray(v, np.float64) for v in (soil.k_p * soil.k_s, soil.k_p * soil.mu * soil.N, soil.k_p * soil.eps)]
        if any(v.shape != () for v in k):
            raise ValueError("parameter_vector: soil constants k_p, k_s, mu, N, eps must be scalars (one soil)")
        parts.append(np.stack(k))
    return np.concatenate(parts)


def machine_with_parameters(machine: Machine, theta) -> Machine:
    """``machine`` with the inertial and friction entries of ``theta`` ``(21,)``
    (or ``(18,)``): :func:`machine_with_inertial` plus the friction coefficients.
    The soil entries, if any, are ignored (see :func:`soil_with_products`)."""
    theta = jnp.asarray(theta)
    out = machine_with_inertial(machine, theta[INERTIAL])
    friction = dataclasses.replace(out.friction, viscous=theta[N_INERTIAL:N_INERTIAL + 3], coulomb=theta[N_INERTIAL + 3:N_INERTIAL + 6])
    return dataclasses.replace(out, friction=friction)


def soil_with_products(soil: AlekseevaSoil, products) -> AlekseevaSoil:
    """An Alekseeva soil with the geometry of ``soil`` whose identifiable
    products are ``products`` ``(3,)`` = (k_p k_s, k_p mu N, k_p eps): it sets
    ``k_p = 1``, ``N = 1`` (the factors cannot be told apart)."""
    p = jnp.asarray(products)
    one = jnp.ones_like(p[0])
    return dataclasses.replace(soil, k_p=one, k_s=p[0], mu=p[1], N=one, eps=p[2])


# ----------------------------------------------------------------------------- the regressor

# Point at which the inertial and friction Jacobian is taken. The torque is
# exactly linear in these parameters, so any point gives the same matrix; a
# fixed one (unit mass, first moment of norm 1, positive friction) keeps the
# map to (mass, com_distance, com_angle) smooth whatever the user's machine is
# (a centre of mass on the joint would put atan2 at its singular point).
_THETA_REF = np.concatenate([np.tile([1.0, 0.6, 0.8, 2.0], 3), np.ones(N_FRICTION)])


def _check_soil(soil) -> None:
    if not isinstance(soil, AlekseevaSoil):
        raise TypeError(
            f"soil: the regressor is linear only in the Alekseeva constants (eq. 86); got a "
            f"{soil_model_name(soil)} soil ({type(soil).__name__})"
        )


def _check_soil_inputs(soil, contact, cut_length, where: str) -> None:
    if soil is None:
        return
    _check_soil(soil)
    if contact is None:
        raise ValueError(f"{where}: contact is required with a soil (the ground line and contact settings are taken as known)")
    if not isinstance(contact, SoilContact):
        raise TypeError(f"{where}: contact must be a SoilContact, got {type(contact).__name__}")
    if contact.payload:
        raise ValueError(
            f"{where}: contact.payload=True is not supported: the soil's mass at the bucket's centre of mass "
            "is not linear in the parameters"
        )
    if cut_length is None:
        raise ValueError(f"{where}: cut_length is required with a soil (the cut length sum(dx) of every sample, m)")


def _rigid_body_torque(machine: Machine, theta18, q, qd, qdd):
    return inverse_dynamics(_with_rigid_body_parameters(machine, theta18), q, qd, qdd)


def _soil_columns(machine: Machine, soil: AlekseevaSoil, contact: SoilContact, q, qd, cut_length):
    """``(3, 3)``: joint torques per unit (k_p k_s, k_p mu N, k_p eps), as the
    rams must supply them (``-J_tip^T dF_tip/dp``)."""
    pos, vel = tip_position(machine, q), tip_velocity(machine, q, qd)

    def force(products):
        return tip_force(soil_with_products(soil, products), contact, pos, vel, cut_length)

    d_force = jax.jacfwd(force)(jnp.ones(N_SOIL, jnp.result_type(q)))  # (2, 3); exact: force is linear
    return -tip_jacobian(machine, q).T @ d_force


def _regressor_one(machine: Machine, q, qd, qdd, soil, contact, cut_length):
    q, qd, qdd = jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)
    theta_ref = jnp.asarray(_THETA_REF, jnp.result_type(q, float))
    rigid = jax.jacfwd(_rigid_body_torque, argnums=1)(machine, theta_ref, q, qd, qdd)  # (3, 18)
    if soil is None:
        soil_cols = jnp.zeros((3, N_SOIL), rigid.dtype)
    else:
        soil_cols = _soil_columns(machine, soil, contact, q, qd, cut_length)
    return jnp.concatenate([rigid, soil_cols.astype(rigid.dtype)], axis=1)


def regressor(machine: Machine, q, qd, qdd, *, soil: AlekseevaSoil | None = None, contact: SoilContact | None = None, cut_length=None):
    """The dynamic regressor at one sample, ``(3, 21)``.

    ``regressor(...) @ theta`` equals ``inverse_dynamics(machine_theta, q, qd,
    qdd, f_tip=F_tip)``: the joint torques ``Gamma F_ram`` the rams must supply,
    with the soil force eq. (86) of the soil whose products are ``theta[18:]``
    (N m). Only the kinematics, gravity and friction velocity scale of
    ``machine`` and the geometry of ``soil`` enter ``Y``.

    Args:
        machine: the machine (its inertial and friction values are not used).
        q, qd, qdd: ``(3,)`` rad, rad/s, rad/s^2.
        soil: an :class:`~exdyn_jax.soil.AlekseevaSoil` (its b, h, V_b and
            direction_offset), or ``None`` (free air: the soil columns are zero).
        contact: the :class:`~exdyn_jax.soil.SoilContact`; required with a soil.
        cut_length: ``sum(dx)`` at this sample, m; required with a soil.
    """
    _check_soil_inputs(soil, contact, cut_length, "regressor")
    return _regressor_one(machine, q, qd, qdd, soil, contact, None if soil is None else jnp.asarray(cut_length))


def _per_sample_axes(tree, n: int, name: str):
    """vmap axes of a pytree whose leaves are scalars (shared) or ``(n,)`` (per sample)."""

    def axis(leaf):
        shape = jnp.shape(leaf)
        if shape == ():
            return None
        if shape == (n,):
            return 0
        raise ValueError(f"{name}: each leaf must be a scalar or have one value per sample ({n},), got shape {shape}")

    return jax.tree_util.tree_map(axis, tree)


@jax.jit
def _regressor_batch(machine, part):
    """``part``: ``(q, qd, qdd, soil, contact, cut_length)``, every leaf per
    sample (soil, contact and cut length all None in free air)."""
    return jax.vmap(_regressor_one, in_axes=(None, 0, 0, 0, 0, 0, 0))(machine, *part)


def _as_samples(x, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = "(N, 3)" if n is None else f"({n}, 3)"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        i, j = bad[0]
        raise ValueError(f"{name}[{i}, {j}]: must be finite, got {a[i, j]}")
    return a


def regressor_batch(machine: Machine, q, qd, qdd, *, soil: AlekseevaSoil | None = None, contact: SoilContact | None = None, cut_length=None):
    """The regressor of ``N`` samples, ``(N, 3, 21)`` numpy (vmapped and
    jit-compiled, in chunks of :data:`identification.sample_chunks.SAMPLE_CHUNK`
    samples: one compilation for every ``N``).

    Args:
        q, qd, qdd: ``(N, 3)`` rad, rad/s, rad/s^2.
        soil, contact: as for :func:`regressor`. Each leaf is either a scalar
            (shared by all samples) or ``(N,)`` (one value per sample, e.g.
            several digs with different slice thickness ``h`` or ground lines
            concatenated).
        cut_length: ``(N,)`` cut length of each sample, m (with a soil).

    Errors name the argument (and the first bad sample) for wrong shapes or
    non-finite values.
    """
    _check_soil_inputs(soil, contact, cut_length, "regressor_batch")
    q = _as_samples(q, "q")
    n = q.shape[0]
    qd, qdd = _as_samples(qd, "qd", n), _as_samples(qdd, "qdd", n)
    cut = None
    if soil is not None:
        cut = np.asarray(cut_length, dtype=np.float64)
        if cut.shape != (n,):
            raise ValueError(f"cut_length: expected shape ({n},), got {cut.shape}")
        bad = np.flatnonzero(~np.isfinite(cut) | (cut < 0))
        if bad.size:
            raise ValueError(f"cut_length[{bad[0]}]: must be finite and >= 0, got {cut[bad[0]]}")
        _per_sample_axes(soil, n, "soil")  # the errors, before any work
        _per_sample_axes(contact, n, "contact")
        # every leaf per sample: one program whether a value is shared or not
        soil, contact = per_sample_leaves(soil, n), per_sample_leaves(contact, n)
    dtype = jnp.result_type(float)
    a = lambda x: None if x is None else np.asarray(x, dtype)
    # one compilation for every number of samples
    return in_chunks(_regressor_batch, machine, (a(q), a(qd), a(qdd), soil, contact, a(cut)), n)


def stacked_regressor(machine: Machine, q, qd, qdd, *, soil=None, contact=None, cut_length=None) -> np.ndarray:
    """:func:`regressor_batch` stacked sample-major into ``(3 N, 21)`` (numpy):
    row ``3 k + j`` is joint j of sample k, matching ``tau.reshape(-1)`` for
    torques ``tau`` ``(N, 3)``."""
    y = np.asarray(regressor_batch(machine, q, qd, qdd, soil=soil, contact=contact, cut_length=cut_length))
    return y.reshape(-1, N_PARAMETERS)


def cut_length_from_motion(machine: Machine, contact: SoilContact, t, q, qd, cut0: float = 0.0) -> np.ndarray:
    """Cut length ``sum(dx)`` ``(N,)`` (m) along a recorded motion.

    Integrates :func:`exdyn_jax.soil.cut_length_rate` (engagement times the
    edge's horizontal speed) by the trapezoidal rule over the samples, from
    ``cut0`` at ``t[0]``. Logs do not carry the cut length; this is what the
    regressor needs for them. It is second-order accurate in the sample period
    (the simulator integrates the same rate by RK4 between samples, so use the
    simulator's own cut length when testing for exactness).
    """
    t = np.asarray(t, dtype=np.float64)
    q = _as_samples(q, "q")
    qd = _as_samples(qd, "qd", q.shape[0])
    if t.shape != (q.shape[0],):
        raise ValueError(f"t: expected shape ({q.shape[0]},), got {t.shape}")
    pos = jax.vmap(lambda qq: tip_position(machine, qq))(jnp.asarray(q))
    vel = jax.vmap(lambda qq, vv: tip_velocity(machine, qq, vv))(jnp.asarray(q), jnp.asarray(qd))
    rate = np.asarray(cut_length_rate(contact, pos[:, 1], vel[:, 0]))
    steps = 0.5 * (rate[1:] + rate[:-1]) * np.diff(t)
    return cut0 + np.concatenate([[0.0], np.cumsum(steps)])


# ----------------------------------------------------------------------------- base parameters


@dataclasses.dataclass(frozen=True)
class BaseParameters:
    """The identifiable combinations of ``theta`` for a set of regressor rows.

    ``beta = theta[independent] + K @ theta[dependent]`` and
    ``Y @ theta = Y[:, independent] @ beta`` for every row of the regressor it
    was found from (``negligible`` columns do not change the torques at all).

    Attributes:
        names: ``(r,)`` each base parameter in words, e.g.
            ``"m2 x2 + 5.16 m3 + 5.16 m4"`` (coefficients in SI units).
        independent: ``(r,)`` indices into ``theta`` of the columns kept.
        dependent: ``(d,)`` indices of the columns folded into the kept ones.
        negligible: indices of the columns with no effect on the torques
            (zero to rounding, after scaling by the parameter's magnitude).
        K: ``(r, d)`` fold-in coefficients.
        rank: the rank of the column-scaled regressor from its singular
            values (equals ``r`` unless the tolerance sits in a gap).
        parameter_names: the names of the entries of ``theta``.
    """

    names: tuple[str, ...]
    independent: tuple[int, ...]
    dependent: tuple[int, ...]
    negligible: tuple[int, ...]
    K: np.ndarray
    rank: int
    parameter_names: tuple[str, ...] = PARAMETER_NAMES

    @property
    def count(self) -> int:
        """Number of base parameters ``r``."""
        return len(self.independent)

    def matrix(self) -> np.ndarray:
        """``(r, P)`` matrix ``B`` with ``beta = B @ theta``."""
        B = np.zeros((self.count, len(self.parameter_names)))
        B[np.arange(self.count), list(self.independent)] = 1.0
        if self.dependent:
            B[:, list(self.dependent)] = self.K
        return B

    def project(self, theta) -> np.ndarray:
        """Base parameters ``beta`` ``(r,)`` of a full parameter vector ``theta`` ``(P,)``."""
        return self.matrix() @ np.asarray(theta, dtype=np.float64)

    def base_columns(self, Y) -> np.ndarray:
        """The base regressor ``Y[..., independent]`` of a full regressor ``(..., P)``."""
        return np.asarray(Y)[..., list(self.independent)]

    def folded_into(self, index: int) -> tuple[str, ...]:
        """Names of the base parameters a dependent column ``index`` enters."""
        if index not in self.dependent:
            return ()
        col = self.K[:, self.dependent.index(index)]
        return tuple(self.names[i] for i in np.flatnonzero(col != 0.0))


def _format_combination(lead: str, terms: Sequence[tuple[float, str]]) -> str:
    text = lead
    for coef, name in terms:
        sign = "-" if coef < 0 else "+"
        mag = abs(coef)
        text += f" {sign} {name}" if mag == 1.0 else f" {sign} {mag:.6g} {name}"
    return text


def find_base_parameters(
    Y,
    *,
    magnitudes=None,
    names: Sequence[str] = PARAMETER_NAMES,
    order: Sequence[int] | None = PREFERRED_ORDER,
    rtol: float = 1e-8,
    negligible_rtol: float = 1e-10,
) -> BaseParameters:
    """Base parameters of a stacked regressor (numpy).

    Steps: (1) a column is *small* when its norm times the parameter's
    magnitude is below ``negligible_rtol`` times the largest such product (it
    cannot move the torques); (2) the other columns are scaled to unit norm and
    factorised by QR in ``order``: a column whose distance to the span of the
    columns before it (``|R_jj|``) is below ``rtol`` is *dependent*; (3) a
    small column that lies in the span of the kept ones (to ``rtol``, unit
    scaled) is dependent too, the other small ones are *negligible*; (4) the
    fold-in coefficients ``K`` solve ``Y_dep = Y_indep K`` by least squares
    (coefficients below ``rtol`` in scaled units are set to zero); (5) the rank
    of the non-small columns is cross-checked by the singular values
    (``s > rtol s_max``).

    Args:
        Y: ``(M, P)`` stacked regressor (or ``(N, 3, P)``).
        magnitudes: ``(P,)`` typical size of each parameter (e.g. the absolute
            values of a nominal ``theta``); zeros and the default count as 1 in
            SI units. Only the negligibility test uses it: the columns are in
            different units, so their norms compare only after scaling.
        names: the names of the ``P`` parameters.
        order: preference order of the columns (a permutation of ``range(P)``);
            ``None`` keeps ``0..P-1``. :data:`PREFERRED_ORDER` yields the
            classical regrouping (masses folded into inboard links).
        rtol: dependency and rank tolerance on the unit-scaled columns.
        negligible_rtol: see step (1).
    """
    Y = np.asarray(Y, dtype=np.float64)
    if Y.ndim == 3:
        Y = Y.reshape(-1, Y.shape[-1])
    if Y.ndim != 2:
        raise ValueError(f"Y: expected a (M, P) or (N, 3, P) regressor, got shape {Y.shape}")
    P = Y.shape[1]
    names = tuple(names)
    if len(names) != P:
        raise ValueError(f"names: {len(names)} names for {P} columns")
    order = tuple(range(P)) if order is None else tuple(int(i) for i in order)
    if sorted(order) != list(range(P)):
        raise ValueError(f"order: must be a permutation of 0..{P - 1}, got {order}")
    mag = np.ones(P) if magnitudes is None else np.abs(np.asarray(magnitudes, dtype=np.float64))
    if mag.shape != (P,):
        raise ValueError(f"magnitudes: expected shape ({P},), got {mag.shape}")
    mag = np.where(mag > 0, mag, 1.0)
    if Y.shape[0] > P:
        # everything below depends on Y only through Y^T Y: work on its R factor
        Y = np.linalg.qr(Y, mode="r")
    norms = np.linalg.norm(Y, axis=0)
    effect = norms * mag
    top = effect.max() if P else 0.0
    small = [j for j in range(P) if not effect[j] > negligible_rtol * top]
    cand = [j for j in order if j not in small]
    if not cand:
        return BaseParameters((), (), (), tuple(small), np.zeros((0, 0)), 0, names)
    Ys = Y[:, cand] / norms[cand]
    R = np.linalg.qr(Ys, mode="r")
    diag = np.abs(np.diag(R))
    keep = [c for c, d in zip(cand, diag) if d > rtol]
    drop = [c for c, d in zip(cand, diag) if not d > rtol]
    # A small column that is proportional to a combination of kept ones is
    # folded, not dropped: its parameter may be far larger than its magnitude
    # says (a nominal k_p mu N of 0.1 N against 800 N in the ground).
    unit = lambda cols: Y[:, cols] / norms[cols]
    nonzero = [j for j in small if norms[j] > 0]
    if nonzero:
        fit = np.linalg.lstsq(unit(keep), unit(nonzero), rcond=None)[0]
        miss = np.linalg.norm(unit(nonzero) - unit(keep) @ fit, axis=0)
        drop += [j for j, m in zip(nonzero, miss) if m <= rtol]
    negligible = tuple(j for j in small if j not in drop)
    K = np.zeros((len(keep), len(drop)))
    if drop:
        Ks = np.linalg.lstsq(unit(keep), unit(drop), rcond=None)[0]
        Ks[np.abs(Ks) < rtol] = 0.0
        K = Ks * norms[drop][None, :] / norms[keep][:, None]
    sv = np.linalg.svd(Ys, compute_uv=False)
    rank = int(np.sum(sv > rtol * sv[0]))
    # present the kept columns in theta order (inertial, friction, soil)
    perm = np.argsort(keep)
    keep = [keep[i] for i in perm]
    K = K[perm]
    base_names = tuple(
        _format_combination(names[c], [(K[i, k], names[d]) for k, d in enumerate(drop) if K[i, k] != 0.0])
        for i, c in enumerate(keep)
    )
    return BaseParameters(base_names, tuple(keep), tuple(drop), tuple(sorted(negligible)), K, rank, names)


def random_states(machine: Machine, n: int, *, seed: int = 0, soil: AlekseevaSoil | None = None):
    """Random samples ``(q, qd, qdd, cut_length)`` for structural analysis.

    ``q`` uniform within the joint limits (the bucket edge then lies above and
    below the default ground line), ``qd`` uniform in +-1 rad/s, ``qdd`` in
    +-3 rad/s^2; with a soil, the cut length uniform from 0 to 1.5 times the
    length that fills the bucket. Returns numpy arrays ``(n, 3)`` three times
    and ``(n,)`` (``None`` without a soil).
    """
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(machine.joints.lower, np.float64), np.asarray(machine.joints.upper, np.float64)
    q = lo + (hi - lo) * rng.random((n, 3))
    qd = rng.uniform(-1.0, 1.0, (n, 3))
    qdd = rng.uniform(-3.0, 3.0, (n, 3))
    if soil is None:
        return q, qd, qdd, None
    full = float(np.asarray(soil.V_b) / (np.asarray(soil.b) * np.asarray(soil.h)))
    return q, qd, qdd, rng.uniform(0.0, 1.5 * full, n)


def structural_base_parameters(
    machine: Machine,
    *,
    soil: AlekseevaSoil | None = None,
    contact: SoilContact | None = None,
    n_samples: int = 300,
    seed: int = 0,
    rtol: float = 1e-8,
) -> BaseParameters:
    """Base parameters of the model itself: :func:`find_base_parameters` of the
    regressor over :func:`random_states` (generic states excite every direction
    the model has), with the magnitudes of ``parameter_vector(machine, soil)``.

    Without a soil the three soil products are negligible (their columns are
    zero). With one soil (one slice ``b h``) ``k_p mu N`` folds into ``k_p
    k_s`` as ``k_p k_s + k_p mu N / (b h)``.
    """
    q, qd, qdd, cut = random_states(machine, n_samples, seed=seed, soil=soil)
    Y = stacked_regressor(machine, q, qd, qdd, soil=soil, contact=contact, cut_length=cut)
    mags = parameter_vector(machine, soil)
    return find_base_parameters(Y, magnitudes=mags, rtol=rtol)


__all__ = [
    "FRICTION_NAMES",
    "INERTIAL_NAMES",
    "N_PARAMETERS",
    "PARAMETER_NAMES",
    "PARAMETER_UNITS",
    "PREFERRED_ORDER",
    "SOIL_NAMES",
    "BaseParameters",
    "TooFewEquations",
    "cut_length_from_motion",
    "find_base_parameters",
    "inertial_vector",
    "machine_with_inertial",
    "machine_with_parameters",
    "parameter_names",
    "parameter_vector",
    "random_states",
    "regressor",
    "regressor_batch",
    "soil_with_products",
    "stacked_regressor",
    "structural_base_parameters",
]
