"""Configuration loading: TOML → frozen values, with one-line errors that name the key.

Only the ``[map]`` and ``[sonar]`` tables are read so far (the single-shot fix needs nothing else);
an unknown key in them is an error, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sonar.geometry import SonarMount
from sonar.poolmap import PoolMap


class ConfigError(ValueError):
    """A configuration file or value is unusable; the message names the key path and value."""


MAP_KEYS = {"polygon", "obstacles", "heading_deg"}
SONAR_KEYS = {
    "device", "baudrate", "range_m", "mount_xyz_m", "mount_yaw_deg", "clockwise",
    "speed_of_sound_m_s", "gain", "step_grad", "sector_grad",
}


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file raises ``ConfigError``."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {p} is not valid TOML: {e}") from None


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"unknown key {where}.{unknown[0]} (allowed: {', '.join(sorted(allowed))})")


def _points(value: Any, where: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where} must be a list of numbers, got {value!r}") from None
    if a.size == 0:
        return a.reshape((0, *shape_tail))
    if a.shape[1:] != shape_tail or not np.all(np.isfinite(a)):
        raise ConfigError(f"{where} must be finite points of shape (N, {', '.join(map(str, shape_tail))}), "
                          f"got {value!r}")
    return a


def pool_map_from(table: Mapping[str, Any], where: str = "map") -> PoolMap:
    """``[map]`` table → ``PoolMap``: ``polygon`` (metres, map frame), optional ``obstacles``."""
    _check_keys(table, MAP_KEYS, where)
    if "polygon" not in table:
        raise ConfigError(f"{where}.polygon is required (the pool outline in metres, map frame)")
    polygon = _points(table["polygon"], f"{where}.polygon", (2,))
    obstacles = _points(table.get("obstacles", []), f"{where}.obstacles", (2, 2))
    heading = table.get("heading_deg", 0.0)
    if not isinstance(heading, int | float) or not math.isfinite(heading):
        raise ConfigError(f"{where}.heading_deg must be a finite number, got {heading!r}")
    try:
        return PoolMap(polygon, obstacles)
    except ValueError as e:
        raise ConfigError(f"{where}.polygon: {e}") from None


def sonar_mount_from(table: Mapping[str, Any], where: str = "sonar") -> SonarMount:
    """``[sonar]`` table → ``SonarMount`` (``mount_yaw_deg``, ``clockwise``, ``mount_xyz_m``)."""
    _check_keys(table, SONAR_KEYS, where)
    clockwise = table.get("clockwise", True)
    if not isinstance(clockwise, bool):
        raise ConfigError(f"{where}.clockwise must be true or false, got {clockwise!r}")
    xyz = _points([table.get("mount_xyz_m", [0.0, 0.0, 0.0])], f"{where}.mount_xyz_m", (3,))[0]
    yaw = table.get("mount_yaw_deg", 0.0)
    if not isinstance(yaw, int | float) or not math.isfinite(yaw):
        raise ConfigError(f"{where}.mount_yaw_deg must be a finite number, got {yaw!r}")
    return SonarMount(float(yaw), clockwise, (float(xyz[0]), float(xyz[1]), float(xyz[2])))
