"""The run configuration: one TOML file → frozen sections, every key checked.

``navfilter run --config FILE`` reads ``[map]``, ``[sonar]``, ``[mavlink]``, ``[initial]``,
``[filter]``, ``[output]`` and ``[record]``; ``navfilter/data/example-run.toml`` documents every
key (meaning, default, units). An unknown key or a bad value raises :class:`ConfigError` whose one
line names the key path and the value: a typo never falls back to a default silently.

Overrides (``--set filter.compass_sigma_rad=0.01``, the command-line flags) are applied to the
parsed table before validation, so they are checked exactly like the file. The *effective*
configuration (defaults filled in) is :meth:`RunConfig.to_toml`: it is what a log records and what
replay re-reads.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w

from navfilter.core.motion import ImuMotionNoise
from navfilter.fusion.pipeline import PipelineConfig
from navfilter.runtime.config import ConfigError, pool_map_from, read_toml, sonar_mount_from
from sonar.geometry import SonarMount
from sonar.poolmap import PoolMap

__all__ = ["FILTER_KEYS", "ConfigError", "RunConfig", "load_run_config", "parse_run_config", "parse_set"]

DEFAULT_STREAMS_HZ = {"ATTITUDE": 50.0, "SCALED_IMU2": 50.0, "SCALED_PRESSURE2": 10.0}

# Section → key → default (None: optional, no default). The example config documents each.
DEFAULTS: dict[str, dict[str, Any]] = {
    "map": {"polygon": None, "obstacles": [], "heading_deg": 0.0},
    "sonar": {
        "device": None, "baudrate": 115200, "range_m": 15.0, "gain": 1, "step_grad": 2,
        "sector_grad": None, "mode": "auto", "transmit_frequency_khz": 750,
        "speed_of_sound_m_s": 1500.0, "mount_xyz_m": [0.0, 0.0, 0.0], "mount_yaw_deg": 0.0,
        "clockwise": True, "request_timeout_s": 1.0,
    },
    "mavlink": {
        "connection": "tcp:127.0.0.1:5777", "baud": 115200, "source_system": 1,
        "source_component": 197, "streams_hz": dict(DEFAULT_STREAMS_HZ),
        "origin_lat_deg": None, "origin_lon_deg": None, "origin_alt_m": 0.0,
        "surface_pressure_hpa": 1013.25, "water_density_kg_m3": 997.0,
    },
    "initial": {"xy_m": None, "yaw_deg": None, "sigma_m": 1.0, "yaw_sigma_deg": 10.0},
    "filter": {"type": "ekf", "extractor": "robust", "particles": 5000, "seed": 0},
    "output": {"rate_hz": 10.0, "odometry": False, "converged_sigma_m": 0.25, "max_sigma_m": 2.0,
               "max_yaw_sigma_deg": 10.0,
               "roll_pitch_sigma_deg": 2.0},
    "record": {"enabled": True, "dir": "logs", "path": None, "flush_period_s": 0.5},
}
SECTIONS = tuple(DEFAULTS)
_PIPELINE_FIELDS = {
    f.name: f for f in dataclasses.fields(PipelineConfig)
    if isinstance(f.default, bool | int | float | str)
}
"""PipelineConfig fields a ``[filter]`` key may override (plain values only)."""
_MOTION_FIELDS = {f.name: f for f in dataclasses.fields(ImuMotionNoise)}
"""The motion model's noise (ImuMotionNoise), also ``[filter]`` keys."""
FILTER_KEYS: dict[str, Any] = {**DEFAULTS["filter"],
                               **{n: f.default for n, f in _PIPELINE_FIELDS.items()},
                               **{n: f.default for n, f in _MOTION_FIELDS.items()}}
"""Every ``[filter]`` key and its default (what ``--set filter.KEY=...`` and tuning may use)."""


@dataclass(frozen=True)
class SonarSection:
    """``[sonar]``: the device link, scan settings and head mount."""

    device: str | None
    baudrate: int
    range_m: float
    gain: int
    step_grad: int
    sector_grad: tuple[int, int] | None
    mode: str
    transmit_frequency_khz: int
    speed_of_sound_m_s: float
    mount: SonarMount
    request_timeout_s: float


@dataclass(frozen=True)
class MavlinkSection:
    """``[mavlink]``: the autopilot link and the EKF origin (lat °, lon °, alt m MSL)."""

    connection: str
    baud: int
    source_system: int
    source_component: int
    streams_hz: Mapping[str, float]
    origin: tuple[float, float, float] | None
    surface_pressure_hpa: float
    water_density_kg_m3: float


@dataclass(frozen=True)
class InitialSection:
    """``[initial]``: an optional prior pose in the map frame; none means global localization."""

    xy_m: tuple[float, float] | None
    yaw_rad: float | None
    sigma_m: float
    yaw_sigma_rad: float


@dataclass(frozen=True)
class FilterSection:
    """``[filter]``: estimator type, extractor, particle count, seed, PipelineConfig overrides."""

    type: str
    extractor: str
    particles: int
    seed: int
    overrides: Mapping[str, Any]


@dataclass(frozen=True)
class OutputSection:
    """``[output]``: what is sent to the autopilot and when."""

    rate_hz: float
    odometry: bool
    converged_sigma_m: float
    max_sigma_m: float
    max_yaw_sigma_rad: float
    roll_pitch_sigma_rad: float


@dataclass(frozen=True)
class RecordSection:
    """``[record]``: the MCAP log of the run."""

    enabled: bool
    dir: str
    path: str | None
    flush_period_s: float


@dataclass(frozen=True)
class RunConfig:
    """The whole run configuration; ``table`` is the effective table (defaults filled in)."""

    pool: PoolMap
    map_heading_rad: float
    sonar: SonarSection
    mavlink: MavlinkSection
    initial: InitialSection
    filter: FilterSection
    output: OutputSection
    record: RecordSection
    table: Mapping[str, Mapping[str, Any]]

    def pipeline_config(self) -> PipelineConfig:
        """The fusion pipeline's settings: map, mount, extractor, prior and ``[filter]`` overrides."""
        f = self.filter
        # Live chunks are stamped non-decreasing (navfilter.runtime.navigator): no reorder delay.
        kw: dict[str, Any] = dict(mount=self.sonar.mount, map_heading_rad=self.map_heading_rad,
                                  extractor=f.extractor, reorder_window_s=0.0,
                                  speed_of_sound_m_s=self.sonar.speed_of_sound_m_s)
        ini = self.initial
        if ini.xy_m is not None:
            kw.update(initial_xy_m=ini.xy_m, initial_sigma_m=ini.sigma_m)
        if ini.yaw_rad is not None:
            kw.update(initial_yaw_rad=ini.yaw_rad, initial_yaw_sigma_rad=ini.yaw_sigma_rad)
        if f.type == "ekf":
            # Batch the IMU between measurements (the compass steps every 0.2 s anyway): 0.0 →
            # 0.1 s halved the live process's CPU (15.7 → 8.6 % of a core); 0.1 → 0.2 s takes
            # another 10 % off the pipeline for no loss (20 seeds of each bench scenario, steady
            # RMSE 0.1 → 0.2 s: lawnmower and rotated 0.097 → 0.096 m, l-pool 0.196 → 0.196,
            # static 0.096 → 0.095, kidnap 0.068 → 0.068; resets unchanged).
            kw["predict_period_s"] = 0.2
        kw.update({k: v for k, v in f.overrides.items() if k in _PIPELINE_FIELDS})
        try:
            if f.type == "pf":
                return PipelineConfig.for_particle_filter(self.pool, **kw)
            return PipelineConfig(self.pool, **kw)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"[filter]: {e}") from None

    def motion_noise(self) -> ImuMotionNoise:
        """The motion model's noise: its defaults and the ``[filter]`` keys that name its fields."""
        kw = {k: v for k, v in self.filter.overrides.items() if k in _MOTION_FIELDS}
        try:
            return ImuMotionNoise(**kw)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"[filter]: {e}") from None

    def to_toml(self) -> str:
        """The effective configuration as TOML (optional keys left unset are omitted)."""
        clean = {s: {k: v for k, v in t.items() if v is not None} for s, t in self.table.items()}
        return tomli_w.dumps(clean)


# ----------------------------------------------------------------------------------- parsing


def parse_set(assignment: str) -> tuple[str, str, Any]:
    """``"section.key=value"`` → (section, key, value); the value is read as a TOML value
    (``1.5``, ``true``, ``"pf"``, ``[1, 2]``), a bare word as a string."""
    path, sep, text = assignment.partition("=")
    section, dot, key = path.strip().partition(".")
    if not sep or not dot or not section or not key:
        raise ConfigError(f"--set {assignment!r}: expected SECTION.KEY=VALUE")
    if section not in DEFAULTS:
        raise ConfigError(f"--set {assignment!r}: unknown section [{section}] (known: {', '.join(SECTIONS)})")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return section, key.strip(), value


def load_run_config(path: str | Path | None, overrides: Mapping[tuple[str, str], Any] | None = None
                    ) -> RunConfig:
    """Read ``path`` (None: an empty file), apply ``{(section, key): value}`` overrides, parse."""
    table: dict[str, dict[str, Any]] = {}
    if path is not None:
        raw = read_toml(path)
        for s, t in raw.items():
            if s not in DEFAULTS:
                raise ConfigError(f"{path}: unknown section [{s}] (known: {', '.join(SECTIONS)})")
            if not isinstance(t, dict):
                raise ConfigError(f"{path}: [{s}] must be a table, got {t!r}")
            table[s] = dict(t)
    for (s, k), v in (overrides or {}).items():
        table.setdefault(s, {})[k] = v
    return parse_run_config(table)


def parse_run_config(table: Mapping[str, Mapping[str, Any]]) -> RunConfig:
    """A TOML table → :class:`RunConfig` (ConfigError naming the key on any problem)."""
    eff: dict[str, dict[str, Any]] = {}
    for s, defaults in DEFAULTS.items():
        given = dict(table.get(s, {}))
        allowed = set(FILTER_KEYS) if s == "filter" else set(defaults)
        unknown = sorted(set(given) - allowed)
        if unknown:
            raise ConfigError(f"unknown key {s}.{unknown[0]}")
        eff[s] = {**defaults, **given}
    m, so, mv, ini, fi, out, rec = (eff[s] for s in SECTIONS)

    if m["polygon"] is None:
        raise ConfigError("map.polygon is required (the pool outline in metres, map frame): "
                          "a run without a map cannot navigate")
    pool = pool_map_from({k: m[k] for k in ("polygon", "obstacles", "heading_deg")})
    heading = math.radians(_real(m["heading_deg"], "map.heading_deg"))

    mount = sonar_mount_from({k: so[k] for k in ("mount_xyz_m", "mount_yaw_deg", "clockwise")})
    device = so["device"]
    if device is not None and (not isinstance(device, str) or not device):
        raise ConfigError(f"sonar.device must be a serial path or udp:HOST:PORT, got {device!r}")
    sector = so["sector_grad"]
    if sector is not None:
        if not (isinstance(sector, list) and len(sector) == 2
                and all(isinstance(a, int) and 0 <= a < 400 for a in sector)):
            raise ConfigError(f"sonar.sector_grad must be [start, stop] head angles in 0..399, "
                              f"got {sector!r}")
        sector = (sector[0], sector[1])
    sonar = SonarSection(
        device=device,
        baudrate=_int(so["baudrate"], "sonar.baudrate", 1200, 3_000_000),
        range_m=_real(so["range_m"], "sonar.range_m", 0.75, 50.0),
        gain=_int(so["gain"], "sonar.gain", 0, 2),
        step_grad=_int(so["step_grad"], "sonar.step_grad", 1, 10),
        sector_grad=sector,
        mode=_choice(so["mode"], "sonar.mode", ("auto", "transducer", "auto_transmit")),
        transmit_frequency_khz=_int(so["transmit_frequency_khz"], "sonar.transmit_frequency_khz",
                                    500, 1000),
        speed_of_sound_m_s=_real(so["speed_of_sound_m_s"], "sonar.speed_of_sound_m_s", 1300.0, 1700.0),
        mount=mount,
        request_timeout_s=_real(so["request_timeout_s"], "sonar.request_timeout_s", 0.05, 10.0),
    )

    conn = mv["connection"]
    if not isinstance(conn, str) or not conn:
        raise ConfigError(f"mavlink.connection must be a pymavlink connection string, got {conn!r}")
    streams = mv["streams_hz"]
    if not isinstance(streams, dict) or not streams:
        raise ConfigError(f"mavlink.streams_hz must be a table of MESSAGE = rate_hz, got {streams!r}")
    streams = {str(k): _real(v, f"mavlink.streams_hz.{k}", 0.1, 400.0) for k, v in streams.items()}
    lat, lon = mv["origin_lat_deg"], mv["origin_lon_deg"]
    if (lat is None) != (lon is None):
        raise ConfigError("mavlink.origin_lat_deg and mavlink.origin_lon_deg go together: give both "
                          "or neither")
    origin = None
    if lat is not None:
        origin = (_real(lat, "mavlink.origin_lat_deg", -90.0, 90.0),
                  _real(lon, "mavlink.origin_lon_deg", -180.0, 180.0),
                  _real(mv["origin_alt_m"], "mavlink.origin_alt_m", -1000.0, 10000.0))
    source_system = _int(mv["source_system"], "mavlink.source_system", 1, 254)
    mavlink = MavlinkSection(
        connection=conn, baud=_int(mv["baud"], "mavlink.baud", 1200, 3_000_000),
        source_system=source_system,
        source_component=_int(mv["source_component"], "mavlink.source_component", 1, 255),
        streams_hz=streams, origin=origin,
        surface_pressure_hpa=_real(mv["surface_pressure_hpa"], "mavlink.surface_pressure_hpa", 1.0, 2000.0),
        water_density_kg_m3=_real(mv["water_density_kg_m3"], "mavlink.water_density_kg_m3", 900.0, 1100.0),
    )

    xy = ini["xy_m"]
    if xy is not None:
        if not (isinstance(xy, list) and len(xy) == 2):
            raise ConfigError(f"initial.xy_m must be [x, y] in metres (map frame), got {xy!r}")
        xy = (_real(xy[0], "initial.xy_m[0]"), _real(xy[1], "initial.xy_m[1]"))
        if not pool.contains(xy):
            raise ConfigError(f"initial.xy_m {list(xy)} is outside the map polygon")
    yaw = ini["yaw_deg"]
    initial = InitialSection(
        xy_m=xy,
        yaw_rad=None if yaw is None else math.radians(_real(yaw, "initial.yaw_deg")),
        sigma_m=_real(ini["sigma_m"], "initial.sigma_m", 1e-3, 100.0),
        yaw_sigma_rad=math.radians(_real(ini["yaw_sigma_deg"], "initial.yaw_sigma_deg", 0.01, 180.0)),
    )

    overrides = {}
    for k, v in fi.items():
        if k in DEFAULTS["filter"]:
            continue
        default = FILTER_KEYS[k]
        if isinstance(default, bool):
            ok = isinstance(v, bool)
        elif isinstance(default, int | float):
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            v = type(default)(v) if ok and isinstance(default, float) else v
            ok = ok and (isinstance(default, float) or isinstance(v, int))
        else:
            ok = isinstance(v, str)
        if not ok:
            raise ConfigError(f"filter.{k} must be a {type(default).__name__} like its default "
                              f"{default!r}, got {v!r}")
        overrides[k] = v
    filt = FilterSection(
        type=_choice(fi["type"], "filter.type", ("ekf", "pf")),
        extractor=_choice(fi["extractor"], "filter.extractor", ("robust", "paper")),
        particles=_int(fi["particles"], "filter.particles", 100, 200_000),
        seed=_int(fi["seed"], "filter.seed", 0, 2**63 - 1),
        overrides=overrides,
    )
    if out["max_sigma_m"] < out["converged_sigma_m"]:
        raise ConfigError(f"output.max_sigma_m ({out['max_sigma_m']!r}) must be ≥ output.converged_sigma_m "
                          f"({out['converged_sigma_m']!r})")
    output = OutputSection(
        rate_hz=_real(out["rate_hz"], "output.rate_hz", 4.0, 50.0),
        odometry=_bool(out["odometry"], "output.odometry"),
        converged_sigma_m=_real(out["converged_sigma_m"], "output.converged_sigma_m", 0.01, 100.0),
        max_sigma_m=_real(out["max_sigma_m"], "output.max_sigma_m", 0.01, 100.0),
        max_yaw_sigma_rad=math.radians(_real(out["max_yaw_sigma_deg"], "output.max_yaw_sigma_deg",
                                             0.01, 180.0)),
        roll_pitch_sigma_rad=math.radians(_real(out["roll_pitch_sigma_deg"],
                                                "output.roll_pitch_sigma_deg", 0.01, 90.0)),
    )
    path = rec["path"]
    if path is not None and not isinstance(path, str):
        raise ConfigError(f"record.path must be a file path, got {path!r}")
    if not isinstance(rec["dir"], str):
        raise ConfigError(f"record.dir must be a directory path, got {rec['dir']!r}")
    record = RecordSection(
        enabled=_bool(rec["enabled"], "record.enabled"), dir=rec["dir"], path=path,
        flush_period_s=_real(rec["flush_period_s"], "record.flush_period_s", 0.05, 10.0),
    )
    cfg = RunConfig(pool, heading, sonar, mavlink, initial, filt, output, record, eff)
    cfg.pipeline_config()  # the overrides must make a valid pipeline: fail now, not at run time
    cfg.motion_noise()
    return cfg


def _real(v: Any, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
        bounds = "" if (lo, hi) == (-math.inf, math.inf) else f" in [{lo:g}, {hi:g}]"
        raise ConfigError(f"{where} must be a finite number{bounds}, got {v!r}")
    return float(v)


def _int(v: Any, where: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{where} must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _bool(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{where} must be true or false, got {v!r}")
    return v


def _choice(v: Any, where: str, options: tuple[str, ...]) -> str:
    if v not in options:
        raise ConfigError(f"{where} must be one of {', '.join(map(repr, options))}, got {v!r}")
    return str(v)
