"""Log formats: MCAP reading and (bulk) writing, message layouts, selectors, ROS 2 parameter
files, remote logs.

Format modules only: they import nothing above io but the errors and option records, and the
numerics import nothing from this package. The command jobs that use them live with what they
serve (report.outputs, simulate.log, importer); tests/test_layers.py checks the direction.
"""
