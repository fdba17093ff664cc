"""Scan assembly: full turns, back-and-forth sector sweeps, settings changes, empty pings."""

from pathlib import Path

import numpy as np
import pytest

from sonar.errors import ScanError
from sonar.geometry import SonarMount
from sonar.ping import Ping
from sonar.scan import Scan, ScanAssembler


def ping(t: int, angle: int, samples: int = 8, ticks: int = 222) -> Ping:
    return Ping(t, angle, ticks, np.full(samples, angle % 256, np.uint8))


def run(angles, **kw):
    asm = ScanAssembler(**kw)
    return list(asm.feed_all(ping(i * 1000, a) for i, a in enumerate(angles))), asm


def test_continuous_rotation_gives_full_turns_keeping_times():
    angles = [(100 + i) % 400 for i in range(1000)]
    scans, _ = run(angles)
    turns = [s for s in scans if s.kind == "turn"]
    assert len(turns) == 2
    assert all(s.n_pings == 400 for s in turns)
    assert turns[0].angle_grad[0] == 100 and turns[0].angle_grad[-1] == 99
    np.testing.assert_array_equal(turns[1].t_ns, np.arange(400, 800) * 1000)
    assert scans[-1].kind == "partial" and scans[-1].n_pings == 200
    assert turns[0].angular_span_grad() == 400


def test_multi_grad_steps_and_anticlockwise():
    angles = [(399 - 10 * i) % 400 for i in range(80)]
    scans, _ = run(angles)
    assert [s.kind for s in scans] == ["turn", "turn"]
    assert [s.n_pings for s in scans] == [40, 40]


def test_back_and_forth_sector_sweeps():
    sweep = list(range(150, 251))
    angles = sweep + sweep[-2::-1] + sweep[1:]
    scans, _ = run(angles)
    assert [s.kind for s in scans[:2]] == ["sector", "sector"]
    assert scans[0].angle_grad[0] == 150 and scans[0].angle_grad[-1] == 250
    assert scans[1].angle_grad[0] == 249 and scans[1].angle_grad[-1] == 150
    assert scans[2].angle_grad[0] == 151 and scans[2].angle_grad[-1] == 250


def test_settings_change_and_jump_cut_the_scan():
    asm = ScanAssembler()
    out = []
    for i in range(10):
        out += asm.feed(ping(i, i, ticks=88))
    for i in range(10, 20):
        out += asm.feed(ping(i, i))  # sample period 88 -> 222
    out += asm.feed(ping(20, 200))  # 180-grad jump
    out += asm.flush()
    assert [(s.kind, s.n_pings, s.sample_period_ticks) for s in out] == [
        ("partial", 10, 88),
        ("partial", 10, 222),
    ]


def test_empty_pings_are_counted_and_dropped():
    asm = ScanAssembler()
    for i in range(5):
        asm.feed(Ping(i, i, 222, np.zeros(0, np.uint8)))
    assert asm.dropped_empty == 5
    assert asm.flush() == []


def test_scan_rejects_mixed_settings_and_empty_input():
    with pytest.raises(ScanError, match="mixed settings"):
        Scan.from_pings([ping(0, 0, samples=8), ping(1, 1, samples=9)])
    with pytest.raises(ScanError, match="at least one"):
        Scan.from_pings([])


def test_ping_validates_angle():
    with pytest.raises(ScanError, match="400"):
        ping(0, 400)


def test_points_body_deskew():
    s = Scan.from_pings([ping(0, 0), ping(1, 100)])
    pts = s.points_body_m(np.array([0, 1]), np.array([1.0, 1.0]), SonarMount())
    np.testing.assert_allclose(pts, [[1, 0], [0, 1]], atol=1e-12)
    # The second ping was taken 0.5 m further forward: in the reference frame it is shifted.
    deskew = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    pts = s.points_body_m(np.array([0, 1]), np.array([1.0, 1.0]), SonarMount(), deskew)
    np.testing.assert_allclose(pts, [[1, 0], [0.5, 1]], atol=1e-12)


DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ping-viewer"


def _real_scans(name: str) -> list[Scan]:
    if not DATA.is_dir():
        pytest.skip("../shared/data is absent")
    from sonar.pingviewer import read_pingviewer

    return list(ScanAssembler().feed_all(read_pingviewer(DATA / name).pings()))


def test_real_sector_recording_gives_back_and_forth_sweeps():
    """pool-sector-5m.bin: 150–250 grad at 1 grad/step, reversing at each end (~4.9 sweeps)."""
    scans = _real_scans("pool-sector-5m.bin")
    sectors = [s for s in scans if s.kind == "sector"]
    # The recording starts mid-sweep (at 203 grad, after 2 pings at other settings): 1 + 4 sweeps.
    assert len(sectors) == 5
    assert (sectors[0].angle_grad[0], sectors[0].angle_grad[-1]) == (203, 250)
    sectors = sectors[1:]
    for s in sectors:
        assert s.sample_period_ticks == 222 and s.n_samples == 1200
        assert {int(s.angle_grad.min()), int(s.angle_grad.max())} <= {150, 151, 249, 250}
        assert 99 <= s.n_pings <= 101
        assert np.all(np.diff(s.t_ns) > 0)
    directions = [int(np.sign(s.angle_grad[-1] - s.angle_grad[0])) for s in sectors]
    assert all(a == -b for a, b in zip(directions, directions[1:], strict=False))


def test_real_full_turn_recording_gives_turns():
    """full-turn-10m-in-air.bin: revolutions of 400, 402 and 337 pings at 444 ticks."""
    scans = _real_scans("full-turn-10m-in-air.bin")
    turns = [s for s in scans if s.kind == "turn"]
    assert [s.n_pings for s in turns] == [400, 402]
    assert all(s.sample_period_ticks == 444 and s.angular_span_grad() == 400 for s in turns)
    assert scans[-1].kind == "partial" and scans[-1].n_pings == 337
