"""Parameter estimation (RLS, projection, input filter) and state estimation (Kalman).

Compiled scalar building blocks; :mod:`camplat_ident.kernel` composes them into the per-sample
step. Each function works on caller-owned arrays and allocates nothing.
"""
