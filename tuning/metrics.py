"""Step-response metrics: exact ones for reporting, smooth ones for gradients.

The exact metrics are :func:`exdyn_jax.step_response.step_info` (numpy; equal to
python-control's ``step_info`` on the same arrays) applied to a set of
responses. The smooth ones are JAX functions of a normalised response
``r = y / y_final`` sampled at times ``t``, built so that they tend to the exact
ones as their temperatures go to zero and have useful gradients everywhere:

* overshoot: ``100 (smax_t r - 1)`` with the log-sum-exp maximum at temperature
  ``tau_r`` (in units of the step);
* settling time: the smooth maximum over the samples of ``t_k w_k``, where
  ``w_k = sigmoid((|r_k - 1| - band) / width)`` is a soft "outside the band"
  indicator: the product is the sample time where the response is outside the
  band and zero inside, so its maximum is the time of the last exit. The
  temperature ``tau_t`` is in seconds.

The smooth maximum of a set of experiments (for the worst case) is the same
log-sum-exp, :func:`smooth_max`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from exdyn_jax.step_response import StepInfo, step_info


def smooth_max(x, temperature, axis=-1):
    """Log-sum-exp maximum ``tau log sum exp(x / tau)`` along ``axis``: above the
    true maximum by at most ``tau log n``, and its gradient is the softmax
    weights (a convex combination of the arguments' gradients)."""
    x = jnp.asarray(x)
    m = jnp.max(x, axis=axis, keepdims=True)
    return jnp.squeeze(m, axis) + temperature * jnp.log(jnp.sum(jnp.exp((x - m) / temperature), axis=axis))


def smooth_overshoot(r, temperature: float = 2e-4):
    """Percent overshoot of normalised responses ``r`` ``(..., N)`` (final value
    1), smooth: ``100 (smax(r) - 1)``. Unlike the exact metric it is not clipped at
    zero, so an overdamped response has a gradient too."""
    return 100.0 * (smooth_max(r, temperature) - 1.0)


def smooth_settling_time(t, r, band: float = 0.02, width: float = 1e-3, temperature: float = 1e-3):
    """Settling time (s) of normalised responses ``r`` ``(..., N)`` at times
    ``t`` ``(N,)`` into the band ``|r - 1| < band``, smooth (see the module
    docstring). ``width`` is the softness of the band edge (in units of the
    step), ``temperature`` that of the maximum over time (s)."""
    outside = jnp.reciprocal(1.0 + jnp.exp(-(jnp.abs(r - 1.0) - band) / width))
    return smooth_max(jnp.asarray(t) * outside, temperature)


class ExactMetrics(NamedTuple):
    """Exact metrics of ``E`` responses (numpy ``(E,)`` arrays).

    Attributes:
        overshoot: percent.
        settling_time: s (NaN where the response has not settled in the record).
        rise_time: s (10-90 %).
        steady_state_error: final value minus the last sample, in units of the
            final value (a fraction).
        peak_time: s.
        settled: bool.
    """

    overshoot: Any
    settling_time: Any
    rise_time: Any
    steady_state_error: Any
    peak_time: Any
    settled: Any

    def settling_or_horizon(self, horizon: float):
        """Settling times with unsettled responses counted as ``horizon``."""
        return np.where(self.settled, self.settling_time, horizon)


def exact_metrics(t, y, target, band: float = 0.02, rise_limits=(0.1, 0.9)) -> ExactMetrics:
    """:func:`~exdyn_jax.step_response.step_info` of each response.

    Args:
        t: ``(N,)`` s from the step.
        y: ``(E, N)`` responses (stepped joint minus its starting value).
        target: ``(E,)`` final values.
        band: settling band, a fraction of the final value.
    """
    t = np.asarray(t, float)
    y = np.atleast_2d(np.asarray(y, float))
    target = np.atleast_1d(np.asarray(target, float))
    infos: list[StepInfo] = [
        step_info(t, y[i], target=float(target[i]), settling_threshold=band, rise_limits=rise_limits) for i in range(y.shape[0])
    ]
    col = lambda name: np.asarray([getattr(s, name) for s in infos])
    return ExactMetrics(
        overshoot=col("overshoot"),
        settling_time=col("settling_time"),
        rise_time=col("rise_time"),
        steady_state_error=col("steady_state_error") / target,
        peak_time=col("peak_time"),
        settled=col("settled").astype(bool),
    )


__all__ = ["ExactMetrics", "exact_metrics", "smooth_max", "smooth_overshoot", "smooth_settling_time", "step_info"]
