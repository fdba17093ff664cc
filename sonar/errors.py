"""Exception hierarchy of the sonar package.

``SonarError`` ⊃ ``ProtocolError`` ⊃ ``ChecksumError``; ``LogFormatError`` for damaged Ping Viewer
logs; ``ScanError`` for scans that cannot be assembled or processed; ``DeviceError`` for a Ping360
link that cannot be configured or opened. Messages carry the offending values.
"""


class SonarError(Exception):
    """Base class of every error raised by the sonar package."""


class ProtocolError(SonarError):
    """A ping-protocol frame or payload is malformed."""


class ChecksumError(ProtocolError):
    """A ping-protocol frame's checksum does not match its bytes."""


class LogFormatError(SonarError):
    """A Ping Viewer ``.bin`` log is truncated or corrupt."""


class ScanError(SonarError):
    """Pings that cannot form a scan (mixed settings, bad angles, no samples)."""


class DeviceError(SonarError):
    """A Ping360 link cannot start: a bad device string, baud rate or scan setting, or a port that
    cannot be opened. The message is one line naming the offending value."""
