"""navfilter.runtime.recorder: a log with every record type, written from real objects (simulated
pings and their device_data frames, pymavlink frames, an EKF's beliefs and update reports, the line
extractor's features and a pose fix), read back with the stock mcap reader and with LogFile:
identical messages, JSON floats bit for bit, protobuf through mcap_protobuf's DecoderFactory, the
Foxglove views against their geometry, metadata, bad paths, a failing disk, threads."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import os
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from imu.decode import AttitudeSample
from navfilter.core.ekf import EkfEstimator
from navfilter.core.gating import chi2_gate
from navfilter.core.measurement import Measurement, UpdateReport, WallLine
from navfilter.core.motion import ImuDrivenPlanar
from navfilter.core.state import DIM, Belief, State
from navfilter.fusion.pipeline import StepOutput
from navfilter.runtime.logfile import LogFile
from navfilter.runtime.recorder import ELLIPSE_K, FORMAT, RAW_ENCODING, TOPICS, Recorder, RecorderError
from sonar.features import Extraction
from sonar.geometry import SonarMount, rotation, sample_ranges_m
from sonar.lines import extract_features
from sonar.messages import DeviceData
from sonar.ping import Ping
from sonar.poolmap import PoolMap
from sonar.posefix import pose_fix
from sonar.sim import SonarSimConfig, SonarSimulator, static_trajectory

MS = 1_000_000
POOL = PoolMap(np.array([[0, 0], [25, 0], [25, 7], [0, 7]], float), np.array([[[10, 2], [11, 3]]], float))
MOUNT = SonarMount(mount_yaw_deg=20.0, clockwise=False, mount_xyz_m=(0.25, -0.05, 0.1))
CONFIG_TOML = '[map]\npolygon = [[0, 0], [25, 0], [25, 7], [0, 7]]\nnote = "pool — 25 × 7 m"\n'


def frame_of(p: Ping) -> bytes:
    return DeviceData(mode=1, gain_setting=p.gain_setting, angle=p.angle_grad,
                      transmit_duration=p.transmit_duration_us, sample_period=p.sample_period_ticks,
                      transmit_frequency=p.transmit_frequency_khz, number_of_samples=p.n_samples,
                      data=p.intensities.tobytes()).encode(2, 0)


@dataclass
class Written:
    """What the fixture wrote, in call order, to compare the file against."""

    path: Path
    pings: list[Ping] = field(default_factory=list)
    sonar_frames: list[tuple[int, bytes]] = field(default_factory=list)
    mavlink_frames: list[tuple[int, bytes]] = field(default_factory=list)
    attitudes: list[AttitudeSample] = field(default_factory=list)
    outputs: list[StepOutput] = field(default_factory=list)
    reports: list[tuple[int, tuple[UpdateReport, ...]]] = field(default_factory=list)
    extraction: Extraction | None = None
    vpe: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    topic_counts: dict[str, int] = field(default_factory=dict)


def _start_belief() -> Belief:
    x = np.zeros(DIM)
    x[[State.X, State.Y, State.YAW, State.Z]] = [21.0, 3.0, 0.1, 1.5]
    P = np.diag([0.3, 0.2, math.radians(4), 0.05, 0.05, math.radians(3), 0.02, 0.02, 0.1]) ** 2
    P[0, 1] = P[1, 0] = 0.4 * 0.3 * 0.2
    return Belief(0, x, P)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Written:
    path = tmp_path_factory.mktemp("rec") / "logs" / "run.mcap"
    w = Written(path)
    sim = SonarSimulator(POOL, SonarSimConfig(range_m=5.0, step_grad=4), MOUNT, rng=np.random.default_rng(7))
    truth = static_trajectory(21.0, 3.0, 0.1)
    scan = sim.turn(truth, t0_ns=1_000 * MS)
    pings = [scan_ping for scan_ping in sim.sweep(truth, 1_000 * MS, list(range(0, 400, 4)))]
    ext = extract_features(scan, MOUNT)
    w.extraction = dataclasses.replace(ext, fix=pose_fix(ext, POOL, yaw_prior_rad=0.1))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    ekf = EkfEstimator(ImuDrivenPlanar(), _start_belief())
    walls = [WallLine.from_segment(wall.p0, wall.p1) for wall in POOL.walls]
    rng = np.random.default_rng(3)
    with Recorder(path, config_toml=CONFIG_TOML, metadata={"mode": "test", "version": "9.9.9-test"},
                  chunk_size=16 * 1024) as rec:
        rec.map(POOL, 900 * MS)
        for k, p in enumerate(pings):
            t = p.t_ns
            frame = frame_of(p)
            rec.raw("sonar", t, frame)
            w.sonar_frames.append((t, frame))
            rec.ping(p, MOUNT, 1500.0)
            w.pings.append(p)
            for j in range(4):
                tm = t + j * 7 * MS
                data = mavlink.MAVLink_attitude_message(tm // MS, *rng.normal(0, 0.1, 6).tolist()).pack(mav)
                msg = parser.parse_char(data)  # the sample holds what the wire carried (float32)
                rec.raw("mavlink", tm, data)
                w.mavlink_frames.append((tm, data))
                s = AttitudeSample(tm, msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed,
                                   msg.yawspeed, "ATTITUDE")
                if k == 5 and j == 0:  # AHRS2 carries no rates: NaN in the sample, null in the log
                    s = AttitudeSample(tm, msg.roll, msg.pitch, msg.yaw, math.nan, math.nan, math.nan,
                                       "AHRS2")
                rec.attitude(s)
                w.attitudes.append(s)
            # Real update reports from the core: a wall seen where it is, and a ghost one gated out.
            wall = walls[k % len(walls)]
            truth_x = ekf.belief.x
            R = np.diag([0.05, math.radians(2)]) ** 2
            reps = (ekf.update(Measurement(t, wall.h(truth_x) + rng.normal(0, 0.01, 2), R, wall,
                                           f"wall:{k % 4}", chi2_gate(2))),
                    ekf.update(Measurement(t, wall.h(truth_x) + [2.0, 0.0], R, wall, "wall:ghost",
                                           chi2_gate(2))),
                    ekf.update(Measurement(t, np.array([math.nan, 0.0]), R, wall, "wall:nan", chi2_gate(2))))
            out = StepOutput(t, dataclasses.replace(ekf.belief, t_ns=t), reps, fixed=k % 10 != 3)
            rec.estimate(out, math.radians(30.0))
            w.outputs.append(out)
            rec.reports(t, reps)
            w.reports.append((t, reps))
            fields = {"usec": t // 1000, "x": float(out.belief.x[0]), "y": float(out.belief.x[1]), "z": 1.5,
                      "roll": 0.0, "pitch": 0.0, "yaw": float(out.belief.x[2]),
                      "covariance": [0.01 * (i + 1) for i in range(21)], "reset_counter": 0}
            rec.vpe(t, fields)
            w.vpe.append((t, fields))
            rec.truth(t, 21.0, 3.0, 0.1, 1.0)
        t_end = pings[-1].t_ns
        rec.odometry(t_end, {"time_usec": t_end // 1000, "x": 1.0, "q": [1.0, 0.0, 0.0, 0.0], "quality": 80})
        rec.features(t_end, w.extraction, (21.0, 3.0, 0.1))
        rec.event(t_end, "fix", {"count": np.int64(3), "xy": np.array([21.0, 3.0]), "why": "first fix",
                                 "nis": float("nan")})
        w.counters = rec.counters
        w.topic_counts = rec.topic_counts
    return w


def stock_messages(path: Path, decoded: bool = False) -> list[tuple[Any, ...]]:
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        if decoded:
            return [(c.topic, m, d) for _s, c, m, d in
                    r.iter_decoded_messages(topics=[t for t, v in TOPICS.items() if v[0] == "protobuf"],
                                            log_time_order=False)]
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _s, c, m in r.iter_messages(log_time_order=False)]


def by_topic(path: Path, topic: str) -> list[Any]:
    lf = LogFile.open(path)
    return list(lf.messages([topic]))


# ------------------------------------------------------------------------------------------
# The file as a whole
# ------------------------------------------------------------------------------------------


def test_stock_reader_and_logfile_read_the_same_messages(written: Written) -> None:
    stock = stock_messages(written.path)
    lf = LogFile.open(written.path)
    mine = [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data) for m in lf.messages()]
    assert mine == stock
    assert len(mine) == written.counters["messages"] == sum(written.topic_counts.values())
    rep = lf.report
    assert rep.complete and rep.bytes_lost == 0 and rep.chunks_corrupt == 0 and rep.problems == ()
    assert rep.navfilter_log and rep.messages == len(mine)
    assert rep.chunks > 5  # 16 kB chunks: the file is really chunked
    assert rep.last_log_time_ns == max(m[1] for m in mine)
    # Every topic of TOPICS was written, with the advertised encodings and schema names.
    assert set(lf.topics) == set(TOPICS)
    for topic, (encoding, schema_name, _se, _cls) in TOPICS.items():
        assert lf.topics[topic] == (schema_name, encoding)
    # Per channel the sequence is the running count, and log time = publish time.
    seqs: dict[str, list[int]] = {}
    for topic, t_log, t_pub, seq, _ in mine:
        seqs.setdefault(topic, []).append(seq)
        assert t_log == t_pub
    assert all(v == list(range(len(v))) for v in seqs.values())


def test_summary_statistics_and_schemas(written: Written) -> None:
    with open(written.path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == written.counters["messages"]
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == set(TOPICS)
    for topic, (encoding, schema_name, schema_encoding, _cls) in TOPICS.items():
        ch = topics[topic]
        assert ch.message_encoding == encoding
        if not schema_name:
            assert ch.schema_id == 0 and encoding == RAW_ENCODING
            continue
        schema = summary.schemas[ch.schema_id]
        assert (schema.name, schema.encoding) == (schema_name, schema_encoding)
        if schema_encoding == "jsonschema":
            js = json.loads(schema.data)
            assert js["type"] == "object" and js["title"] == schema_name
    # One schema per type, shared by the channels that use it (/map, /filter/pose_cov, /sonar/features).
    assert len(summary.schemas) == len({v[1] for v in TOPICS.values() if v[1]})


def _check_schema(value: Any, schema: dict[str, Any], where: str) -> None:
    """The subset of JSON Schema the recorder's schemas use: type, properties, required, items,
    additionalProperties false, min/maxItems."""
    types = schema.get("type")
    if types is not None:
        allowed = types if isinstance(types, list) else [types]
        kinds = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
        ok = any((t == "number" and isinstance(value, int | float) and not isinstance(value, bool))
                 or (t == "integer" and isinstance(value, int) and not isinstance(value, bool))
                 or (t in kinds and isinstance(value, kinds[t])) for t in allowed)
        assert ok, f"{where}: {value!r} is not {allowed}"
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            assert key in value, f"{where}: missing {key}"
        if schema.get("additionalProperties") is False:
            assert set(value) <= set(props), f"{where}: undeclared {set(value) - set(props)}"
        for key, v in value.items():
            if key in props:
                _check_schema(v, props[key], f"{where}.{key}")
    if isinstance(value, list):
        if "minItems" in schema:
            assert schema["minItems"] <= len(value) <= schema["maxItems"], where
        for i, v in enumerate(value):
            _check_schema(v, schema.get("items", {}), f"{where}[{i}]")


def test_every_json_message_matches_its_schema(written: Written) -> None:
    with open(written.path, "rb") as f:
        r = make_reader(f)
        schemas = {sid: json.loads(s.data) for sid, s in r.get_summary().schemas.items()  # type: ignore[union-attr]
                   if s.encoding == "jsonschema"}
        n = 0
        for s, c, m in r.iter_messages(log_time_order=False):
            if c.message_encoding == "json":
                assert s is not None
                _check_schema(json.loads(m.data), schemas[s.id], c.topic)
                n += 1
    assert n > 500


# ------------------------------------------------------------------------------------------
# Raw bytes and exact JSON
# ------------------------------------------------------------------------------------------


def test_raw_channels_hold_the_bytes_verbatim(written: Written) -> None:
    sonar = by_topic(written.path, "/raw/sonar")
    assert [(m.log_time_ns, m.data) for m in sonar] == written.sonar_frames
    mav = by_topic(written.path, "/raw/mavlink")
    assert [(m.log_time_ns, m.data) for m in mav] == written.mavlink_frames
    # The recorded bytes still parse as the MAVLink they were.
    parser = mavlink.MAVLink(None)
    msgs = [parser.parse_char(m.data) for m in mav]
    assert all(msg is not None and msg.get_type() == "ATTITUDE" for msg in msgs)
    assert [msg.roll for msg in msgs if msg is not None] == [a.roll_rad for a in written.attitudes]


def _bits(a: Any) -> list[int]:
    return np.asarray(a, dtype=np.float64).view(np.uint64).ravel().tolist()


def test_estimates_decode_to_the_same_floats_bit_for_bit(written: Written) -> None:
    lf = LogFile.open(written.path)
    recs = [lf.decode_json(m) for m in lf.messages(["/filter/estimate"])]
    assert len(recs) == len(written.outputs)
    for rec, out in zip(recs, written.outputs, strict=True):
        assert rec["t_ns"] == out.t_ns and rec["fixed"] == out.fixed
        assert _bits(rec["x"]) == _bits(out.belief.x)
        assert _bits(rec["P"]) == _bits(out.belief.P)
        assert np.asarray(rec["P"]).shape == (DIM, DIM)
        assert rec["map_heading_rad"] == math.radians(30.0)


def test_update_reports_attitude_vpe_events_decode_exactly(written: Written) -> None:
    lf = LogFile.open(written.path)
    ups = [lf.decode_json(m) for m in lf.messages(["/filter/updates"])]
    assert len(ups) == len(written.reports)
    n_rejected = 0
    for rec, (t, reps) in zip(ups, written.reports, strict=True):
        assert rec["t_ns"] == t and len(rec["reports"]) == len(reps) == 3
        for r, rep in zip(rec["reports"], reps, strict=True):
            assert (r["landmark_id"], r["accepted"], r["reason"]) == (rep.landmark_id, rep.accepted,
                                                                      rep.reason)
            if np.all(np.isfinite(rep.innovation)):
                assert _bits(r["innovation"]) == _bits(rep.innovation)
                assert _bits(r["S"]) == _bits(rep.S)
                assert _bits(r["nis"]) == _bits(rep.nis)
            else:  # the non-finite measurement: NaN cannot be JSON, so null
                assert r["innovation"] == [None] * len(rep.innovation) and r["nis"] is None
            n_rejected += not r["accepted"]
    assert n_rejected >= 2 * len(ups)  # the ghost and the NaN wall of every step
    assert any(r["reports"][0]["accepted"] for r in ups)
    atts = [lf.decode_json(m) for m in lf.messages(["/autopilot/attitude"])]
    assert len(atts) == len(written.attitudes)
    for rec, s in zip(atts, written.attitudes, strict=True):
        expected = {k: (None if isinstance(v, float) and math.isnan(v) else v)
                    for k, v in dataclasses.asdict(s).items()}
        assert rec == expected
    assert sum(rec["rollspeed_rad_s"] is None for rec in atts) == 1
    vpes = [lf.decode_json(m) for m in lf.messages(["/mavlink/vpe_sent"])]
    assert vpes == [{"t_ns": t, **f} for t, f in written.vpe]
    (ev,) = [lf.decode_json(m) for m in lf.messages(["/events"])]
    assert ev["kind"] == "fix"
    assert ev["detail"] == {"count": 3, "xy": [21.0, 3.0], "why": "first fix", "nis": None}
    (odo,) = [lf.decode_json(m) for m in lf.messages(["/mavlink/odometry_sent"])]
    assert odo["quality"] == 80 and odo["q"] == [1.0, 0.0, 0.0, 0.0]


def test_extraction_json_keeps_every_number(written: Written) -> None:
    lf = LogFile.open(written.path)
    (rec,) = [lf.decode_json(m) for m in lf.messages(["/sonar/extraction"])]
    ext = written.extraction
    assert ext is not None and ext.walls and ext.fix is not None and ext.fix.best is not None
    assert len(rec["walls"]) == len(ext.walls) and len(rec["corners"]) == len(ext.corners)
    for r, wf in zip(rec["walls"], ext.walls, strict=True):
        assert _bits([r["distance_m"], r["normal_rad"]]) == _bits([wf.distance_m, wf.normal_rad])
        assert _bits(r["cov"]) == _bits(wf.cov) and _bits(r["endpoints_m"]) == _bits(wf.endpoints_m)
        assert r["n_points"] == wf.n_points and r["t_ns"] == wf.t_ns
    for r, cf in zip(rec["corners"], ext.corners, strict=True):
        assert _bits(r["xy_m"]) == _bits(cf.xy_m) and r["walls"] == list(cf.walls)
    best = rec["fix"]["best"]
    assert _bits([best["x_m"], best["y_m"], best["yaw_rad"]]) == _bits(
        [ext.fix.best.x_m, ext.fix.best.y_m, ext.fix.best.yaw_rad])
    assert rec["fix"]["ok"] and rec["n_points"] == len(ext.points_m)


# ------------------------------------------------------------------------------------------
# Foxglove views, decoded with mcap_protobuf's DecoderFactory
# ------------------------------------------------------------------------------------------


def test_laser_scans_follow_the_ping_geometry(written: Written) -> None:
    scans = [d for topic, _m, d in stock_messages(written.path, decoded=True) if topic == "/sonar/ping"]
    assert len(scans) == len(written.pings)
    for scan, p in zip(scans, written.pings, strict=True):
        assert scan.frame_id == "sonar"
        assert scan.timestamp.seconds * 10**9 + scan.timestamp.nanos == p.t_ns
        bearing = float(MOUNT.bearing_rad(p.angle_grad))
        assert scan.start_angle == scan.end_angle == bearing
        # One echo per bin of 12 samples: its strongest sample, at that sample's centre range.
        r = sample_ranges_m(p.n_samples, p.sample_period_ticks, 1500.0)
        width = math.ceil(p.n_samples / 100)
        assert len(scan.ranges) == len(scan.intensities) == p.n_samples // width
        for b, (rng_m, inten) in enumerate(zip(scan.ranges, scan.intensities, strict=True)):
            seg = p.intensities[b * width:(b + 1) * width]
            i = b * width + int(np.argmax(seg))
            assert inten == float(seg.max()) and rng_m == r[i]


def test_transforms_poses_and_ellipses(written: Written) -> None:
    dec = stock_messages(written.path, decoded=True)
    tfs = [d for topic, _m, d in dec if topic == "/tf"]
    sonar_tf = [t for t in tfs if t.child_frame_id == "sonar"]
    assert len(sonar_tf) == 1 and sonar_tf[0].parent_frame_id == "body"
    tr = sonar_tf[0].translation
    assert (tr.x, tr.y, tr.z) == MOUNT.mount_xyz_m
    poses = [(m.log_time, d) for topic, m, d in dec if topic == "/filter/pose"]
    covs = {m.log_time: d for topic, m, d in dec if topic == "/filter/pose_cov"}
    body_tf = {m.log_time: d for topic, m, d in dec if topic == "/tf" and d.child_frame_id == "body"}
    outs = {o.t_ns: o for o in written.outputs}
    # The Foxglove views follow the default display period (0.1 s of estimate time) and every
    # change of `fixed`; pings are 48.8 ms apart, so about one estimate in three is drawn.
    shown, last = [], None
    for o in written.outputs:
        if last is None or o.fixed != last[1] or o.t_ns - last[0] >= 100 * MS:
            shown.append(o.t_ns)
            last = (o.t_ns, o.fixed)
    assert [t for t, _ in poses] == shown == sorted(covs) == sorted(body_tf)
    assert len(written.outputs) / 4 < len(shown) < len(written.outputs) / 2
    for t, pose in poses:
        o = outs[t]
        x = o.belief.x
        q = pose.pose.orientation
        assert pose.frame_id == "map" and (pose.pose.position.x, pose.pose.position.y) == (x[0], x[1])
        assert pose.pose.position.z == x[State.Z]
        assert math.isclose(2.0 * math.atan2(q.z, q.w), x[State.YAW], abs_tol=1e-12)
        tf = body_tf[t]
        assert (tf.parent_frame_id, tf.translation.x, tf.translation.y) == ("map", x[0], x[1])
        cyl = covs[t].entities[0].cylinders[0]
        lam, vec = np.linalg.eigh(o.belief.P[:2, :2])
        assert math.isclose(cyl.size.x, 2 * ELLIPSE_K * math.sqrt(lam[1]), rel_tol=1e-9)
        assert math.isclose(cyl.size.y, 2 * ELLIPSE_K * math.sqrt(lam[0]), rel_tol=1e-9)
        major = 2.0 * math.atan2(cyl.pose.orientation.z, cyl.pose.orientation.w)
        assert abs(math.sin(major - math.atan2(vec[1, 1], vec[0, 1]))) < 1e-9  # same axis, either sign
        assert (cyl.color.r > cyl.color.b) == (not o.fixed)
    # The fixed flag changes at k % 10 == 3: those estimates are all displayed.
    changed = [o.t_ns for a, o in zip(written.outputs, written.outputs[1:], strict=False)
               if a.fixed != o.fixed]
    assert changed and all(t in covs for t in changed)
    truths = [d for topic, _m, d in dec if topic == "/truth/pose"]
    assert len(truths) == len(written.pings)
    assert all((d.pose.position.x, d.pose.position.y, d.pose.position.z) == (21.0, 3.0, 1.0) for d in truths)
    assert math.isclose(2.0 * math.atan2(truths[0].pose.orientation.z, truths[0].pose.orientation.w), 0.1,
                        abs_tol=1e-15)


def test_map_and_features_scenes(written: Written) -> None:
    dec = stock_messages(written.path, decoded=True)
    (scene,) = [d for topic, _m, d in dec if topic == "/map"]
    ent = scene.entities[0]
    assert ent.frame_id == "map" and len(ent.lines) == 2  # walls, obstacles
    pts = np.array([[p.x, p.y] for line in ent.lines for p in line.points]).reshape(-1, 2, 2)
    np.testing.assert_array_equal(pts, POOL.segments_m)
    (feat,) = [d for topic, _m, d in dec if topic == "/sonar/features"]
    ext = written.extraction
    assert ext is not None
    fe = feat.entities[0]
    assert fe.frame_id == "map"
    R, t = rotation(0.1), np.array([21.0, 3.0])
    drawn = np.array([[p.x, p.y] for p in fe.lines[0].points]).reshape(-1, 2, 2)
    expected = np.array([np.asarray(w.endpoints_m) @ R.T + t for w in ext.walls])
    np.testing.assert_allclose(drawn, expected, rtol=0, atol=1e-12)
    centres = np.array([[c.pose.position.x, c.pose.position.y] for c in fe.cylinders])
    np.testing.assert_allclose(centres, [R @ c.xy_m + t for c in ext.corners], rtol=0, atol=1e-12)
    (cloud,) = [d for topic, _m, d in dec if topic == "/sonar/echo_points"]
    got = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 2)
    assert cloud.point_stride == 8 and [f.name for f in cloud.fields] == ["x", "y"]
    np.testing.assert_allclose(got, ext.points_m @ R.T + t, rtol=0, atol=2e-6)  # float32 at ~25 m


# ------------------------------------------------------------------------------------------
# Metadata
# ------------------------------------------------------------------------------------------


def test_metadata_records_config_version_and_revision(written: Written) -> None:
    lf = LogFile.open(written.path)
    assert lf.metadata["config"] == {"toml": CONFIG_TOML}
    info = lf.metadata["navfilter"]
    assert info["format"] == FORMAT and info["mode"] == "test"
    assert info["version"] == "9.9.9-test"  # the caller's keys win over the defaults
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        head = "unknown"
    assert info["git_revision"] == head
    assert info["started_utc"].endswith("+00:00") and int(info["started_unix_ns"]) > 1.7e18
    assert lf.library.startswith("navfilter/") and "mcap-python/" in lf.library
    closed = lf.metadata["navfilter.closed"]
    assert int(closed["messages"]) == written.counters["messages"]
    assert int(closed["messages:/raw/sonar"]) == len(written.sonar_frames)


def test_default_version_comes_from_the_package(tmp_path: Path) -> None:
    with Recorder(tmp_path / "a.mcap", config_toml="", metadata={}) as rec:
        rec.raw("sonar", 5, b"abc")
    info = LogFile.open(tmp_path / "a.mcap").metadata["navfilter"]
    assert info["version"] == importlib.metadata.version("navfilter")


# ------------------------------------------------------------------------------------------
# Bad input, failures, threads
# ------------------------------------------------------------------------------------------


def test_bad_paths_and_arguments_give_one_line_errors(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    Recorder(p, config_toml="", metadata={}).close()
    with pytest.raises(RecorderError, match="already exists") as e1:
        Recorder(p, config_toml="", metadata={})
    with Recorder(p, config_toml="", metadata={}, overwrite=True) as rec:
        rec.raw("mavlink", 1, b"x")
    assert len(list(LogFile.open(p).messages())) == 1
    blocker = tmp_path / "afile"
    blocker.write_text("not a directory")
    with pytest.raises(RecorderError, match="cannot create log") as e2:
        Recorder(blocker / "sub" / "x.mcap", config_toml="", metadata={})
    with pytest.raises(RecorderError, match="flush_period_s") as e3:
        Recorder(tmp_path / "y.mcap", config_toml="", metadata={}, flush_period_s=0.0)
    with pytest.raises(RecorderError, match="compression") as e4:
        Recorder(tmp_path / "y.mcap", config_toml="", metadata={}, compression="gzip")  # type: ignore[arg-type]
    for e in (e1, e2, e3, e4):
        assert "\n" not in str(e.value)
    assert not (tmp_path / "y.mcap").exists()


def test_after_close_and_bad_times_messages_are_dropped_and_counted(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "c.mcap", config_toml="", metadata={})
    rec.raw("sonar", 10, b"a")
    rec.raw("sonar", -1, b"b")
    rec.raw("usb", 11, b"c")  # type: ignore[arg-type]
    rec.close()
    rec.close()  # idempotent
    rec.raw("sonar", 12, b"d")
    rec.maybe_flush(10**12)
    c = rec.counters
    assert (c["messages"], c["bad_time"], c["encode_errors"], c["dropped"]) == (1, 1, 1, 1)
    assert rec.closed and not rec.failed
    assert [m.data for m in LogFile.open(tmp_path / "c.mcap").messages()] == [b"a"]


def test_concurrent_writers_keep_every_message(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    n = 2000
    with Recorder(path, config_toml="", metadata={}, chunk_size=4096, flush_period_s=0.01) as rec:
        def writer(source: Any, tag: bytes) -> None:
            for i in range(n):
                rec.raw(source, 10**9 + i * 10**6, tag + i.to_bytes(4, "little"))
        threads = [threading.Thread(target=writer, args=("sonar", b"S")),
                   threading.Thread(target=writer, args=("mavlink", b"M"))]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    msgs = list(LogFile.open(path).messages())
    for topic, tag in (("/raw/sonar", b"S"), ("/raw/mavlink", b"M")):
        mine = [m for m in msgs if m.topic == topic]
        assert [m.data for m in mine] == [tag + i.to_bytes(4, "little") for i in range(n)]
        assert [m.sequence for m in mine] == list(range(n))
    assert stock_messages(path) == [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data)
                                    for m in msgs]


FULL_DISK = r"""
import resource, signal, sys
from navfilter.runtime.recorder import Recorder
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)       # writes past the limit fail with EFBIG instead
resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))
rec = Recorder(sys.argv[1], config_toml="", metadata={}, chunk_size=8192, compression="none")
for i in range(2000):                               # 2000 x 1224 B: far past the limit
    rec.raw("sonar", 10**9 + i * 33_000_000, bytes([i % 256]) * 1224)
rec.close()
c = rec.counters
print(rec.failed, c["write_errors"], c["dropped"], c["messages"])
"""


def test_a_full_disk_is_survived_and_what_was_written_stays_readable(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    r = subprocess.run([sys.executable, "-c", FULL_DISK, str(path)], capture_output=True, text=True,
                       timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    failed, write_errors, dropped, messages = r.stdout.split()
    assert failed == "True" and int(write_errors) == 1 and int(dropped) > 1000
    assert "later messages are dropped" in r.stderr  # logged once, not per message
    assert r.stderr.count("recording to") == 1
    lf = LogFile.open(path)
    got = list(lf.messages())
    assert lf.report.bytes_total <= 300_000 and not lf.report.complete
    # What reached the disk is a prefix of what was written, in whole chunks.
    assert 100 < len(got) <= int(messages)
    assert [m.data for m in got] == [bytes([i % 256]) * 1224 for i in range(len(got))]


def test_fsync_runs_off_the_caller_thread_and_stops_at_close(tmp_path: Path) -> None:
    path = tmp_path / "sync.mcap"
    rec = Recorder(path, config_toml="", metadata={}, flush_period_s=0.05, fsync=True)
    assert any(t.name == "recorder-fsync" for t in threading.enumerate())
    for i in range(100):
        rec.raw("mavlink", 10**9 + i * 10 * MS, b"m%d" % i)
    rec.close()
    c = rec.counters
    assert c["flushes"] >= 19 and c["fsyncs"] >= 1 and c["fsync_errors"] == 0
    assert not any(t.name == "recorder-fsync" for t in threading.enumerate())
    lf = LogFile.open(path)
    assert [m.data for m in lf.messages()] == [b"m%d" % i for i in range(100)] and lf.report.complete


def test_display_period_zero_draws_every_estimate(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    b = _start_belief()
    with Recorder(path, config_toml="", metadata={}, display_period_s=0.0) as rec:
        for i in range(20):
            rec.estimate(StepOutput(i * MS, dataclasses.replace(b, t_ns=i * MS), (), True), 0.0)
    counts = rec.topic_counts
    assert counts["/filter/estimate"] == counts["/filter/pose"] == counts["/filter/pose_cov"] == 20


NO_ROOM = r"""
import resource, signal, sys
from navfilter.runtime.recorder import Recorder, RecorderError
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (64, 64))   # not even the header and metadata fit
try:
    Recorder(sys.argv[1], config_toml="x = 1\n" * 100, metadata={})
except RecorderError as e:
    print(e)
"""


def test_a_log_that_cannot_even_start_is_refused_and_removed(tmp_path: Path) -> None:
    path = tmp_path / "noroom.mcap"
    r = subprocess.run([sys.executable, "-c", NO_ROOM, str(path)], capture_output=True, text=True,
                       timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"cannot write log {path}") and r.stdout.count("\n") == 1
    assert not path.exists()
