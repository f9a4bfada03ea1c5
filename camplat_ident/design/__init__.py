"""Experiment design: the excitation that identifies every parameter within the axis's limits
(:mod:`.excite`), on a periodic band-limited motion (:mod:`.fourier`)."""
