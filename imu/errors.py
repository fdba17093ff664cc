"""Exception hierarchy of the imu package.

``ImuError`` is the base; ``ImuConfigError`` (also a ``ValueError``) is raised for bad decoder or
simulator settings, with the offending values in its message. Bad *data* never raises: the decoder
counts and drops it.
"""


class ImuError(Exception):
    """Base class of every error raised by the imu package."""


class ImuConfigError(ImuError, ValueError):
    """A decoder, buffer or simulator setting is out of range."""


class ImuDataError(ImuError, ValueError):
    """A sample constructed in code has the wrong shape (decoded data never raises)."""
