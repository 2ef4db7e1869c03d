"""Workarounds for how XLA:CPU compiles the simulator's inner loops.

None of them changes a result beyond rounding; each trades compile time, run
time or memory in one setting against another, which is why the simulator
selects them through :class:`exdyn_jax.sim_options.SimOptions` rather than
always applying them. One module per workaround, its trade-off in its
docstring:

* :mod:`.barriers`: run-time identities that materialise a value once instead
  of XLA recomputing it in every kernel that reads it (large batches).
* :mod:`.chunked_scan`: a time loop as chunks whose buffers fit XLA:CPU's
  sequential executor (one trajectory's forward run).
* :mod:`.flat_carry`: loop carries as a few stacked arrays, one kernel per
  array instead of per scalar (one trajectory).
* :mod:`.packing`: loop constants as a few short vectors, so that reverse mode
  accumulates a few cotangents instead of one per scalar (one trajectory's
  gradient).
* :mod:`.elementary`: sine, cosine, arctangent and square roots written so that
  XLA:CPU vectorises them and shares their range reduction.
* :mod:`.compiler`: process-wide XLA:CPU flags and per-program compiler options
  (compile time against run time).

The figures behind each choice are in ``docs/benchmarks.md``.
"""
