"""Config loading: a good file loads; a bad key or value fails with one line naming it."""

from pathlib import Path

import pytest

from navfilter.runtime.config import ConfigError, pool_map_from, read_toml, sonar_mount_from

EXAMPLE = Path(__file__).resolve().parents[1] / "navfilter" / "data" / "paper-pool.toml"


def test_example_config_loads():
    cfg = read_toml(EXAMPLE)
    pool = pool_map_from(cfg["map"])
    assert pool.polygon_m.shape == (4, 2)
    mount = sonar_mount_from(cfg["sonar"])
    assert mount.clockwise and mount.mount_yaw_deg == 0.0


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"polygon": [[0, 0], [1, 0], [1, 1]], "polgon": 1}, "unknown key map.polgon"),
        ({}, "map.polygon is required"),
        ({"polygon": [[0, 0], [1, 0]]}, "3 vertices"),
        ({"polygon": "square"}, "map.polygon"),
        ({"polygon": [[0, 0], [1, 0], [1, 1]], "heading_deg": "north"}, "map.heading_deg"),
        ({"polygon": [[0, 0], [1, 0], [1, 1]], "obstacles": [[1, 2]]}, "map.obstacles"),
    ],
)
def test_bad_map_is_refused_with_the_key(table, message):
    with pytest.raises(ConfigError, match=message):
        pool_map_from(table)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"clockwise": "yes"}, "sonar.clockwise"),
        ({"mount_xyz_m": [0, 0]}, "sonar.mount_xyz_m"),
        ({"mount_yaw_deg": float("nan")}, "sonar.mount_yaw_deg"),
        ({"mount_yaww_deg": 0}, "unknown key sonar.mount_yaww_deg"),
    ],
)
def test_bad_sonar_is_refused_with_the_key(table, message):
    with pytest.raises(ConfigError, match=message):
        sonar_mount_from(table)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        read_toml(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[map\npolygon = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        read_toml(bad)
