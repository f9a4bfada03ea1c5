"""Parameter estimation (RLS, projection, input filter), state estimation (Kalman), the
signal primitives the offline fits share (``signals``) and the batch reference fit
(``batch``, a layer of its own above the rest).

The recursive estimators are compiled scalar building blocks that work on caller-owned arrays
and allocate nothing; :mod:`camplat_ident.kernel` composes them into the per-sample step.
"""
