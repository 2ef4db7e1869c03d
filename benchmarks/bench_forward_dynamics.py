"""Forward-dynamics throughput on this CPU: exdyn-jax against Pinocchio's C++ ABA.

What is timed (``qdd = FD(q, qd, tau)``, friction included, one state and a batch):

* ``dynamics.forward_dynamics``: the digging model (3 joints) as the package
  ships it, ``jit`` for one state and ``jit(vmap)`` over ``(B, 3)`` rows;
* ``full_model.full_forward_dynamics``: the full four-joint model, likewise;
* ``fd_scalar``: the package's own kernel ``dynamics.forward_dynamics_scalar``
  called on joint-major ``(3, B)`` arrays without ``vmap``, as it is and with the
  two changes proposed for ``kinematics.chain_geometry`` (a shared-reduction
  polynomial sincos, :func:`poly_sincos`, and a fusion barrier after the
  trigonometry, :func:`runtime_identity`);
* ``proto``: :func:`fast_digging_forward_dynamics`, a self-contained prototype
  of the same ideas (kept so the benchmark survives changes to the package's
  internals; it replaces the ``fd_scalar`` rows when those kernels are absent);
* Pinocchio 4 ``pin.abaInParallel(num_threads, pin.ModelPool(model, n), q, v, tau, a)``
  on the same chains and batch with 1 and 2 threads, and one ``pin.aba`` called
  from Python. Its ABA has no joint friction, so the friction torque is
  subtracted from ``tau`` beforehand, outside the timing.

Compile time (``jax.jit(f).lower(...).compile()``, tracing included) is reported
apart from run time. Run time: every row is timed in ``--repeats`` interleaved
rounds of blocks of calls, each call ended by ``block_until_ready``; the table
gives the median block and the best one. ``rel.err`` checks each row against the
float64 ``jit(vmap)`` of its model. ``--devices 2`` splits the batch over two XLA
host devices (``--xla_force_host_platform_device_count=2``) with ``shard_map``.

Usage::

    python benchmarks/bench_forward_dynamics.py [--devices 2] [--batch 4096] [--repeats 9]

The machine drifts by tens of per cent between runs (and more when other jobs
share the two cores: the load average is printed): compare rows of one run.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable


def _parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--devices", type=int, default=1, help="XLA host devices to shard the batch over (1 or 2)")
    p.add_argument("--batch", type=int, default=4096, help="batch size (states per call)")
    p.add_argument("--repeats", type=int, default=9, help="interleaved timing rounds (median and best reported)")
    p.add_argument("--dtypes", default="float64,float32", help="comma-separated dtypes")
    p.add_argument("--no-pinocchio", action="store_true", help="skip the Pinocchio rows")
    p.add_argument("--no-profile", action="store_true", help="skip the HLO op counts")
    return p.parse_args(argv)


# parsed before jax is imported: XLA_FLAGS must be set before jax creates its CPU client
ARGS = _parse_args() if __name__ == "__main__" else _parse_args([])
if ARGS.devices > 1:
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
    ).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec as P  # noqa: E402

jax.config.update("jax_enable_x64", True)

from exdyn_jax import dynamics, kinematics  # noqa: E402
from exdyn_jax.full_model import full_forward_dynamics, full_friction_torques  # noqa: E402
from exdyn_jax.kinematics import dh_parameters  # noqa: E402
from exdyn_jax.machine import Machine, koivo1996  # noqa: E402


# ============================================================================= prototype


# Cody-Waite split of pi/2 and the fdlibm kernel coefficients of sin and cos on
# [-pi/4, pi/4] (|error| < 1 ulp there).
_PIO2_HI = 1.57079632673412561417e00
_PIO2_LO = 6.07710050650619224932e-11
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def poly_sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin x, cos x)`` from one shared range reduction and two short polynomials.

    XLA:CPU evaluates ``sin`` and ``cos`` separately with a long generic
    reduction each; here the quadrant ``n = round(2x/pi)`` and the reduced
    argument are shared, then fdlibm's kernels (degree 13 / 14) and a quadrant
    swap. Accurate to ~1 ulp for ``|x| < 1e5`` rad (float64), plenty for joint
    angles; not a general-purpose replacement.
    """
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


def runtime_identity(flag: jax.Array, tree: Any) -> Any:
    """An identity that XLA cannot see through: a fusion barrier on CPU.

    ``lax.cond`` on a run-time predicate (always true) whose branches are not
    pure pass-throughs (JAX forwards those and drops the cond). Every value
    crossing it is materialised once, so the fusions downstream read it instead
    of recomputing it (XLA:CPU duplicates shared subexpressions, sin/cos
    included, into every output fusion). Costs a few microseconds per call:
    use it for batches only.
    """
    return lax.cond(flag, lambda t: jax.tree_util.tree_map(lambda v: v + 0.0, t), lambda t: t, tree)


def fast_digging_forward_dynamics(machine: Machine, q, qd, tau, *, flag=None, sincos=poly_sincos):
    """Self-contained prototype of a fast digging-model forward dynamics (friction included).

    The same equation as :func:`exdyn_jax.dynamics.forward_dynamics`, to rounding,
    traced so that XLA:CPU has little to duplicate:

    1. one sin/cos pair per absolute link angle (3 pairs per state); the COM
       directions follow by angle addition with the constant ``cos/sin(sigma_i)``,
       and the mass matrix and the bias pass share them;
    2. scalars only and no ``vmap``: every op is elementwise, so ``q`` may carry
       any trailing batch shape (joint-major ``(3, B)`` is what vectorises best);
    3. mass-matrix column j is a Newton-Euler pass over links j..3 only (the unit
       acceleration is a trace-time constant: composite-rigid-body cost);
    4. Cholesky with three reciprocal pivots instead of nine divisions;
    5. optionally (``flag``, a run-time ``True``) a fusion barrier after the
       trigonometry, and a shared-reduction polynomial ``sincos``.

    Args:
        q, qd, tau: ``(3, ...)`` joint-major arrays (rad, rad/s, N m); joint i is ``q[i]``.
        flag: ``None`` or a run-time boolean ``True`` (enables :func:`runtime_identity`).
        sincos: ``x -> (sin x, cos x)``.

    Returns:
        ``(3, ...)`` joint accelerations, rad/s^2.
    """
    lk, fr = machine.links, machine.friction
    dt = q.dtype
    l, L = lk.length.astype(dt), lk.com_distance.astype(dt)
    mass, inertia = lk.mass.astype(dt), lk.inertia_zz.astype(dt)
    cs, ss = jnp.cos(lk.com_angle).astype(dt), jnp.sin(lk.com_angle).astype(dt)  # per machine, not per state
    phi = (q[0], q[0] + q[1], q[0] + q[1] + q[2])
    trig = [sincos(p) for p in phi]
    if flag is not None:
        trig = runtime_identity(flag, trig)
    r_link = [(l[i] * c, l[i] * s) for i, (s, c) in enumerate(trig)]  # O_{i-1} -> O_i
    r_com = [(L[i] * (c * cs[i] - s * ss[i]), L[i] * (s * cs[i] + c * ss[i])) for i, (s, c) in enumerate(trig)]

    def cross(a, b):
        return a[0] * b[1] - a[1] * b[0]

    # D[i][j], i >= j: torque at joint i for qdd = e_j, qd = 0, no gravity. Links
    # j..3 then turn with unit angular acceleration; links before j are at rest.
    D = [[None] * 3 for _ in range(3)]
    for j in range(3):
        a_j = (0.0, 0.0)  # acceleration of O_{i-1}
        a_com = {}
        for i in range(j, 3):
            a_com[i] = (a_j[0] - r_com[i][1], a_j[1] + r_com[i][0])  # alpha x r, alpha = 1
            a_j = (a_j[0] - r_link[i][1], a_j[1] + r_link[i][0])
        # n_i = I a_i + n_{i+1} + r_com x f_i + (r_link - r_com) x f_{i+1}
        #     = I a_i + n_{i+1} + r_com x F_i + r_link x f_{i+1}   (f_i = F_i + f_{i+1})
        f, n = (0.0, 0.0), 0.0
        for i in range(2, j - 1, -1):
            F = (mass[i] * a_com[i][0], mass[i] * a_com[i][1])
            n = inertia[i] + n + cross(r_com[i], F) + cross(r_link[i], f)
            f = (F[0] + f[0], F[1] + f[1])
            D[i][j] = n

    # bias C qd + G: qdd = 0, the base accelerates upward with g
    omega = (qd[0], qd[0] + qd[1], qd[0] + qd[1] + qd[2])
    a_j = (0.0, machine.gravity.astype(dt))
    a_com = []
    for i in range(3):
        w2 = omega[i] * omega[i]
        a_com.append((a_j[0] - w2 * r_com[i][0], a_j[1] - w2 * r_com[i][1]))
        a_j = (a_j[0] - w2 * r_link[i][0], a_j[1] - w2 * r_link[i][1])
    f, n = (0.0, 0.0), 0.0
    h = [None] * 3
    for i in (2, 1, 0):
        F = (mass[i] * a_com[i][0], mass[i] * a_com[i][1])
        n = n + cross(r_com[i], F) + cross(r_link[i], f)
        f = (F[0] + f[0], F[1] + f[1])
        h[i] = n

    visc, coul, eps = fr.viscous.astype(dt), fr.coulomb.astype(dt), fr.velocity_scale.astype(dt)
    b = [tau[i] - h[i] - visc[i] * qd[i] - coul[i] * jnp.tanh(qd[i] / eps) for i in range(3)]

    # unrolled Cholesky D = L L^T with reciprocal pivots
    l00 = jnp.sqrt(D[0][0])
    i00 = 1.0 / l00
    l10, l20 = D[1][0] * i00, D[2][0] * i00
    l11 = jnp.sqrt(D[1][1] - l10 * l10)
    i11 = 1.0 / l11
    l21 = (D[2][1] - l20 * l10) * i11
    i22 = 1.0 / jnp.sqrt(D[2][2] - l20 * l20 - l21 * l21)
    y0 = b[0] * i00
    y1 = (b[1] - l10 * y0) * i11
    y2 = (b[2] - l20 * y0 - l21 * y1) * i22
    x2 = y2 * i22
    x1 = (y1 - l21 * x2) * i11
    x0 = (y0 - l10 * x1 - l20 * x2) * i00
    return jnp.stack([x0, x1, x2])


HAVE_SCALAR_KERNELS = hasattr(dynamics, "forward_dynamics_scalar") and hasattr(kinematics, "ChainGeometry")


def package_scalar_forward_dynamics(machine: Machine, q, qd, tau, *, flag=None, sincos=None):
    """The package's own scalar kernel ``dynamics.forward_dynamics_scalar`` on
    joint-major ``(3, ...)`` arrays, without ``vmap``.

    With ``sincos`` and/or ``flag`` the :class:`kinematics.ChainGeometry` is built
    here as ``kinematics.chain_geometry`` does, but with that trigonometry and a
    fusion barrier after it: exactly the change proposed for ``chain_geometry``.
    """
    if sincos is None and flag is None:
        geo = kinematics.chain_geometry(machine, q[0], q[1], q[2])
    else:
        lk = machine.links
        phi = (q[0], q[0] + q[1], q[0] + q[1] + q[2])
        trig = [(sincos or (lambda x: (jnp.sin(x), jnp.cos(x))))(p) for p in phi]
        if flag is not None:
            trig = runtime_identity(flag, trig)
        s, c = tuple(t[0] for t in trig), tuple(t[1] for t in trig)
        cs, ss = jnp.cos(lk.com_angle), jnp.sin(lk.com_angle)
        zero = jnp.zeros_like(q[0])
        joints, coms = [(zero, zero)], []
        for i in range(3):
            x0, z0 = joints[-1]
            r = lk.com_distance[i]
            coms.append((x0 + r * (c[i] * cs[i] - s[i] * ss[i]), z0 + r * (s[i] * cs[i] + c[i] * ss[i])))
            joints.append((x0 + lk.length[i] * c[i], z0 + lk.length[i] * s[i]))
        geo = kinematics.ChainGeometry(c, s, tuple(joints), tuple(coms))
    return jnp.stack(dynamics.forward_dynamics_scalar(machine, geo, (qd[0], qd[1], qd[2]), (tau[0], tau[1], tau[2])))


# ============================================================================= timing


@dataclass
class Row:
    """One benchmarked implementation: what it is, its compile time and a zero-argument
    ``call`` that runs it once to completion (``block_until_ready`` included)."""

    model: str
    impl: str
    dtype: str
    device: str
    batch: int
    compile_s: float | None
    call: Callable[[], Any]
    err: float | None = None
    block_s: list[float] = field(default_factory=list)  # seconds per call, one entry per timed block

    def line(self) -> str:
        comp = f"{self.compile_s:8.2f}" if self.compile_s is not None else "       -"
        err = f"{self.err:9.1e}" if self.err is not None else "        -"
        med, best = statistics.median(self.block_s), min(self.block_s)
        return (
            f"{self.model:8s} {self.impl:34s} {self.dtype:8s} {self.device:18s} {self.batch:6d} {comp} "
            f"{med * 1e6:10.1f} {self.batch / med:11.4g} {med / self.batch * 1e9:9.1f} "
            f"{best / self.batch * 1e9:9.1f} {err}"
        )


HEADER = (
    f"{'model':8s} {'implementation':34s} {'dtype':8s} {'device':18s} {'batch':>6s} {'compile':>8s} "
    f"{'call':>10s} {'states/s':>11s} {'ns/state':>9s} {'ns/state':>9s} {'rel.err':>9s}\n"
    f"{'':78s}{'[s]':>8s} {'[us]':>10s} {'(median)':>11s} {'(median)':>9s} {'(best)':>9s}"
)


def run_rounds(rows: list[Row], *, repeats: int, min_block_s: float = 0.02) -> None:
    """Time every row in ``repeats`` interleaved rounds (one block of calls per row
    per round), so that load from other processes hits all rows alike."""
    inner = []
    for r in rows:
        r.call()  # warm up (first-call allocations, thread pools)
        t0 = time.perf_counter()
        r.call()
        inner.append(max(1, int(min_block_s / max(time.perf_counter() - t0, 1e-7))))
    for _ in range(repeats):
        for r, n in zip(rows, inner):
            t0 = time.perf_counter()
            for _ in range(n):
                r.call()  # blocking on every call: the latency a caller sees
            r.block_s.append((time.perf_counter() - t0) / n)


def compile_jax(fn: Callable, args: tuple) -> tuple[float, Any, Callable[[], Any]]:
    """``(compile seconds, compiled, call)`` for ``jax.jit(fn)`` on ``args``; compile
    time is ``lower`` + ``compile`` (tracing included), measured apart from any run."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    return compile_s, compiled, lambda: jax.block_until_ready(compiled(*args))


def rel_err(a, b) -> float:
    """``max |a - b| / max |b|``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


# ============================================================================= states


def random_states(machine: Machine, batch: int, seed: int = 0):
    """Digging-model states ``(q, qd, tau)``, each ``(batch, 3)`` float64, and the swing
    columns ``(q1, qd1, tau1)``, each ``(batch,)``. Joints uniform in their limits,
    rates N(0, 1) rad/s, torques the gravity load plus N(0, 10 kN m)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    q = rng.uniform(lo, hi, (batch, 3))
    qd = rng.normal(0.0, 1.0, (batch, 3))
    G = np.asarray(jax.jit(jax.vmap(lambda x: dynamics.gravity_torques(machine, x)))(q))
    tau = G + rng.normal(0.0, 1e4, (batch, 3))
    swing = (rng.uniform(-np.pi, np.pi, batch), rng.normal(0.0, 0.5, batch), rng.normal(0.0, 2e4, batch))
    return q, qd, tau, swing


# ============================================================================= pinocchio


def pinocchio_chain(pin, machine: Machine, *, swing: bool):
    """The chain as a ``pin.Model``: 4 revolute-Z joints (``swing``) or the 3 digging
    joints with theta1 = 0 welded. Joint i's frame is DH frame i-1 turned by theta_i;
    body i sits in DH frame i = joint frame * ``Tx(a_i) Rx(alpha_i)``."""
    a, alpha = (np.asarray(x, np.float64) for x in dh_parameters(machine))
    lk, sw = machine.links, machine.swing

    def dh_link(i):
        ca, sa = np.cos(alpha[i]), np.sin(alpha[i])
        return pin.SE3(np.array([[1.0, 0, 0], [0, ca, -sa], [0, sa, ca]]), np.array([a[i], 0.0, 0.0]))

    masses = [float(sw.mass)] + [float(m) for m in np.asarray(lk.mass)]
    coms = [np.array([-a[0], 0.0, 0.0])] + [
        np.array([d * np.cos(s) - ai, d * np.sin(s), 0.0])
        for d, s, ai in zip(np.asarray(lk.com_distance), np.asarray(lk.com_angle), a[1:])
    ]
    inertias = [np.eye(3) * float(sw.inertia)] + [
        np.diag(v) for v in zip(np.asarray(lk.inertia_xx), np.asarray(lk.inertia_yy), np.asarray(lk.inertia_zz))
    ]
    model = pin.Model()
    parent = 0
    for i in range(0 if swing else 1, 4):
        placement = pin.SE3.Identity() if i == 0 else dh_link(i - 1)
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"theta{i + 1}")
        body = dh_link(i).act(pin.Inertia(masses[i], coms[i], inertias[i]))  # DH frame i -> joint frame i
        model.appendBodyToJoint(parent, body, pin.SE3.Identity())
    model.gravity.linear = np.array([0.0, 0.0, -float(machine.gravity)])
    return model


def pinocchio_rows(machine: Machine, model_name: str, states, ref) -> list[Row]:
    """Rows for ``pin.abaInParallel`` (1 and 2 threads) and one ``pin.aba`` from Python.

    ``states = (q, qd, tau)``, each ``(batch, nv)``, with the friction torque
    already subtracted from ``tau`` (Pinocchio's ABA has no joint friction).
    """
    try:
        import pinocchio as pin
    except ImportError:
        print("# pinocchio not importable: Pinocchio rows skipped")
        return []
    model = pinocchio_chain(pin, machine, swing=model_name == "full")
    q, qd, tau = states
    batch = q.shape[0]
    # Eigen matrices are column-major: (nv, batch) Fortran-ordered arrays pass
    # without a copy inside the timed call
    qF, vF, tF = (np.asfortranarray(x.T) for x in (q, qd, tau))
    rows = []
    if hasattr(pin, "abaInParallel") and hasattr(pin, "ModelPool"):
        for threads in (1, 2):
            pool = pin.ModelPool(model, threads)
            aF = np.asfortranarray(np.zeros_like(qF))
            pin.abaInParallel(threads, pool, qF, vF, tF, aF)  # abaInParallel(num_threads, pool, q, v, tau, a)
            call = lambda threads=threads, pool=pool, aF=aF: pin.abaInParallel(threads, pool, qF, vF, tF, aF)
            rows.append(Row(model_name, f"pin.abaInParallel, {threads} thread", "float64",
                            f"cpu {threads} thread", batch, None, call, rel_err(aF.T, ref)))
    else:
        print("# pin.abaInParallel unavailable: falling back to a Python loop over pin.aba")
        data = model.createData()
        loop = lambda: [pin.aba(model, data, q[k], qd[k], tau[k]) for k in range(batch)]
        rows.append(Row(model_name, "pin.aba, Python loop", "float64", "cpu 1 thread", batch, None, loop,
                        rel_err(np.stack(loop()), ref)))
    data = model.createData()
    rows.append(Row(model_name, "pin.aba, one call from Python", "float64", "cpu 1 thread", 1, None,
                    lambda: pin.aba(model, data, q[0], qd[0], tau[0]),
                    rel_err(pin.aba(model, data, q[0], qd[0], tau[0]), ref[0])))
    return rows


# ============================================================================= profile


_TRANSCENDENTAL = ("sine", "cosine", "tanh", "sqrt", "rsqrt", "divide")


def hlo_counts(compiled) -> str:
    """Op counts of an optimised HLO module (ops inside fusions included)."""
    txt = compiled.as_text()
    counts = {op: len(re.findall(rf"= \S+ {op}\(", txt)) for op in _TRANSCENDENTAL}
    counts["fusions"] = len(re.findall(r" fusion\(", txt))
    counts["conditional"] = len(re.findall(r" conditional\(", txt))
    return " ".join(f"{k}={v}" for k, v in counts.items())


def jaxpr_counts(fn, *args) -> str:
    """sin/cos/tanh evaluations per state in the jaxpr of one state (ops weighted by size)."""
    jaxpr = str(jax.make_jaxpr(fn)(*args))
    out = []
    for op in ("sin", "cos", "tanh"):
        n = 0
        for dims in re.findall(rf":\w+\[([\d,]*)\] = {op} ", jaxpr):
            n += int(np.prod([int(d) for d in dims.split(",") if d])) if dims else 1
        out.append(f"{op}={n}")
    return " ".join(out)


# ============================================================================= main


def main() -> None:
    args = ARGS
    ndev = args.devices
    devices = jax.devices()
    if len(devices) < ndev:
        sys.exit(f"asked for {ndev} devices, jax has {len(devices)}")
    B = args.batch
    if B % ndev:
        sys.exit("--batch must be divisible by --devices")
    platform = devices[0].platform
    dev_single = f"{platform} x1"
    dev_batch = f"{platform} x{ndev}" + (" shard_map" if ndev > 1 else "")
    mesh = jax.make_mesh((ndev,), ("x",), devices=devices[:ndev])

    def shard(fn, in_specs, out_specs):
        """Run ``fn`` on each device's slice of the batch (identity for one device)."""
        if ndev == 1:
            return fn
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs)

    def put(x, spec):
        return jax.device_put(x, NamedSharding(mesh, spec)) if ndev > 1 else jax.device_put(x, devices[0])

    m64 = koivo1996()
    q, qd, tau, (q1, qd1, tau1) = random_states(m64, B)
    q4, qd4, tau4 = (np.concatenate([a[:, None], b], axis=1) for a, b in ((q1, q), (qd1, qd), (tau1, tau)))
    ref_dig = np.asarray(jax.jit(jax.vmap(lambda a, b, c: dynamics.forward_dynamics(m64, a, b, c)))(q, qd, tau))
    ref_full = np.asarray(jax.jit(jax.vmap(lambda a, b, c: full_forward_dynamics(m64, a, b, c)))(q4, qd4, tau4))

    print(f"# jax {jax.__version__}, {len(devices)} {platform} device(s), os.cpu_count()={os.cpu_count()}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    print("# load average at start (1, 5, 15 min): %.2f %.2f %.2f" % os.getloadavg())
    rows: list[Row] = []
    flag = jnp.asarray(True)
    xla = lambda x: (jnp.sin(x), jnp.cos(x))
    for dname in args.dtypes.split(","):
        dtype = jnp.dtype(dname)
        m = m64.astype(dtype)
        cast = lambda x: np.asarray(x, dtype)
        # ---- one state (latency of one jitted call, dispatch included)
        for model_name, impl, fn, xs, ref in (
            ("digging", "jit", lambda a, b, c: dynamics.forward_dynamics(m, a, b, c),
             (q[0], qd[0], tau[0]), ref_dig[0]),
            ("full", "jit", lambda a, b, c: full_forward_dynamics(m, a, b, c), (q4[0], qd4[0], tau4[0]), ref_full[0]),
        ):
            xs = tuple(jax.device_put(cast(x), devices[0]) for x in xs)
            c_s, compiled, call = compile_jax(fn, xs)
            rows.append(Row(model_name, impl, dname, dev_single, 1, c_s, call, rel_err(compiled(*xs), ref)))
        # ---- batch, the package API: jit(vmap) over (B, n) rows, sharded over devices
        for model_name, f1, xs, ref in (
            ("digging", lambda a, b, c: dynamics.forward_dynamics(m, a, b, c), (q, qd, tau), ref_dig),
            ("full", lambda a, b, c: full_forward_dynamics(m, a, b, c), (q4, qd4, tau4), ref_full),
        ):
            xs = tuple(put(cast(x), P("x")) for x in xs)
            c_s, compiled, call = compile_jax(shard(jax.vmap(f1), (P("x"),) * 3, P("x")), xs)
            rows.append(Row(model_name, "jit(vmap)", dname, dev_batch, B, c_s, call, rel_err(compiled(*xs), ref)))
        # ---- batch, joint-major (3, B) arrays and no vmap: the package's scalar
        # kernel as it is and with the proposed trigonometry, then the prototype
        xsT = tuple(put(cast(x.T), P(None, "x")) for x in (q, qd, tau))
        if HAVE_SCALAR_KERNELS:
            pk = package_scalar_forward_dynamics
            variants = [
                ("fd_scalar (3,B)", pk, dict(), False),
                ("fd_scalar (3,B) + barrier", pk, dict(), True),
                ("fd_scalar (3,B) + poly", pk, dict(sincos=poly_sincos), False),
                ("fd_scalar (3,B) + poly + barrier", pk, dict(sincos=poly_sincos), True),
                ("proto, poly sincos + barrier", fast_digging_forward_dynamics, dict(), True),
            ]
        else:
            variants = [
                ("proto, XLA sin/cos", fast_digging_forward_dynamics, dict(sincos=xla), False),
                ("proto, XLA sin/cos + barrier", fast_digging_forward_dynamics, dict(sincos=xla), True),
                ("proto, poly sincos", fast_digging_forward_dynamics, dict(), False),
                ("proto, poly sincos + barrier", fast_digging_forward_dynamics, dict(), True),
            ]
        for impl, kernel, kw, barrier in variants:
            if barrier:
                body = lambda fl, a, b, c, kernel=kernel, kw=kw: kernel(m, a, b, c, flag=fl, **kw)
                fn = shard(body, (P(),) + (P(None, "x"),) * 3, P(None, "x"))
                call_args = (put(flag, P()),) + xsT
            else:
                body = lambda a, b, c, kernel=kernel, kw=kw: kernel(m, a, b, c, **kw)
                fn = shard(body, (P(None, "x"),) * 3, P(None, "x"))
                call_args = xsT
            c_s, compiled, call = compile_jax(fn, call_args)
            rows.append(Row("digging", impl, dname, dev_batch, B, c_s, call,
                            rel_err(np.asarray(compiled(*call_args)).T, ref_dig)))
    if not HAVE_SCALAR_KERNELS:
        print("# dynamics.forward_dynamics_scalar / kinematics.ChainGeometry not found: fd_scalar rows skipped")

    if not args.no_pinocchio:
        B_dig = np.asarray(jax.vmap(lambda v: dynamics.friction_torques(m64, v))(qd))
        B_full = np.asarray(jax.vmap(lambda v: full_friction_torques(m64, v))(qd4))
        rows += pinocchio_rows(m64, "digging", (q, qd, tau - B_dig), ref_dig)
        rows += pinocchio_rows(m64, "full", (q4, qd4, tau4 - B_full), ref_full)

    run_rounds(rows, repeats=args.repeats)
    print(f"# {args.repeats} interleaved rounds; 'call' and 'states/s' from the median block")
    print("# rel.err: max |qdd - qdd_ref| / max |qdd_ref| against the float64 jit(vmap) of the same model")
    print(HEADER)
    for r in rows:
        print(r.line())
    print("# load average at end (1, 5, 15 min): %.2f %.2f %.2f" % os.getloadavg())
    if not args.no_profile:
        profile(m64, (q, qd, tau), (q4, qd4, tau4))


def profile(m64: Machine, dig_states, full_states) -> None:
    """Where the time goes: sin/cos/tanh in the jaxpr against the optimised HLO."""
    q, qd, tau = dig_states
    q4, qd4, tau4 = full_states
    B = q.shape[0]
    flag = jnp.asarray(True)
    xla = lambda x: (jnp.sin(x), jnp.cos(x))
    print(f"\n# profile (float64, one device, batch {B}): sin/cos/tanh per state in the jaxpr"
          " (machine constants included) and ops in the optimised HLO of the batch")
    f_dig = lambda a, b, c: dynamics.forward_dynamics(m64, a, b, c)
    f_full = lambda a, b, c: full_forward_dynamics(m64, a, b, c)
    f_proto = lambda a, b, c: fast_digging_forward_dynamics(m64, a, b, c, sincos=xla)
    f_proto_b = lambda fl, a, b, c: fast_digging_forward_dynamics(m64, a, b, c, flag=fl, sincos=xla)
    qT, qdT, tauT = q.T.copy(), qd.T.copy(), tau.T.copy()
    cases = [
        ("dynamics.forward_dynamics jit(vmap)", (f_dig, (q[0], qd[0], tau[0])), jax.vmap(f_dig), (q, qd, tau)),
        ("full_forward_dynamics jit(vmap)", (f_full, (q4[0], qd4[0], tau4[0])), jax.vmap(f_full), (q4, qd4, tau4)),
    ]
    if HAVE_SCALAR_KERNELS:
        f_pk = lambda a, b, c: package_scalar_forward_dynamics(m64, a, b, c)
        f_pk_b = lambda fl, a, b, c: package_scalar_forward_dynamics(m64, a, b, c, flag=fl)
        cases += [
            ("fd_scalar (3,B)", (f_pk, (q[0], qd[0], tau[0])), f_pk, (qT, qdT, tauT)),
            ("fd_scalar (3,B) + barrier", (f_pk_b, (flag, q[0], qd[0], tau[0])), f_pk_b, (flag, qT, qdT, tauT)),
        ]
    else:
        cases += [
            ("proto, XLA sin/cos", (f_proto, (q[0], qd[0], tau[0])), f_proto, (qT, qdT, tauT)),
            ("proto, XLA sin/cos + barrier", (f_proto_b, (flag, q[0], qd[0], tau[0])), f_proto_b,
             (flag, qT, qdT, tauT)),
        ]
    for name, one, batch_fn, xs in cases:
        compiled = jax.jit(batch_fn).lower(*xs).compile()
        per_state = compiled.cost_analysis().get("transcendentals", float("nan")) / B
        print(f"  {name:36s} jaxpr: {jaxpr_counts(one[0], *one[1])}")
        print(f"  {'':36s} HLO:   {hlo_counts(compiled)}  cost_analysis transcendentals/state={per_state:.0f}")


if __name__ == "__main__":
    main()
