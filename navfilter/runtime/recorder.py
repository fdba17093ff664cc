"""MCAP recording of a run: raw link bytes, decoded data, features, estimates and events.

One :class:`Recorder` writes one MCAP file (``mcap`` 1.6 ``Writer``; PROTOCOLS.md §3) that Foxglove
opens as it is and that :mod:`navfilter.runtime.logfile` salvages when the run died.

Topics
------
==========================  ==========  ================================  =========================
topic                       encoding    schema                            written by
==========================  ==========  ================================  =========================
``/raw/sonar``              octet-str.  none (schema id 0)                :meth:`Recorder.raw`
``/raw/mavlink``            octet-str.  none (schema id 0)                :meth:`Recorder.raw`
``/map``                    protobuf    ``foxglove.SceneUpdate``          :meth:`Recorder.map`
``/sonar/ping``             protobuf    ``foxglove.LaserScan``            :meth:`Recorder.ping`
``/tf``                     protobuf    ``foxglove.FrameTransform``       ping (body→sonar, once per
                                                                          mount), estimate (map→body)
``/autopilot/attitude``     json        ``navfilter.AttitudeSample``      :meth:`Recorder.attitude`
``/filter/estimate``        json        ``navfilter.Estimate``            :meth:`Recorder.estimate`
``/filter/pose``            protobuf    ``foxglove.PoseInFrame``          :meth:`Recorder.estimate`
``/filter/pose_cov``        protobuf    ``foxglove.SceneUpdate``          :meth:`Recorder.estimate`
``/filter/updates``         json        ``navfilter.UpdateReports``       :meth:`Recorder.reports`
``/sonar/features``         protobuf    ``foxglove.SceneUpdate``          :meth:`Recorder.features`
``/sonar/echo_points``      protobuf    ``foxglove.PointCloud``           :meth:`Recorder.features`
``/sonar/extraction``       json        ``navfilter.Extraction``          :meth:`Recorder.features`
``/mavlink/vpe_sent``       json        ``navfilter.VisionPositionEstimate``  :meth:`Recorder.vpe`
``/mavlink/odometry_sent``  json        ``navfilter.Odometry``            :meth:`Recorder.odometry`
``/truth/pose``             protobuf    ``foxglove.PoseInFrame``          :meth:`Recorder.truth`
``/events``                 json        ``navfilter.Event``               :meth:`Recorder.event`
==========================  ==========  ================================  =========================

Raw channels carry the bytes exactly as read from the OS (message encoding
``application/octet-stream``), so that a replay feeds the same parsers the same bytes. Every message
has ``log_time = publish_time = t_ns`` (the caller's monotonic clock, ns) and ``sequence`` = the
number of messages written before it on its channel. Protobuf schemas are FileDescriptorSets named
after the message (``foxglove.LaserScan``), built as ``mcap_protobuf`` does; JSON channels carry a
JSON Schema (``{"type": "object", ...}``) named ``navfilter.<Record>``. JSON floats are written with
Python's ``repr`` (shortest round-trip form), so they decode to the same float64 bit for bit;
NaN and ±inf, which JSON cannot express, are written as ``null`` ("not a finite number").

Frames (Foxglove): ``map`` (map frame, NED-aligned, z down), ``body`` (vehicle FRD; ``/tf`` from
each estimate), ``sonar`` (the head: the mount offset in ``body``, axes of ``body``; a
``/sonar/ping`` LaserScan has ``start_angle = end_angle = `` the body bearing of the ping, so its
echoes lie along the beam). All three are right-handed with z down, so yaw is a rotation about +z
and quaternions are ``(0, 0, sin ψ/2, cos ψ/2)``.

Metadata: record ``navfilter`` (``format``, ``version``, ``git_revision``, ``started_utc``,
``started_unix_ns``, ``monotonic_ns_at_start``, ``library``, then the caller's keys, which win) and
record ``config`` (``toml``: the effective config), both written before any chunk; record
``navfilter.closed`` (``stopped_utc``, counts) at :meth:`Recorder.close`.

Surviving a crash
-----------------
Chunks are small (``chunk_size``) and closed, and the file flushed to the OS, whenever the log time
has advanced by ``flush_period_s`` since the last flush (checked on every message and by
:meth:`Recorder.maybe_flush`, which the live loop calls when idle), so a SIGKILL or power cut loses
at most the open chunk: ``flush_period_s`` of log time. A power cut also loses what the OS had
not yet written to the device, up to ~30 s on Linux, unless ``fsync=True`` (a background thread
fsyncs after every flush). Each Schema and Channel record is written twice: into the chunk that
first uses it (as the stock writer does; it is CRC-protected there) and once outside any chunk,
before that chunk, so a salvaging reader can still name the topics of later chunks when that chunk
is the one damaged.

A failing disk (``OSError``) is logged once and counted; the recorder then drops what follows
rather than taking the navigation down with it (:attr:`Recorder.failed`).

Cost
----
Measured on the 2-core development machine (x86-64, Python 3.11, protobuf upb), 60 s of log time
with 30 pings/s (1224-byte frames), 110 MAVLink reads/s, 50 attitudes and 50 estimates/s, 30 update
reports/s (3 reports each), 10 VPE/s: per call raw ≈ 8.5 µs (sonar ≈ 20 µs with the chunk
compression it triggers, amortised), ping (100 bins) ≈ 31 µs, attitude ≈ 11 µs, estimate ≈ 44 µs
(the exact JSON of x and P, 90 float reprs, is 18 µs of it), reports ≈ 17 µs, vpe ≈ 17 µs,
features ≈ 0.3 ms; 0.6 % of one core in total, 4.4 MB per minute with zstd (10 MB without: zstd
costs ≈ 0.4 ms per 64 kB chunk and halves the file; lz4 5.4 MB). A Raspberry Pi 4 runs Python
about 3-4× slower.
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import threading
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set
from numpy.typing import NDArray

from navfilter.core.state import State
from sonar.geometry import GRAD_PER_TURN, SonarMount, sample_ranges_m

if TYPE_CHECKING:
    from imu.decode import AttitudeSample
    from navfilter.core.measurement import UpdateReport
    from navfilter.fusion.pipeline import StepOutput
    from sonar.features import Extraction
    from sonar.ping import Ping
    from sonar.poolmap import PoolMap

__all__ = [
    "FORMAT",
    "RAW_ENCODING",
    "TOPICS",
    "Recorder",
    "RecorderError",
]

log = logging.getLogger(__name__)

FORMAT = "navfilter-log/1"
"""Value of ``metadata["navfilter"]["format"]``: what a reader checks to know the layout above."""
RAW_ENCODING = "application/octet-stream"
"""Message encoding of the raw byte channels."""

ELLIPSE_K = math.sqrt(-2.0 * math.log(0.05))
"""Scale of the drawn covariance ellipses: ``k σ`` semi-axes contain 95 % of a 2-D Gaussian."""

_PB = "protobuf"
_JSON = "json"


class RecorderError(Exception):
    """The log file cannot be created; the message names the path and the reason (one line)."""


# --------------------------------------------------------------------------- JSON schemas

def _num(description: str = "") -> dict[str, Any]:
    d: dict[str, Any] = {"type": ["number", "null"]}
    if description:
        d["description"] = description
    return d


def _vec(description: str, n: int | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {"type": "array", "items": {"type": ["number", "null"]}, "description": description}
    if n is not None:
        d["minItems"] = d["maxItems"] = n
    return d


def _mat(description: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "array", "items": {"type": ["number", "null"]}},
            "description": description}


_T_NS = {"type": "integer", "description": "time (ns, the run's monotonic clock)"}
_STATE = ", ".join(s.name for s in State)
_NONFINITE = " (null: not a finite number)"


def _schema(title: str, description: str, properties: dict[str, Any], required: Sequence[str],
            extra: bool = False) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": properties,
            "required": list(required), "additionalProperties": extra}


_JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "navfilter.AttitudeSample": _schema(
        "navfilter.AttitudeSample", "Autopilot attitude (imu.decode.AttitudeSample): ZYX Euler angles, "
        "yaw NED clockwise from north; body FRD rates" + _NONFINITE,
        {"t_ns": _T_NS, "roll_rad": _num(), "pitch_rad": _num(), "yaw_rad": _num(),
         "rollspeed_rad_s": _num(), "pitchspeed_rad_s": _num(), "yawspeed_rad_s": _num(),
         "source": {"type": "string", "description": "MAVLink message it came from"}},
        ["t_ns", "roll_rad", "pitch_rad", "yaw_rad", "source"]),
    "navfilter.Estimate": _schema(
        "navfilter.Estimate", f"Filter belief N(x, P) at t_ns (map frame); state order [{_STATE}] "
        "(m, m, rad, m/s, m/s, rad, m/s², m/s², m); floats exact (repr)",
        {"t_ns": _T_NS, "fixed": {"type": "boolean", "description": "position fix held, not lost"},
         "x": _vec(f"state [{_STATE}]", len(State)),
         "P": _mat(f"covariance {len(State)}x{len(State)}, rows and columns as x"),
         "map_heading_rad": _num("compass heading of the map's +x axis (rad)")},
        ["t_ns", "fixed", "x", "P", "map_heading_rad"]),
    "navfilter.UpdateReports": _schema(
        "navfilter.UpdateReports", "Measurement updates since the previous output "
        "(navfilter.core.measurement.UpdateReport)" + _NONFINITE,
        {"t_ns": _T_NS, "reports": {"type": "array", "items": {
            "type": "object",
            "properties": {"t_ns": _T_NS, "landmark_id": {"type": "string"},
                           "accepted": {"type": "boolean"}, "reason": {"type": "string"},
                           "innovation": _vec("y = z ⊖ h(x⁻)"), "S": _mat("S = H P⁻ Hᵀ + R"),
                           "nis": _num("yᵀ S⁻¹ y")},
            "required": ["t_ns", "landmark_id", "accepted", "reason", "innovation", "S", "nis"]}}},
        ["t_ns", "reports"]),
    "navfilter.Extraction": _schema(
        "navfilter.Extraction", "Features of one scan (sonar.features.Extraction), body frame FRD; "
        "walls n(normal_rad)·p = distance_m with cov over (d, alpha); fix poses in the map frame",
        {"t_ns": _T_NS, "reason": {"type": "string"}, "n_points": {"type": "integer"},
         "pose_xy_yaw": {"type": ["array", "null"], "items": {"type": "number"},
                         "description": "pose used to draw /sonar/features in the map frame"},
         "walls": {"type": "array", "items": {"type": "object"}},
         "corners": {"type": "array", "items": {"type": "object"}},
         "fix": {"type": ["object", "null"]}},
        ["t_ns", "reason", "walls", "corners", "fix"]),
    "navfilter.VisionPositionEstimate": _schema(
        "navfilter.VisionPositionEstimate", "VISION_POSITION_ESTIMATE fields as sent (pymavlink "
        "vision_position_estimate_send arguments: usec, x, y, z (m, NED), roll, pitch, yaw (rad), "
        "covariance (21, URT), reset_counter)",
        {"t_ns": _T_NS, "usec": {"type": "integer"}, "x": _num(), "y": _num(), "z": _num(),
         "roll": _num(), "pitch": _num(), "yaw": _num(), "covariance": _vec("URT row-major", 21),
         "reset_counter": {"type": "integer"}},
        ["t_ns"], extra=True),
    "navfilter.Odometry": _schema(
        "navfilter.Odometry", "ODOMETRY fields as sent (pymavlink odometry_send arguments)",
        {"t_ns": _T_NS}, ["t_ns"], extra=True),
    "navfilter.Event": _schema(
        "navfilter.Event", "Something that happened in the run (state change, failure, counters)",
        {"t_ns": _T_NS, "kind": {"type": "string"}, "detail": {"type": "object"}},
        ["t_ns", "kind", "detail"]),
}

# topic -> (message encoding, schema name or "" for none, schema encoding, protobuf class or None)
_TopicSpec = tuple[str, str, str, Any]
_FOXGLOVE: dict[str, Any] = {c.DESCRIPTOR.full_name: c for c in (
    SceneUpdate, LaserScan, FrameTransform, PoseInFrame, PointCloud)}


def _pb(name: str) -> _TopicSpec:
    return (_PB, name, "protobuf", _FOXGLOVE[name])


def _js(name: str) -> _TopicSpec:
    return (_JSON, name, "jsonschema", None)


TOPICS: dict[str, _TopicSpec] = {
    "/raw/sonar": (RAW_ENCODING, "", "", None),
    "/raw/mavlink": (RAW_ENCODING, "", "", None),
    "/map": _pb("foxglove.SceneUpdate"),
    "/sonar/ping": _pb("foxglove.LaserScan"),
    "/tf": _pb("foxglove.FrameTransform"),
    "/autopilot/attitude": _js("navfilter.AttitudeSample"),
    "/filter/estimate": _js("navfilter.Estimate"),
    "/filter/pose": _pb("foxglove.PoseInFrame"),
    "/filter/pose_cov": _pb("foxglove.SceneUpdate"),
    "/filter/updates": _js("navfilter.UpdateReports"),
    "/sonar/features": _pb("foxglove.SceneUpdate"),
    "/sonar/echo_points": _pb("foxglove.PointCloud"),
    "/sonar/extraction": _js("navfilter.Extraction"),
    "/mavlink/vpe_sent": _js("navfilter.VisionPositionEstimate"),
    "/mavlink/odometry_sent": _js("navfilter.Odometry"),
    "/truth/pose": _pb("foxglove.PoseInFrame"),
    "/events": _js("navfilter.Event"),
}
"""Every topic a navfilter log may hold: ``(message_encoding, schema_name, schema_encoding, class)``."""

_RAW_TOPIC = {"sonar": "/raw/sonar", "mavlink": "/raw/mavlink"}


# --------------------------------------------------------------------------- JSON encoding

_encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode


def _plain(v: Any) -> Any:
    """``v`` with numpy values turned into Python ones and non-finite floats into None."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.generic):
        return _plain(v.item())
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return str(v)


def _json(obj: Any) -> bytes:
    """Compact JSON bytes. The fast path needs plain Python values; anything else (numpy, NaN,
    odd types) goes through :func:`_plain` once the strict encoder refuses it."""
    try:
        return _encode(obj).encode()
    except (ValueError, TypeError):
        return _encode(_plain(obj)).encode()


# --------------------------------------------------------------------------- protobuf helpers

def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _packed_doubles(field_number: int, values: NDArray[np.float64]) -> bytes:
    """A packed ``repeated double`` field, serialised by hand: tag (wire type 2), byte length,
    little-endian float64s. Appending it to a serialised message is the protobuf encoding of
    setting that field (fields may come in any order), at a fraction of ``extend()``'s cost."""
    body = np.ascontiguousarray(values, dtype="<f8").tobytes()
    return _varint(field_number << 3 | 2) + _varint(len(body)) + body


_RANGES_FIELD = LaserScan.RANGES_FIELD_NUMBER
_INTENSITIES_FIELD = LaserScan.INTENSITIES_FIELD_NUMBER


def _stamp(msg: Any, t_ns: int) -> None:
    ts = msg.timestamp
    ts.seconds, ts.nanos = divmod(int(t_ns), 1_000_000_000)


def _yaw_quat(q: Any, yaw_rad: float) -> None:
    q.z = math.sin(0.5 * yaw_rad)
    q.w = math.cos(0.5 * yaw_rad)


def _ellipse(cov: Any) -> tuple[float, float, float] | None:
    """Semi-axes σ₁ ≥ σ₂ (m) and the major axis angle (rad) of a 2×2 covariance, None if unusable.

    ``λ = (a+c)/2 ± √(((a−c)/2)² + b²)``, ``θ = ½ atan2(2b, a−c)`` (closed form: cheaper than eigh).
    """
    a, b, c = float(cov[0][0]), float(0.5 * (cov[0][1] + cov[1][0])), float(cov[1][1])
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        return None
    m, r = 0.5 * (a + c), math.hypot(0.5 * (a - c), b)
    l1, l2 = m + r, m - r
    if l2 < 0.0:
        if l2 < -1e-12 * max(abs(l1), 1e-300):
            return None
        l2 = 0.0
    return math.sqrt(l1), math.sqrt(l2), 0.5 * math.atan2(2.0 * b, a - c)


def _ellipse_cylinder(cyl: Any, x: float, y: float, z: float, ell: tuple[float, float, float],
                      rgba: tuple[float, float, float, float], min_size_m: float = 0.02) -> None:
    s1, s2, theta = ell
    cyl.pose.position.x, cyl.pose.position.y, cyl.pose.position.z = x, y, z
    _yaw_quat(cyl.pose.orientation, theta)
    cyl.size.x = max(2.0 * ELLIPSE_K * s1, min_size_m)
    cyl.size.y = max(2.0 * ELLIPSE_K * s2, min_size_m)
    cyl.size.z = 0.01
    cyl.bottom_scale = cyl.top_scale = 1.0
    _color(cyl.color, rgba)


def _color(c: Any, rgba: tuple[float, float, float, float]) -> None:
    c.r, c.g, c.b, c.a = rgba


_WALL_RGBA = (0.2, 0.6, 1.0, 1.0)
_OBSTACLE_RGBA = (1.0, 0.4, 0.2, 1.0)
_FEATURE_WALL_RGBA = (0.1, 0.9, 0.3, 1.0)
_CORNER_RGBA = (1.0, 0.7, 0.0, 0.8)
_FIXED_RGBA = (0.3, 0.5, 1.0, 0.35)
_LOST_RGBA = (1.0, 0.2, 0.2, 0.35)


# --------------------------------------------------------------------------- provenance

def _package_version() -> str:
    try:
        return importlib_metadata.version("navfilter")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _git_revision() -> str:
    """HEAD of the checkout this package runs from, or "unknown" (not a checkout, no git).

    The top level must be this package's own checkout: a package installed into some other
    repository's virtual environment must not report that repository's revision.
    """
    pkg = Path(__file__).resolve().parents[1]
    try:
        r = subprocess.run(["git", "-C", str(pkg), "rev-parse", "--show-toplevel", "HEAD"],
                           capture_output=True, text=True, timeout=2.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    lines = r.stdout.split()
    if r.returncode != 0 or len(lines) != 2 or Path(lines[0]).resolve() != pkg.parent:
        return "unknown"
    return lines[1]


# --------------------------------------------------------------------------- the recorder

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class Recorder:
    """Write a run to an MCAP file (module docstring: topics, schemas, flushing).

    Parameters
    ----------
    path
        The log to create; missing parent directories are created.
    config_toml
        The effective configuration, recorded verbatim in metadata ``config`` / ``toml``.
    metadata
        Extra keys for the ``navfilter`` metadata record (they override the defaults).
    chunk_size
        A chunk is closed once its uncompressed size exceeds this (bytes).
    flush_period_s
        Close the open chunk and flush the file whenever the log time has advanced this much.
    compression
        Chunk compression: ``"zstd"`` (default: ≈ 0.4 ms per 64 kB chunk here, saves 15-40 %),
        ``"lz4"`` or ``"none"``.
    display_period_s
        ``/filter/pose``, ``/filter/pose_cov`` and the ``map → body`` transform (the Foxglove views
        of an estimate) are written at most this often in estimate time, and whenever ``fixed``
        changes; ``/filter/estimate`` keeps every estimate. 0 writes them all.
    ping_bins
        ``/sonar/ping`` keeps the strongest sample of each of this many range bins (a 1200-sample
        ping becomes 100 echoes by default); the full profile is in ``/raw/sonar``.
    fsync
        After each flush, also ``os.fsync`` the file, in a background thread (never blocking the
        caller), so that a power cut, not only a killed process, loses about ``flush_period_s``:
        without it Linux may hold written data in memory for up to ~30 s. Use it for live runs;
        leave it off for replays and tests, which write much faster than real time.
    overwrite
        Replace an existing file; by default an existing file is refused (a log is never destroyed
        by accident).

    Raises
    ------
    RecorderError
        When the file cannot be created (one line naming the path).

    Thread safety: every method may be called from any thread; messages are written in call order.
    After :meth:`close` (or a write failure) calls are dropped and counted, never raised.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        config_toml: str,
        metadata: Mapping[str, str],
        chunk_size: int = 64 * 1024,
        flush_period_s: float = 0.5,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        ping_bins: int = 100,
        display_period_s: float = 0.1,
        fsync: bool = False,
        overwrite: bool = False,
    ) -> None:
        if not (math.isfinite(flush_period_s) and flush_period_s > 0):
            raise RecorderError(f"flush_period_s must be a positive number of seconds, "
                                f"got {flush_period_s!r}")
        if chunk_size <= 0:
            raise RecorderError(f"chunk_size must be a positive number of bytes, got {chunk_size!r}")
        if compression not in _COMPRESSION:
            raise RecorderError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if ping_bins < 1:
            raise RecorderError(f"ping_bins must be at least 1, got {ping_bins!r}")
        if not (math.isfinite(display_period_s) and display_period_s >= 0):
            raise RecorderError(f"display_period_s must be a number of seconds ≥ 0, "
                                f"got {display_period_s!r}")
        self.path = Path(path)
        self.flush_period_ns = round(flush_period_s * 1e9)
        self.ping_bins = int(ping_bins)
        self.display_period_ns = round(display_period_s * 1e9)
        self._last_display: tuple[int, bool] | None = None
        self._lock = threading.Lock()
        self._counters: dict[str, int] = {
            "messages": 0, "raw_bytes": 0, "flushes": 0, "dropped": 0, "encode_errors": 0,
            "write_errors": 0, "bad_time": 0, "fsyncs": 0, "fsync_errors": 0}
        self._topic_counts: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._last_flush_ns: int | None = None
        self._last_t_ns: int | None = None
        self._closed = False
        self._failed = False
        self._warned: set[str] = set()
        self._mounts: set[SonarMount] = set()
        self._bearings: dict[SonarMount, list[float]] = {}
        self._bins: dict[tuple[int, int, float], tuple[NDArray[np.float64], int, int, NDArray[np.intp]]] = {}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise RecorderError(f"log {self.path} already exists "
                                "(pass overwrite=True to replace it)") from None
        except OSError as e:
            raise RecorderError(f"cannot create log {self.path}: {e.strerror or e}") from None
        version = _package_version()
        library = f"navfilter/{version} {LIBRARY_IDENTIFIER}"
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression],
                                  enable_crcs=True)
            self._writer.start(profile="", library=library)
            now = datetime.now(UTC)
            info = {
                "format": FORMAT,
                "program": "navfilter",
                "version": version,
                "git_revision": _git_revision(),
                "started_utc": now.isoformat(timespec="milliseconds"),
                "started_unix_ns": str(time.time_ns()),
                "monotonic_ns_at_start": str(time.monotonic_ns()),
                "library": library,
                "compression": compression,
                "flush_period_s": repr(float(flush_period_s)),
            }
            info.update({str(k): str(v) for k, v in metadata.items()})
            self._writer.add_metadata("navfilter", info)
            self._writer.add_metadata("config", {"toml": config_toml})
            self._file.flush()
        except OSError as e:
            try:
                self._file.close()
            except OSError:
                pass  # the buffered rest fails the same way; the file goes anyway
            self.path.unlink(missing_ok=True)  # nothing half-written is left behind
            raise RecorderError(f"cannot write log {self.path}: {e.strerror or e}") from None
        self._fsync_stop = False
        self._fsync_wanted: threading.Event | None = threading.Event() if fsync else None
        self._fsync_thread: threading.Thread | None = None
        if fsync:
            self._fsync_thread = threading.Thread(target=self._fsync_loop, name="recorder-fsync", daemon=True)
            self._fsync_thread.start()

    # ------------------------------------------------------------------ state

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot: messages, raw_bytes, flushes, dropped (after close/failure), encode_errors,
        write_errors, bad_time (negative t_ns), fsyncs, fsync_errors, bytes (file size so far)."""
        with self._lock:
            c = dict(self._counters)
            try:
                c["bytes"] = self._file.tell() if not self._file.closed else self.path.stat().st_size
            except (OSError, ValueError):
                c["bytes"] = -1
            return c

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages written per topic (a snapshot)."""
        with self._lock:
            return dict(self._topic_counts)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def failed(self) -> bool:
        """Whether a write failed (disk full, device gone): later messages are dropped."""
        return self._failed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writing core

    def _register(self, topic: str) -> int:
        """Channel id of ``topic``, registered on first use (lock held).

        The Writer puts Schema and Channel records into the open chunk; the copies written here,
        outside any chunk and before it, let a salvaging reader name later chunks' topics even when
        that chunk is lost. The Writer leaves nothing buffered between calls, so these direct
        writes land in order.
        """
        encoding, schema_name, schema_encoding, cls = TOPICS[topic]
        schema_id = 0
        schema_data = b""
        if schema_name:
            if cls is not None:
                schema_data = build_file_descriptor_set(cls).SerializeToString()
            else:
                schema_data = json.dumps(_JSON_SCHEMAS[schema_name], ensure_ascii=False).encode()
            schema_id = self._schemas.get(schema_name, 0)
        rb = RecordBuilder()
        if schema_name and not schema_id:
            schema_id = self._writer.register_schema(schema_name, schema_encoding, schema_data)
            self._schemas[schema_name] = schema_id
            Schema(id=schema_id, name=schema_name, encoding=schema_encoding, data=schema_data).write(rb)
        channel_id = self._writer.register_channel(topic, encoding, schema_id)
        Channel(id=channel_id, topic=topic, message_encoding=encoding, schema_id=schema_id,
                metadata={}).write(rb)
        self._file.write(rb.end())
        self._channels[topic] = channel_id
        self._sequence[channel_id] = 0
        self._topic_counts[topic] = 0
        return channel_id

    def _add(self, topic: str, t_ns: int, data: bytes) -> None:
        """Append one message (lock held); flush when the log time says so."""
        if self._closed or self._failed:
            self._counters["dropped"] += 1
            return
        if t_ns < 0:
            self._counters["bad_time"] += 1
            self._warn_once("bad_time", "dropping a message with negative log time %d ns on %s", t_ns, topic)
            return
        try:
            cid = self._channels.get(topic) or self._register(topic)
            seq = self._sequence[cid]
            self._sequence[cid] = seq + 1
            self._writer.add_message(cid, t_ns, data, t_ns, seq)
            self._counters["messages"] += 1
            self._topic_counts[topic] += 1
            self._last_t_ns = t_ns
            self._maybe_flush_locked(t_ns)
        except OSError as e:
            self._fail(e)

    def _maybe_flush_locked(self, t_ns: int) -> None:
        last = self._last_flush_ns
        if last is None:
            self._last_flush_ns = t_ns
            return
        # A clock that jumped back by more than a period restarts the count instead of freezing it.
        if t_ns - last >= self.flush_period_ns or last - t_ns > self.flush_period_ns:
            self._flush_locked()
            self._last_flush_ns = t_ns

    def _flush_locked(self) -> None:
        self._writer.flush()
        self._counters["flushes"] += 1
        if self._fsync_wanted is not None:
            self._fsync_wanted.set()

    def _fsync_loop(self) -> None:
        """Push flushed data to the storage device off the caller's thread: an fsync on an SD
        card can take tens of ms, which the live loop must not wait for."""
        wanted = self._fsync_wanted
        assert wanted is not None
        fd = self._file.fileno()
        while True:
            wanted.wait()
            wanted.clear()
            if self._fsync_stop:
                return
            try:
                os.fsync(fd)
                self._counters["fsyncs"] += 1
            except OSError as e:
                self._counters["fsync_errors"] += 1
                self._warn_once("fsync", "fsync of %s failed: %s", self.path, e)

    def _fail(self, e: OSError) -> None:
        self._counters["write_errors"] += 1
        if not self._failed:
            log.error("recording to %s failed, later messages are dropped: %s", self.path, e)
        self._failed = True

    def _warn_once(self, key: str, msg: str, *args: object) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    def _encode_error(self, topic: str, e: Exception) -> None:
        with self._lock:
            self._counters["encode_errors"] += 1
            self._warn_once("encode:" + topic, "cannot record a message on %s: %s", topic, e)

    def _write_many(self, items: Sequence[tuple[str, int, bytes]]) -> None:
        with self._lock:
            for topic, t_ns, data in items:
                self._add(topic, t_ns, data)

    # ------------------------------------------------------------------ raw bytes

    def raw(self, source: Literal["sonar", "mavlink"], t_ns: int, data: bytes) -> None:
        """The bytes of one OS read from a link, verbatim, on ``/raw/<source>``."""
        topic = _RAW_TOPIC.get(source)
        if topic is None:
            self._encode_error(f"/raw/{source}", ValueError(f"unknown raw source {source!r}"))
            return
        with self._lock:
            self._counters["raw_bytes"] += len(data)
            self._add(topic, t_ns, bytes(data))

    # ------------------------------------------------------------------ map and sonar

    def map(self, pool: PoolMap, t_ns: int) -> None:
        """``/map``: the pool's walls (blue) and obstacles (orange) as line lists in ``map``."""
        try:
            upd = SceneUpdate()
            ent = upd.entities.add()
            _stamp(ent, t_ns)
            ent.frame_id, ent.id, ent.frame_locked = "map", "map", True
            segments = np.asarray(pool.segments_m, dtype=np.float64)
            n_walls = len(pool.polygon_m)
            for segs, rgba in ((segments[:n_walls], _WALL_RGBA), (segments[n_walls:], _OBSTACLE_RGBA)):
                if len(segs) == 0:
                    continue
                line = ent.lines.add()
                line.type = LinePrimitive.LINE_LIST
                line.thickness = 0.05
                line.pose.orientation.w = 1.0
                _color(line.color, rgba)
                for x, y in segs.reshape(-1, 2).tolist():
                    p = line.points.add()
                    p.x, p.y = x, y
            data = upd.SerializeToString()
        except (ValueError, TypeError, AttributeError) as e:
            self._encode_error("/map", e)
            return
        self._write_many([("/map", t_ns, data)])

    def _bearing_table(self, mount: SonarMount) -> list[float]:
        table = self._bearings.get(mount)
        if table is None:
            # The same function the extractors use, evaluated once per mount for all 400 angles.
            table = mount.bearing_rad(np.arange(GRAD_PER_TURN)).tolist()
            self._bearings[mount] = table
        return table

    def _bin_layout(
        self, n: int, ticks: int, c: float
    ) -> tuple[NDArray[np.float64], int, int, NDArray[np.intp]]:
        """Sample ranges, bin width, bin count and bin starts for ``n`` samples (cached). The last
        ``n mod width`` samples (fewer than a bin) are left out."""
        key = (n, ticks, c)
        layout = self._bins.get(key)
        if layout is None:
            width = max(1, -(-n // self.ping_bins))
            nb = n // width
            starts = np.arange(0, nb * width, width, dtype=np.intp)
            layout = (sample_ranges_m(n, ticks, c), width, nb, starts)
            self._bins[key] = layout
        return layout

    def ping(self, ping: Ping, mount: SonarMount, speed_of_sound_m_s: float) -> None:
        """``/sonar/ping``: a LaserScan along the ping's body bearing in frame ``sonar``.

        ``start_angle = end_angle = `` bearing (``SonarMount.bearing_rad``), one echo per range bin:
        the strongest sample of each bin of ``ceil(n / ping_bins)`` samples, at that sample's
        centre range ``sample_ranges_m`` and with its intensity (0..255). The first call per mount
        also writes the ``body → sonar`` transform on ``/tf``.
        """
        items: list[tuple[str, int, bytes]] = []
        try:
            t_ns = ping.t_ns
            if mount not in self._mounts:
                tf = FrameTransform()
                _stamp(tf, t_ns)
                tf.parent_frame_id, tf.child_frame_id = "body", "sonar"
                tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in mount.mount_xyz_m)
                tf.rotation.w = 1.0
                items.append(("/tf", t_ns, tf.SerializeToString()))
            scan = LaserScan()
            _stamp(scan, t_ns)
            scan.frame_id = "sonar"
            scan.pose.orientation.w = 1.0
            scan.start_angle = scan.end_angle = self._bearing_table(mount)[ping.angle_grad]
            data = scan.SerializeToString()
            u8 = ping.intensities
            n = u8.shape[0]
            if n:
                ranges, width, nb, starts = self._bin_layout(n, ping.sample_period_ticks,
                                                             float(speed_of_sound_m_s))
                idx = u8[: nb * width].reshape(nb, width).argmax(axis=1) + starts
                data += _packed_doubles(_RANGES_FIELD, ranges[idx])
                data += _packed_doubles(_INTENSITIES_FIELD, u8[idx])
            items.append(("/sonar/ping", t_ns, data))
        except (ValueError, TypeError, AttributeError, IndexError) as e:
            self._encode_error("/sonar/ping", e)
            return
        self._mounts.add(mount)
        self._write_many(items)

    def features(self, t_ns: int, extraction: Extraction,
                 pose_xy_yaw: tuple[float, float, float] | None) -> None:
        """``/sonar/features`` (walls as lines, corners as 95 % ellipses), ``/sonar/echo_points``
        (the echo points used) and ``/sonar/extraction`` (every number, JSON).

        Drawn in ``body`` when ``pose_xy_yaw`` is None, else in ``map`` through
        ``p_map = t + R(ψ) p_body``; the JSON keeps the body-frame values either way.
        """
        try:
            if pose_xy_yaw is None:
                frame, rot, off = "body", np.eye(2), np.zeros(2)
                yaw = 0.0
            else:
                px, py, yaw = (float(v) for v in pose_xy_yaw)
                c, s = math.cos(yaw), math.sin(yaw)
                frame, rot, off = "map", np.array([[c, -s], [s, c]]), np.array([px, py])
            upd = SceneUpdate()
            ent = upd.entities.add()
            _stamp(ent, t_ns)
            ent.frame_id, ent.id = frame, "features"
            if extraction.walls:
                line = ent.lines.add()
                line.type = LinePrimitive.LINE_LIST
                line.thickness = 0.04
                line.pose.orientation.w = 1.0
                _color(line.color, _FEATURE_WALL_RGBA)
                for w in extraction.walls:
                    for x, y in (np.asarray(w.endpoints_m, dtype=np.float64) @ rot.T + off).tolist():
                        p = line.points.add()
                        p.x, p.y = x, y
            for corner in extraction.corners:
                cov = rot @ np.asarray(corner.cov, dtype=np.float64) @ rot.T
                ell = _ellipse(cov)
                xy = rot @ np.asarray(corner.xy_m, dtype=np.float64) + off
                if ell is not None and np.all(np.isfinite(xy)):
                    _ellipse_cylinder(ent.cylinders.add(), float(xy[0]), float(xy[1]), 0.0,
                                      (ell[0], ell[1], ell[2]), _CORNER_RGBA, min_size_m=0.1)
            pts = np.asarray(extraction.points_m, dtype=np.float64).reshape(-1, 2) @ rot.T + off
            cloud = PointCloud()
            _stamp(cloud, t_ns)
            cloud.frame_id = frame
            cloud.pose.orientation.w = 1.0
            cloud.point_stride = 8
            for name, offset in (("x", 0), ("y", 4)):
                f = cloud.fields.add()
                f.name, f.offset, f.type = name, offset, PackedElementField.FLOAT32
            cloud.data = np.ascontiguousarray(pts, dtype="<f4").tobytes()
            record = {
                "t_ns": int(t_ns), "reason": extraction.reason, "n_points": int(len(pts)),
                "pose_xy_yaw": None if pose_xy_yaw is None else [float(v) for v in pose_xy_yaw],
                "walls": [{"distance_m": float(w.distance_m), "normal_rad": float(w.normal_rad),
                           "cov": np.asarray(w.cov).tolist(),
                           "endpoints_m": np.asarray(w.endpoints_m).tolist(),
                           "n_points": int(w.n_points), "t_ns": int(w.t_ns)} for w in extraction.walls],
                "corners": [{"xy_m": np.asarray(c.xy_m).tolist(), "cov": np.asarray(c.cov).tolist(),
                             "walls": [int(i) for i in c.walls], "t_ns": int(c.t_ns)}
                            for c in extraction.corners],
                "fix": None if extraction.fix is None else {
                    "ok": extraction.fix.ok, "reason": extraction.fix.reason,
                    "ambiguous": bool(extraction.fix.ambiguous),
                    "best": None if extraction.fix.best is None else _hypothesis(extraction.fix.best),
                    "alternatives": [_hypothesis(h) for h in extraction.fix.alternatives]},
            }
            items = [("/sonar/features", t_ns, upd.SerializeToString()),
                     ("/sonar/echo_points", t_ns, cloud.SerializeToString()),
                     ("/sonar/extraction", t_ns, _json(record))]
        except (ValueError, TypeError, AttributeError, IndexError) as e:
            self._encode_error("/sonar/features", e)
            return
        self._write_many(items)

    # ------------------------------------------------------------------ autopilot and filter

    def attitude(self, s: AttitudeSample) -> None:
        """``/autopilot/attitude``: the decoded sample (JSON, exact floats)."""
        try:
            data = _json({"t_ns": s.t_ns, "roll_rad": s.roll_rad, "pitch_rad": s.pitch_rad,
                          "yaw_rad": s.yaw_rad, "rollspeed_rad_s": s.rollspeed_rad_s,
                          "pitchspeed_rad_s": s.pitchspeed_rad_s, "yawspeed_rad_s": s.yawspeed_rad_s,
                          "source": s.source})
        except (ValueError, TypeError, AttributeError) as e:
            self._encode_error("/autopilot/attitude", e)
            return
        self._write_many([("/autopilot/attitude", s.t_ns, data)])

    def estimate(self, out: StepOutput, map_heading_rad: float) -> None:
        """``/filter/estimate`` (x, P exact, fixed) for every output; ``/filter/pose``
        (PoseInFrame in ``map``), ``/filter/pose_cov`` (the 95 % position ellipse, blue when fixed,
        red when not) and the ``map → body`` transform on ``/tf`` every ``display_period_s``, all
        at ``out.t_ns``."""
        try:
            t_ns = out.t_ns
            b = out.belief
            fixed = bool(out.fixed)
            x = b.x.tolist()
            P = b.P.tolist()
            items = [("/filter/estimate", t_ns, _json({"t_ns": t_ns, "fixed": fixed, "x": x, "P": P,
                                                       "map_heading_rad": float(map_heading_rad)}))]
            last = self._last_display
            if (last is None or fixed != last[1] or t_ns - last[0] >= self.display_period_ns
                    or t_ns < last[0]):
                self._last_display = (t_ns, fixed)
                items += self._pose_views(t_ns, x, P, fixed)
        except (ValueError, TypeError, AttributeError, IndexError) as e:
            self._encode_error("/filter/estimate", e)
            return
        self._write_many(items)

    @staticmethod
    def _pose_views(t_ns: int, x: list[float], P: list[list[float]],
                    fixed: bool) -> list[tuple[str, int, bytes]]:
        px, py, yaw, z = x[State.X], x[State.Y], x[State.YAW], x[State.Z]
        pose = PoseInFrame()
        _stamp(pose, t_ns)
        pose.frame_id = "map"
        pp = pose.pose.position
        pp.x, pp.y, pp.z = px, py, z
        _yaw_quat(pose.pose.orientation, yaw)
        tf = FrameTransform()
        _stamp(tf, t_ns)
        tf.parent_frame_id, tf.child_frame_id = "map", "body"
        tf.translation.x, tf.translation.y, tf.translation.z = px, py, z
        _yaw_quat(tf.rotation, yaw)
        items = [("/filter/pose", t_ns, pose.SerializeToString()), ("/tf", t_ns, tf.SerializeToString())]
        X, Y = State.X, State.Y
        ell = _ellipse(((P[X][X], P[X][Y]), (P[Y][X], P[Y][Y])))
        if ell is not None:
            upd = SceneUpdate()
            ent = upd.entities.add()
            _stamp(ent, t_ns)
            ent.frame_id, ent.id = "map", "pose_cov"
            _ellipse_cylinder(ent.cylinders.add(), px, py, z, ell, _FIXED_RGBA if fixed else _LOST_RGBA)
            items.append(("/filter/pose_cov", t_ns, upd.SerializeToString()))
        return items

    def reports(self, t_ns: int, reports: Sequence[UpdateReport]) -> None:
        """``/filter/updates``: the update reports (innovation, S, NIS, accepted, reason)."""
        try:
            data = _json({"t_ns": t_ns, "reports": [
                {"t_ns": r.t_ns, "landmark_id": r.landmark_id, "accepted": bool(r.accepted),
                 "reason": r.reason, "innovation": r.innovation.tolist(), "S": r.S.tolist(),
                 "nis": float(r.nis)} for r in reports]})
        except (ValueError, TypeError, AttributeError) as e:
            self._encode_error("/filter/updates", e)
            return
        self._write_many([("/filter/updates", t_ns, data)])

    def vpe(self, t_ns: int, fields: Mapping[str, Any]) -> None:
        """``/mavlink/vpe_sent``: the VISION_POSITION_ESTIMATE fields as sent, plus ``t_ns``."""
        self._fields("/mavlink/vpe_sent", t_ns, fields)

    def odometry(self, t_ns: int, fields: Mapping[str, Any]) -> None:
        """``/mavlink/odometry_sent``: the ODOMETRY fields as sent, plus ``t_ns``."""
        self._fields("/mavlink/odometry_sent", t_ns, fields)

    def _fields(self, topic: str, t_ns: int, fields: Mapping[str, Any]) -> None:
        try:
            rec: dict[str, Any] = {"t_ns": t_ns}
            rec.update(fields)
            data = _json(rec)
        except (ValueError, TypeError) as e:
            self._encode_error(topic, e)
            return
        self._write_many([(topic, t_ns, data)])

    def truth(self, t_ns: int, x_m: float, y_m: float, yaw_rad: float, depth_m: float = 0.0) -> None:
        """``/truth/pose``: the simulated vehicle pose (PoseInFrame in ``map``; yaw recovers as
        ``2 atan2(q.z, q.w)``)."""
        try:
            pose = PoseInFrame()
            _stamp(pose, t_ns)
            pose.frame_id = "map"
            pp = pose.pose.position
            pp.x, pp.y, pp.z = float(x_m), float(y_m), float(depth_m)
            _yaw_quat(pose.pose.orientation, float(yaw_rad))
            data = pose.SerializeToString()
        except (ValueError, TypeError) as e:
            self._encode_error("/truth/pose", e)
            return
        self._write_many([("/truth/pose", t_ns, data)])

    def event(self, t_ns: int, kind: str, detail: Mapping[str, Any]) -> None:
        """``/events``: ``{"t_ns", "kind", "detail"}``; ``detail`` values that are not JSON (numpy,
        objects) are converted (arrays to lists, others to ``str``)."""
        try:
            data = _json({"t_ns": t_ns, "kind": str(kind), "detail": dict(detail)})
        except (ValueError, TypeError) as e:
            self._encode_error("/events", e)
            return
        self._write_many([("/events", t_ns, data)])

    # ------------------------------------------------------------------ flushing and closing

    def maybe_flush(self, t_ns: int) -> None:
        """Close the open chunk and flush the file if ``flush_period_s`` of log time has passed
        since the last flush. Call it from the loop when no message came for a while."""
        with self._lock:
            if self._closed or self._failed:
                return
            try:
                self._maybe_flush_locked(t_ns)
            except OSError as e:
                self._fail(e)

    def flush(self) -> None:
        """Close the open chunk and flush the file now."""
        with self._lock:
            if self._closed or self._failed:
                return
            try:
                self._flush_locked()
                if self._last_t_ns is not None:
                    self._last_flush_ns = self._last_t_ns
            except OSError as e:
                self._fail(e)

    def close(self) -> None:
        """Finish the file (last chunk, ``navfilter.closed`` metadata, summary, footer) and close
        it. Idempotent; never raises on a failed disk (the failure is logged and counted)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if not self._failed:
                    self._writer.add_metadata("navfilter.closed", {
                        "stopped_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
                        "messages": str(self._counters["messages"]),
                        "dropped": str(self._counters["dropped"]),
                        "encode_errors": str(self._counters["encode_errors"]),
                        **{f"messages:{t}": str(n) for t, n in sorted(self._topic_counts.items())}})
                    self._writer.finish()
            except OSError as e:
                self._fail(e)
            finally:
                if self._fsync_thread is not None:
                    self._fsync_stop = True
                    assert self._fsync_wanted is not None
                    self._fsync_wanted.set()
                    self._fsync_thread.join(timeout=2.0)
                try:
                    if self._fsync_thread is not None and not self._failed:
                        self._file.flush()
                        os.fsync(self._file.fileno())
                        self._counters["fsyncs"] += 1
                except OSError as e:
                    self._fail(e)
                try:
                    self._file.close()
                except OSError as e:
                    self._fail(e)


def _hypothesis(h: Any) -> dict[str, Any]:
    return {"x_m": float(h.x_m), "y_m": float(h.y_m), "yaw_rad": float(h.yaw_rad),
            "cov": np.asarray(h.cov).tolist(), "cost": float(h.cost),
            "matched_walls": [int(i) for i in h.matched_walls],
            "matched_corners": [int(i) for i in h.matched_corners]}

