"""Log I/O: MCAP writing (bulk) and reading, message layouts, bounds files.

Only I/O lives here; numerics import nothing from this package.
"""
