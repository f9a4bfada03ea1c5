"""The built-in simulator's numerics: the paper's closed loop, the plant under the adaptive
controller (``closed_loop``: the same compiled step as the online estimator and the replay,
the plant of :mod:`camplat_ident.plant`). No file is read or written here: the jobs that make
logs of it are :mod:`camplat_ident.simulate`'s.
"""
