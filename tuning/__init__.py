"""Automatic controller-gain tuning: step experiments through the closed loop, metrics, the
spec, the gradient-based tuner, baselines and the ``exdyn tune`` verb (see ``docs/tuning.md``)."""
