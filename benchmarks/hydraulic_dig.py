"""The paper's dig on the hydraulic drive next to the force model, in one run.

For the paper's scenario (machine ``koivo1996``, the paper's silty clay) with
the gains named by ``--gains`` (default: 10 % overshoot / 0.3 s settling, a
design the drive can follow; ``paper-acceleration`` for the printed gains) at
each ``--time-scale``, prints for both actuators: tracking MSE, the largest
edge errors, the spools' saturation time, the reliefs' open time, the lowest
pressure and the plan's feasibility; then, for the hydraulic 5 s dig,

* convergence: the same dig (time scales 1 and 4, each of ``--gains``) at
  half the default step (``hydraulics.SUBSTEPS`` sub-steps per 1 ms period,
  16) against the default, and the default against half of it, with steps
  ending at the spools' reversals, and the last without them: the largest
  change in ``q`` (rad) and in the pressures (relative to the larger of the
  pressure and 0.1 MPa, and to the supply pressure);
* speed: compile time and the compiled run's median of ``--repeats`` (float64
  and float32) for both actuators, and the ratio; the same for the gradient of
  the dig's tracking MSE with respect to the gains ``kp`` (float64);
* sweep: the unrecorded dig on the force model and on the drive with 1, 4
  and 16 RK4 sub-steps, and 16 without the step ends at spool reversals;
* batch: ``simulate_batch`` over ``--batch`` soils on both actuators, control
  steps per second.

    python benchmarks/hydraulic_dig.py --time-scale 1 2 4 6 --gains slow-second-order paper-acceleration

CPU, the process's default device; compile times include tracing.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from exdyn_jax.controller import second_order_gains  # noqa: E402
from exdyn_jax.dig_run import cast_scenario  # noqa: E402
from exdyn_jax.hydraulics import SUBSTEPS  # noqa: E402
from exdyn_jax.reference import scale_plan  # noqa: E402
from exdyn_jax.scenario import drive_feasibility, paper_scenario, plan_reference  # noqa: E402
from exdyn_jax.sim_options import SimOptions  # noqa: E402
from exdyn_jax.simulation import simulate  # noqa: E402


PUMP = {"shared": True}


def scenario_for(gains: str, time_scale: float):
    s = paper_scenario(second_order_gains(0.10, 0.3) if gains == "slow-second-order" else gains)
    h = dataclasses.replace(s.machine.hydraulics, flow_sharing=PUMP["shared"])
    return dataclasses.replace(s, machine=dataclasses.replace(s.machine, hydraulics=h),
                               plan=scale_plan(s.plan, time_scale))


def run(s, ref, actuator, substeps=None, record=True, crossings=True):
    options = None if substeps is None else SimOptions.single(substeps=substeps, spool_crossings=crossings)
    return jax.block_until_ready(simulate(s.machine, s.soil, s.contact, s.controller, ref, actuator=actuator,
                                          options=options, record=record))


def table(gains: str, scales):
    print(f"gains {gains}")
    print(f"{'scale':>5} {'actuator':>9} {'MSE rad^2':>10} {'edge x, z mm':>15} {'spool sat s':>18} {'relief s':>18} "
          f"{'min p MPa':>9} {'speed ratio':>18} {'force ratio':>18}")
    for ts in scales:
        s = scenario_for(gains, ts)
        ref = plan_reference(s)
        f = drive_feasibility(s, ref)
        for act in ("force", "hydraulic"):
            sm = run(s, ref, act, record=False).summary
            e = 1e3 * np.asarray(sm.max_tip_error)
            if sm.drive is None:
                extra = f"{'':>18} {'':>18} {'':>9} {'':>18} {'':>18}"
            else:
                d = sm.drive
                fmt = lambda x: " ".join(f"{v:5.2f}" for v in np.asarray(x))  # noqa: E731
                extra = (f"{fmt(d.spool_saturation_time):>18} {fmt(d.relief_time):>18} "
                         f"{1e-6 * float(np.min(d.min_pressure)):9.2f} {fmt(np.minimum(f.worst_speed_ratio, 99)):>18} "
                         f"{fmt(f.worst_force_ratio):>18}")
            print(f"{ts:5g} {act:>9} {float(sm.mse):10.3e} {e[0]:7.1f} {e[1]:7.1f} {extra}")


def convergence(gains: str, ts: float):
    """The default step against half of it, and RK4 without step ends at the spools' reversals."""
    s = scenario_for(gains, ts)
    ref = plan_reference(s)
    runs = {(n, c): run(s, ref, "hydraulic", n, crossings=c)
            for n, c in ((SUBSTEPS // 2, True), (SUBSTEPS, True), (2 * SUBSTEPS, True), (SUBSTEPS, False),
                         (2 * SUBSTEPS, False))}
    ps = float(s.machine.hydraulics.supply_pressure)
    for (n, c), (m, c2) in ((((SUBSTEPS // 2, True)), (SUBSTEPS, True)), ((SUBSTEPS, True), (2 * SUBSTEPS, True)),
                            ((SUBSTEPS, False), (2 * SUBSTEPS, False))):
        a, b = runs[(n, c)], runs[(m, c2)]
        dq = float(jnp.max(jnp.abs(a.q - b.q)))
        pairs = ((a.p_head, b.p_head), (a.p_rod, b.p_rod))
        dp = max(float(jnp.max(jnp.abs(x - y) / jnp.maximum(jnp.abs(y), 1e5))) for x, y in pairs)
        dps = max(float(jnp.max(jnp.abs(x - y))) for x, y in pairs) / ps
        print(f"{gains}, time scale {ts:g}, {n} -> {m} sub-steps per 1 ms, step ends at spool reversals "
              f"{'on' if c else 'off'}: max |dq| {dq:.2e} rad, max |dp| / max(|p|, 0.1 MPa) {dp:.2e}, "
              f"max |dp| / p_s {dps:.2e}")


def timed(fn, args, repeats: int):
    """``(compile s, median run s)`` of the jitted ``fn`` on ``args``."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return t_compile, statistics.median(runs)


def speed(gains: str, repeats: int):
    print(f"speed, the 5 s dig (time scale 1), {gains}; median of {repeats} compiled runs")
    base = scenario_for(gains, 1.0)
    for dtype in (np.float64, np.float32):
        s = cast_scenario(base, dtype)
        ref = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), plan_reference(base))
        times = {}
        for act in ("force", "hydraulic"):
            fn = jax.jit(lambda s, ref, act=act: simulate(s.machine, s.soil, s.contact, s.controller, ref, actuator=act))
            t_compile, times[act] = timed(fn, (s, ref), repeats)
            steps = ref.t.shape[0]
            print(f"  {np.dtype(dtype).name:8s} {act:9s} compile {t_compile:6.2f} s  run {1e3 * times[act]:8.1f} ms  "
                  f"{steps / times[act] / 1e3:8.1f} k control steps/s")
        print(f"  {np.dtype(dtype).name:8s} hydraulic / force run time: {times['hydraulic'] / times['force']:.2f}")
    print(f"gradient of the 5 s dig's tracking MSE with respect to the gains kp (3,), float64, unrecorded; "
          f"median of {repeats}")
    ref = plan_reference(base)
    times = {}
    for act in ("force", "hydraulic"):
        def loss(kp, s, ref, act=act):
            c = dataclasses.replace(s.controller, gains=dataclasses.replace(s.controller.gains, kp=kp))
            return simulate(s.machine, s.soil, s.contact, c, ref, actuator=act, record=False).summary.mse

        fn = jax.jit(jax.grad(loss))
        kp = jnp.asarray(base.controller.gains.kp, jnp.float64)
        t_compile, times[act] = timed(fn, (kp, base, ref), repeats)
        print(f"  float64  {act:9s} compile {t_compile:6.2f} s  run {1e3 * times[act]:8.1f} ms")
    print(f"  float64  hydraulic / force gradient time: {times['hydraulic'] / times['force']:.2f}")


def sweep(gains: str, repeats: int):
    """The unrecorded 5 s dig: the force model, and the drive with 1, 4 and 16
    sub-steps (and step ends at the spools' reversals), and 16 without them (float64)."""
    s = scenario_for(gains, 1.0)
    ref = plan_reference(s)
    variants = [("force", "force", SimOptions.single())]
    variants += [(f"hydraulic, {n} sub-steps", "hydraulic", SimOptions.single(substeps=n)) for n in (1, 4, 16)]
    variants.append(("hydraulic, 16, no reversal step ends", "hydraulic",
                     SimOptions.single(substeps=16, spool_crossings=False)))
    print(f"sweep, the 5 s dig unrecorded, float64, {gains}; median of {repeats} compiled runs")
    for name, act, opt in variants:
        fn = jax.jit(lambda s, ref, act=act, opt=opt: simulate(s.machine, s.soil, s.contact, s.controller, ref,
                                                               actuator=act, options=opt, record=False))
        t_compile, t_run = timed(fn, (s, ref), repeats)
        print(f"  {name:34s} compile {t_compile:6.2f} s  run {1e3 * t_run:8.1f} ms")


def batch_rate(gains: str, repeats: int, size: int):
    """``simulate_batch`` over ``size`` soils (``k_s`` spread over 0.5-2x) for the
    first second of the dig slowed four times, both actuators, float64, one device."""
    from exdyn_jax.simulation import simulate_batch

    s = scenario_for(gains, 4.0)
    ref = jax.tree_util.tree_map(lambda x: x[:1000], plan_reference(s))
    soils = dataclasses.replace(s.soil, k_s=jnp.asarray(s.soil.k_s) * jnp.linspace(0.5, 2.0, size))
    axes = (None, dataclasses.replace(jax.tree_util.tree_map(lambda _: None, s.soil), k_s=0), None, None, None)
    print(f"batch, {size} digs x 1000 control steps, float64, {gains}; median of {repeats} compiled runs")
    rates = {}
    for act in ("force", "hydraulic"):
        fn = jax.jit(lambda m, soil, c, k, r, act=act: simulate_batch(m, soil, c, k, r, in_axes=axes, actuator=act))
        t_compile, t_run = timed(fn, (s.machine, soils, s.contact, s.controller, ref), repeats)
        rates[act] = size * ref.t.shape[0] / t_run
        print(f"  {act:9s} compile {t_compile:6.2f} s  run {t_run:7.3f} s  {rates[act] / 1e6:6.3f} M control steps/s")
    print(f"  hydraulic / force rate: {rates['hydraulic'] / rates['force']:.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gains", nargs="+", default=["slow-second-order"],
                    help="slow-second-order or named gain sets (the convergence part runs each; the rest the first)")
    ap.add_argument("--time-scale", type=float, nargs="+", default=[1.0, 4.0, 6.0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pump", choices=("shared", "ideal"), default="shared",
                    help="the drive's pump: flow sharing at hydraulics.pump_flow (the closed loop's default) or ideal")
    ap.add_argument("--batch", type=int, default=512, help="batch size of the batch part")
    ap.add_argument("--skip", nargs="*", default=[], choices=("table", "convergence", "speed", "sweep", "batch"))
    args = ap.parse_args()
    PUMP["shared"] = args.pump == "shared"
    print(f"device {jax.devices()[0].device_kind}, {platform.processor() or platform.machine()}, jax {jax.__version__}, "
          f"pump {args.pump}")
    gains = args.gains[0]
    if "table" not in args.skip:
        table(gains, args.time_scale)
    if "convergence" not in args.skip:
        for g in args.gains:
            for ts in (1.0, 4.0):
                convergence(g, ts)
    if "speed" not in args.skip:
        speed(gains, args.repeats)
    if "sweep" not in args.skip:
        sweep(gains, args.repeats)
    if "batch" not in args.skip:
        batch_rate(gains, args.repeats, args.batch)


if __name__ == "__main__":
    main()
