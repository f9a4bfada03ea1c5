"""The simulate and demo commands' jobs, on the simulator's numerics
(:mod:`camplat_ident.simulation`): ``experiment`` builds configurations, reference profiles
and segments and reads the configuration and bounds files, ``log`` writes an experiment as an
MCAP log (through :mod:`camplat_ident.io`) and ``demo`` runs one in memory for
``camplat-ident demo``.
"""
