"""Ping360 side of navfilter: protocol, geometry, scans, the paper's pipeline, robust walls.

Never imports ``navfilter`` or ``imu``. Every module but ``device`` and ``pingviewer`` is pure.
"""
