"""Forward-dynamics throughput on this CPU: exdyn-jax against Pinocchio's C++ ABA.

What is timed (``qdd = FD(q, qd, tau)``, friction included, one state and a batch):

* ``dynamics.forward_dynamics``: the digging model (3 joints) as the package
  ships it, ``jit`` for one state and ``jit(vmap)`` over ``(B, 3)`` rows;
* ``full_model.full_forward_dynamics``: the full four-joint model, likewise;
* ``joint-major``: ``dynamics.forward_dynamics_joint_major`` on ``(3, B)``
  arrays without ``vmap``, without and with its fusion barrier after the
  trigonometry (``barrier=True`` passed at run time);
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
from jax.sharding import NamedSharding, PartitionSpec as P  # noqa: E402

jax.config.update("jax_enable_x64", True)

from exdyn_jax import dynamics  # noqa: E402
from exdyn_jax.full_model import full_forward_dynamics, full_friction_torques  # noqa: E402
from exdyn_jax.kinematics import dh_parameters  # noqa: E402
from exdyn_jax.machine import Machine, koivo1996  # noqa: E402


# ============================================================================= kernels


def joint_major(machine: Machine, q, qd, tau, *, flag=None):
    """The package's batched entry point on joint-major ``(3, B)`` arrays."""
    return dynamics.forward_dynamics_joint_major(machine, q, qd, tau, barrier=flag)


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
        # ---- batch, joint-major (3, B) arrays and no vmap, without and with the fusion barrier
        xsT = tuple(put(cast(x.T), P(None, "x")) for x in (q, qd, tau))
        for impl, barrier in (("joint-major (3,B)", False), ("joint-major (3,B) + barrier", True)):
            if barrier:
                body = lambda fl, a, b, c: joint_major(m, a, b, c, flag=fl)
                fn = shard(body, (P(),) + (P(None, "x"),) * 3, P(None, "x"))
                call_args = (put(flag, P()),) + xsT
            else:
                body = lambda a, b, c: joint_major(m, a, b, c)
                fn = shard(body, (P(None, "x"),) * 3, P(None, "x"))
                call_args = xsT
            c_s, compiled, call = compile_jax(fn, call_args)
            rows.append(Row("digging", impl, dname, dev_batch, B, c_s, call,
                            rel_err(np.asarray(compiled(*call_args)).T, ref_dig)))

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
    print(f"\n# profile (float64, one device, batch {B}): sin/cos/tanh per state in the jaxpr"
          " (machine constants included) and ops in the optimised HLO of the batch")
    f_dig = lambda a, b, c: dynamics.forward_dynamics(m64, a, b, c)
    f_full = lambda a, b, c: full_forward_dynamics(m64, a, b, c)
    f_jm = lambda a, b, c: joint_major(m64, a, b, c)
    f_jm_b = lambda fl, a, b, c: joint_major(m64, a, b, c, flag=fl)
    qT, qdT, tauT = q.T.copy(), qd.T.copy(), tau.T.copy()
    cases = [
        ("dynamics.forward_dynamics jit(vmap)", (f_dig, (q[0], qd[0], tau[0])), jax.vmap(f_dig), (q, qd, tau)),
        ("full_forward_dynamics jit(vmap)", (f_full, (q4[0], qd4[0], tau4[0])), jax.vmap(f_full), (q4, qd4, tau4)),
        ("joint-major (3,B)", (f_jm, (q[0], qd[0], tau[0])), f_jm, (qT, qdT, tauT)),
        ("joint-major (3,B) + barrier", (f_jm_b, (flag, q[0], qd[0], tau[0])), f_jm_b, (flag, qT, qdT, tauT)),
    ]
    for name, one, batch_fn, xs in cases:
        compiled = jax.jit(batch_fn).lower(*xs).compile()
        per_state = compiled.cost_analysis().get("transcendentals", float("nan")) / B
        print(f"  {name:36s} jaxpr: {jaxpr_counts(one[0], *one[1])}")
        print(f"  {'':36s} HLO:   {hlo_counts(compiled)}  cost_analysis transcendentals/state={per_state:.0f}")


if __name__ == "__main__":
    main()
