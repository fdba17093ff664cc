"""Exception hierarchy of the imu package.

``ImuError`` is the base; ``ImuConfigError`` (also a ``ValueError``) is raised for bad decoder or
simulator settings, with the offending values in its message. Bad *data* never raises: the decoder
counts and drops it. ``LinkError`` is raised at start-up by :mod:`imu.link` for an unusable
connection (a bad connection string, a port that cannot be bound or opened), with a one-line
message naming the value.
"""


class ImuError(Exception):
    """Base class of every error raised by the imu package."""


class ImuConfigError(ImuError, ValueError):
    """A decoder, buffer or simulator setting is out of range."""


class ImuDataError(ImuError, ValueError):
    """A sample constructed in code has the wrong shape (decoded data never raises)."""


class LinkError(ImuError):
    """The MAVLink connection cannot be used (raised at start-up, one line naming the value)."""
