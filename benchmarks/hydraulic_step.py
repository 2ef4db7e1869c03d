"""Measurement: how long an RK4 step the hydraulic plant takes (``docs/hydraulics.md``).

Runs :func:`exdyn_jax.hydraulics.hydraulic_rollout` over the 2 s spool-step
test of ``tests/test_hydraulics.py`` (steps of +-0.6 on each ram at different
times, from rest at ``Q0``; the reliefs and make-up valves open in it) and prints

* accuracy: for each number of RK4 sub-steps per 1 ms sample, the largest
  difference in ``q`` (rad) and the largest relative difference in the
  pressures against the same run at 64 sub-steps, and against halving the
  step, with steps ending at the spools' reversals (the default) and without;
* stability: for RK4 steps around the predicted limit (one sub-step per
  sample, the samples' length varied, the same command history in time),
  whether the run stays bounded (pressures within -10 .. 100 MPa, a
  finite state) and its largest difference in ``q`` from the converged run.

    python benchmarks/hydraulic_step.py

float64, CPU; a few seconds of compilation per configuration.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import exdyn_jax as ex  # noqa: E402
from exdyn_jax.hydraulics import hydraulic_rollout, rest_state  # noqa: E402

Q0 = np.array([0.3, -1.6, -1.0])
#: (ram, start s, end s, spool command): the spool steps of the test
STEPS = ((0, 0.1, 0.6, 0.6), (0, 0.6, 1.1, -0.6), (1, 0.3, 0.9, -0.6), (1, 0.9, 1.5, 0.6),
         (2, 0.2, 0.7, 0.6), (2, 0.7, 1.3, -0.6))


def spool_steps(dt: float, duration: float = 2.0, scale: float = 1.0) -> np.ndarray:
    """``(N, 3)`` spool commands sampled every ``dt`` s (a sample's command is its
    start's), the steps' size times ``scale``."""
    n = int(round(duration / dt))
    t = np.arange(n) * dt
    u = np.zeros((n, 3))
    for ram, a, b, value in STEPS:
        u[(t >= a - 1e-12) & (t < b - 1e-12), ram] = value * scale
    return u


def run(machine, dt, substeps, scale=1.0, crossings=True):
    s0 = rest_state(machine, Q0)
    opts = ex.SimOptions.vmapped(substeps=substeps, spool_crossings=crossings)
    return jax.device_get(hydraulic_rollout(machine, s0, spool_steps(dt, scale=scale), dt, options=opts))


def stiffest_eigenvalue(machine, traj, u):
    """The largest |eigenvalue| (1/s) of the plant's Jacobian over the samples of ``traj``."""
    import jax.numpy as jnp

    from exdyn_jax.hydraulics import DriveState
    from exdyn_jax.plant import Plant, PlantState, plant_derivative

    plant = Plant(machine)

    def rhs(x, command):
        s = PlantState(x[0:3], x[3:6], x[6], DriveState(x[7:10], x[10:13], x[13:16]))
        return jnp.concatenate([jnp.ravel(jnp.asarray(v)) for v in jax.tree_util.tree_leaves(
            plant_derivative(plant, s, command))])

    x = np.concatenate([traj.q, traj.qd, traj.cut[:, None], traj.p_head, traj.p_rod, traj.spool], axis=1)[:-1]
    jac = jax.jit(jax.vmap(jax.jacfwd(rhs)))(x, u)
    return np.abs(np.linalg.eigvals(np.asarray(jac))).max(axis=1)


def differences(a, b, stride=1):
    dq = np.max(np.abs(a.q[::stride] - b.q))
    dp = max(np.max(np.abs(x[::stride] - y) / np.abs(y)) for x, y in ((a.p_head, b.p_head), (a.p_rod, b.p_rod)))
    return dq, dp


def main():
    m = ex.koivo1996()
    dt = 1e-3
    ref = run(m, dt, 64)
    print(f"pressures in the run: {min(ref.p_head.min(), ref.p_rod.min()) / 1e6:.3f} .. "
          f"{max(ref.p_head.max(), ref.p_rod.max()) / 1e6:.2f} MPa")
    print("accuracy at dt = 1 ms: substeps, step ms, max |dq| rad and max |dp|/p against 64 sub-steps; "
          "against twice the sub-steps; against 64 without step ends at the spools' reversals")
    runs = {n: run(m, dt, n) for n in (1, 2, 4, 8, 16, 32)}
    plain = {n: run(m, dt, n, crossings=False) for n in (1, 2, 4, 8, 16)}
    ref_plain = run(m, dt, 64, crossings=False)
    for n in (1, 2, 4, 8, 16):
        dq, dp = differences(runs[n], ref)
        hq, hp = differences(runs[n], runs[2 * n])
        pq, pp = differences(plain[n], ref_plain)
        print(f"  {n:3d}  {dt / n * 1e3:.4f}  {dq:.2e}  {dp:.2e}   {hq:.2e}  {hp:.2e}   {pq:.2e}  {pp:.2e}")
    print("accuracy with steps of +-1.0 (full spool): substeps, max |dq|, max |dp|/p against 64 sub-steps")
    full = run(m, dt, 64, scale=1.0 / 0.6)
    for n in (1, 2, 4, 8, 16):
        dq, dp = differences(run(m, dt, n, scale=1.0 / 0.6), full)
        print(f"  {n:3d}  {dq:.2e}  {dp:.2e}")
    lam = stiffest_eigenvalue(m, ref, spool_steps(dt))
    worst = int(np.argmax(lam))
    print(f"stiffest eigenvalue along the run: {lam.max():.3g} 1/s at t = {worst * dt:.3f} s "
          f"(RK4 on the real axis: stable for h <= 2.785 / |lambda| = {2.785 / lam.max() * 1e3:.3f} ms); "
          f"over 1.0e3 1/s during {np.sum(lam > 1e3) * dt * 1e3:.0f} ms of the 2 s")
    print("stability: one RK4 step per sample of h ms: bounded?, max |dq| rad against the converged run")
    for h in (0.5, 1.0, 1.04, 1.1, 1.2, 1.5, 2.0, 3.0):
        r = run(m, h * 1e-3, 1, crossings=False)
        p = np.concatenate([r.p_head, r.p_rod])
        ok = bool(np.all(np.isfinite(p)) and p.min() > -10e6 and p.max() < 100e6 and np.all(np.isfinite(r.q)))
        t_ref = np.arange(ref.q.shape[0]) * dt
        q_ref = np.stack([np.interp(r.t, t_ref, ref.q[:, i]) for i in range(3)], axis=1)
        dq = np.nanmax(np.abs(r.q - q_ref)) if ok else float("nan")
        print(f"  {h:5.2f}  {'bounded ' if ok else 'unstable'}  {dq:.2e}")


if __name__ == "__main__":
    main()
