"""The built-in simulator: the paper's experiment in closed loop, written as a log.

``plant`` integrates the continuous axis (Karnopp stiction, exact substeps), ``closed_loop``
runs it under the adaptive controller (the same compiled step as the online estimator and the
replay), ``experiment`` builds configurations, reference profiles and segments, ``log`` writes
an experiment as an MCAP log and ``demo`` runs an experiment in memory for ``camplat-ident
demo``.
"""
