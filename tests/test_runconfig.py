"""Run config: the documented example loads; every key is checked; overrides and the effective TOML."""

import math
import re
import tomllib
from pathlib import Path

import pytest

from navfilter.runtime.runconfig import DEFAULTS, ConfigError, load_run_config, parse_run_config, parse_set

EXAMPLE = Path(__file__).resolve().parents[1] / "navfilter" / "data" / "example-run.toml"
MAP = {"map": {"polygon": [[0, 0], [25, 0], [25, 7], [0, 7]]}}


def test_example_loads_and_documents_every_key():
    cfg = load_run_config(EXAMPLE)
    assert cfg.sonar.range_m == 15.0 and cfg.mavlink.connection == "tcp:127.0.0.1:5777"
    assert cfg.mavlink.source_system == 1 and cfg.mavlink.source_component == 197
    assert cfg.mavlink.origin == (47.3977, 8.5456, 400.0)
    assert cfg.output.rate_hz == 10.0 and cfg.initial.xy_m is None
    text = EXAMPLE.read_text()
    for section, keys in DEFAULTS.items():
        assert f"[{section}]" in text
        for key in keys:
            # Set or shown commented out, with a comment above it.
            assert re.search(rf"^#? ?{key} = ", text, re.M), f"{section}.{key} is not documented"


def test_defaults_fill_in_and_effective_toml_round_trips():
    cfg = parse_run_config(MAP)
    assert cfg.mavlink.connection == "tcp:127.0.0.1:5777"  # BlueOS's internal link
    assert cfg.filter.type == "ekf" and cfg.record.dir == "logs"
    again = parse_run_config(tomllib.loads(cfg.to_toml()))
    assert again.table == cfg.table
    assert again.pipeline_config().mount == cfg.pipeline_config().mount
    assert (again.pool.polygon_m == cfg.pool.polygon_m).all()


def test_overrides_and_set():
    assert parse_set("filter.compass_sigma_rad=0.01") == ("filter", "compass_sigma_rad", 0.01)
    assert parse_set("filter.type=pf") == ("filter", "type", "pf")
    assert parse_set("sonar.sector_grad=[300, 100]") == ("sonar", "sector_grad", [300, 100])
    cfg = load_run_config(EXAMPLE, {("filter", "type"): "pf", ("filter", "wall_sigma_m"): 0.02,
                                    ("initial", "xy_m"): [21, 3], ("initial", "yaw_deg"): 90})
    pc = cfg.pipeline_config()
    assert pc.sector_grad == 20  # the particle filter's defaults
    assert pc.wall_sigma_m == 0.02 and pc.initial_xy_m == (21.0, 3.0)
    assert pc.initial_yaw_rad == pytest.approx(math.pi / 2)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({("filter", "bogus"): 1}, "unknown key filter.bogus"),
        ({("sonar", "baudrate"): 9_000_000}, "sonar.baudrate"),
        ({("sonar", "range_m"): math.nan}, "sonar.range_m"),
        ({("sonar", "sector_grad"): [0, 400]}, "sonar.sector_grad"),
        ({("sonar", "mode"): "fast"}, "sonar.mode"),
        ({("mavlink", "origin_lon_deg"): None, ("mavlink", "origin_lat_deg"): 1.0}, "go together"),
        ({("mavlink", "streams_hz"): {"ATTITUDE": -1}}, "mavlink.streams_hz.ATTITUDE"),
        ({("filter", "compass_sigma_rad"): "x"}, "filter.compass_sigma_rad"),
        ({("filter", "wall_sigma_m"): -1.0}, "wall_sigma_m"),
        ({("filter", "pf_tracking_sigma_m"): -0.03}, "pf_tracking_sigma_m"),
        ({("filter", "pf_tracking_sigma_m"): 0.001}, "pf_tracking_sigma_m must be 0 (off) or ≥ 0.01"),
        ({("filter", "pf_tracking_k"): 0.5}, "pf_tracking_k"),
        ({("filter", "type"): "ukf"}, "filter.type"),
        ({("initial", "xy_m"): [100, 3]}, "outside the map"),
        ({("output", "rate_hz"): 2}, "output.rate_hz"),
        ({("map", "polygon"): None}, "map.polygon is required"),
    ],
)
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError, match=re.escape(message)) as e:
        load_run_config(EXAMPLE, override)
    assert "\n" not in str(e.value)


def test_unknown_section_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[maps]\npolygon = []\n")
    with pytest.raises(ConfigError, match=r"unknown section \[maps\]"):
        load_run_config(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_run_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        parse_set("filter")


@pytest.mark.parametrize("sigma", [0.03, 0.06, 0.0])
def test_pf_tracking_field_comes_from_the_config(sigma):
    """``filter.pf_tracking_sigma_m`` (a real sonar's echo spread) makes the particle filter's
    tracking field, at a grid of σ / 2; 0 leaves AMCL's field alone."""
    from navfilter.runtime.navigator import build_pipeline

    cfg = load_run_config(EXAMPLE, {("filter", "type"): "pf", ("filter", "particles"): 100,
                                    ("filter", "pf_tracking_sigma_m"): sigma})
    field = build_pipeline(cfg).estimator.tracking_field
    if sigma == 0.0:
        assert field is None
    else:
        assert (field.sigma_hit_m, field.tempering_k, field.resolution_m) == (sigma, 3.0, sigma / 2)
