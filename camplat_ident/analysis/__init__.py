"""The offline analysis of a log's segments, beside the online estimator it replays.

``align`` puts stamped messages on a uniform sample grid, ``segmentation`` cuts a continuous
log at its rests and parameter changes, ``fit`` holds the torque residual, the free-run
simulation and the validation measures, ``assess`` judges one segment (batch reference fit,
replay from it, identifiability and the recommended-bounds rule) and ``configurations`` groups
the segments into camera configurations.
"""
