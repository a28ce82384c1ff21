"""The Python package against the Rust it is built from, and against real
servers: codecs and extraction byte for byte, the client on the demo map,
local maps, uploads, and `objloc bag` / `objloc replay` read back by the
independent `mcap` + `mcap-ros2-support` readers."""

import json
import math
import re
import urllib.request

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

import objloc
from conftest import FIXTURES, TOKEN, Server, objloc as run_objloc

KITTI00 = FIXTURES / "objects" / "kitti00"
#: eval-map's world origin (cli/src/eval_map.rs), where the bundled kitti00 poses are placed.
WORLD_ORIGIN = (49.011, 8.4237)


def read_frame(path):
    """A frames-layout CSV (x, y, z, class_idx, semantickitti_id, class_name) as an ObjectSet."""
    rows = [line.split(",") for line in open(path).read().splitlines()[1:] if line]
    xyz = np.array([[float(r[0]), float(r[1]), float(r[2])] for r in rows]).reshape(-1, 3)
    return objloc.ObjectSet.from_arrays(xyz, [int(r[4]) for r in rows])


def read_poses(path):
    poses = {}
    for line in open(path).read().splitlines()[1:]:
        frame, values = line.split(",")
        poses[int(frame)] = np.array([float(v) for v in values.split()]).reshape(4, 4)
    return poses


def read_scan(stem):
    """A bundled labelled scan: N×4 float32 points, N uint32 labels."""
    d = zstandard.ZstdDecompressor()
    points = np.frombuffer(d.decompress(open(f"{stem}.bin.zst", "rb").read()), dtype="<f4").reshape(-1, 4)
    labels = np.frombuffer(d.decompress(open(f"{stem}.label.zst", "rb").read()), dtype="<u4")
    return points, labels


def planar_m(origin, lat1, lon1, lat2, lon2):
    e1, n1 = objloc.to_enu(origin, lat1, lon1)
    e2, n2 = objloc.to_enu(origin, lat2, lon2)
    return math.hypot(e1 - e2, n1 - n2)


def test_codecs_are_byte_identical_to_the_rust_core(tmp_path):
    frames = sorted((KITTI00 / "frames").glob("*.csv"))[::40] + sorted((FIXTURES / "objects" / "kitti07" / "frames").glob("*.csv"))[::20]
    assert len(frames) > 20
    for csv in frames:
        ours = read_frame(csv)
        for codec, ext in (("compact", "olc"), ("wire13", "ol13")):
            out = tmp_path / f"{csv.stem}.{ext}"
            run_objloc("encode", str(csv), "-o", str(out))
            rust = out.read_bytes()
            assert ours.encode(codec) == rust, f"{csv.name} {codec}"
            back = objloc.ObjectSet.decode(rust)
            assert len(back) == len(ours) and sorted(back.classes) == sorted(ours.classes)
            # The compact codec sorts its objects: each decoded one lies within its step of one of ours.
            step = 0.01 if codec == "compact" else 1e-6
            for p, c in zip(back.xyz, back.classes):
                same = ours.xyz[ours.classes == c]
                assert np.abs(same - p).max(axis=1).min() <= step, f"{csv.name} {codec}: decoded position {p}"


def test_extraction_gives_the_object_sets_objloc_extract_gives(tmp_path):
    scans = sorted((FIXTURES / "scans").glob("*/*.bin.zst"))
    assert len(scans) == 6
    for scan in scans:
        stem = str(scan)[: -len(".bin.zst")]
        points, labels = read_scan(stem)
        ours = objloc.extract(points, labels)
        assert len(ours) > 5, f"{scan}: {ours}"
        for codec, ext in (("compact", "olc"), ("wire13", "ol13")):
            out = tmp_path / f"{scan.parent.name}-{scan.name}.{ext}"
            run_objloc("extract", "--scan", str(scan), "--labels", f"{stem}.label.zst", "-o", str(out))
            assert ours.encode(codec) == out.read_bytes(), f"{scan}: {codec}"
    assert re.fullmatch(r"[0-9a-f]{16}", objloc.extraction_fingerprint())


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="not a SemanticKITTI class id"):
        objloc.ObjectSet.from_arrays(np.zeros((1, 3)), [3])
    with pytest.raises(ValueError, match="N×3"):
        objloc.ObjectSet.from_arrays(np.zeros((2, 2)), [10, 10])
    with pytest.raises(ValueError, match="finite"):
        objloc.ObjectSet.from_arrays(np.array([[np.nan, 0, 0]]), [10])
    with pytest.raises(ValueError, match="unknown codec"):
        objloc.ObjectSet.from_arrays(np.zeros((1, 3)), [10]).encode("zip")
    with pytest.raises(ValueError):
        objloc.ObjectSet.decode(b"OL\x01garbage")
    with pytest.raises(ValueError, match="one value per point"):
        objloc.extract(np.zeros((3, 4), dtype=np.float32), np.zeros(2, dtype=np.uint32))
    with pytest.raises(ValueError, match="window"):
        objloc.LocalMap(window_m=0)
    with pytest.raises(ValueError, match="4×4"):
        objloc.LocalMap().add(objloc.ObjectSet.from_arrays(np.zeros((1, 3)), [80]), np.eye(3))


def test_the_demo_queries_localise_through_the_client(demo_server, demo_queries):
    client = objloc.Client(demo_server.url)
    assert client.stats()["map_kind"] == "landmarks"
    answers = []
    for q in demo_queries:
        objects = objloc.ObjectSet.from_arrays(
            [[o["x"], o["y"], o["z"]] for o in q["objects"]], [o["class"] for o in q["objects"]]
        )
        answers.append((q, client.localize(objects, q["lat"], q["lon"], accuracy_m=q["accuracy_m"])))
    localised = [(q, a) for q, a in answers if a.localised]
    assert len(localised) >= 0.75 * len(answers), f"{len(localised)} of {len(answers)}"
    for q, a in localised:
        # The demo's fixes are the truth (map demo --queries): the answer lies within a metre of it.
        assert planar_m(WORLD_ORIGIN, q["lat"], q["lon"], a.lat, a.lon) < 1.0, q["request_id"]
        assert a.t_tile_from_vehicle.shape == (4, 4) and a.covariance.shape == (6, 6)
        assert np.all(np.diag(a.covariance)[:3] > 0) and a.reason_code == ""
        assert a.request_bytes < 200 and a.latency_ms > 0
    # Asked for, the answer names the landmarks it matched: one per inlier, each beside an object the pose placed.
    for q, _ in localised[:10]:
        objects = objloc.ObjectSet.from_arrays(
            [[o["x"], o["y"], o["z"]] for o in q["objects"]], [o["class"] for o in q["objects"]]
        )
        a = client.localize(objects, q["lat"], q["lon"], accuracy_m=q["accuracy_m"], return_matches=True)
        assert a.localised and a.matches.shape == (a.inliers, 3) and len(a.match_classes) == a.inliers
        placed = (a.t_tile_from_vehicle[:3, :3] @ objects.xyz.T).T + a.t_tile_from_vehicle[:3, 3]
        for m, c in zip(a.matches, a.match_classes):
            same = placed[objects.classes == c]
            assert np.linalg.norm(same - m, axis=1).min() < 2.0, (q["request_id"], m, c)
    # The same over HTTP JSON: "return_matches" in the body, "matches" in the answer (absent when not asked).
    q = localised[0][0]
    for asked in (True, False):
        body = json.dumps({**q, "return_matches": asked}).encode()
        req = urllib.request.Request(f"http://127.0.0.1:{demo_server.http_port}/v1/localize", data=body,
                                     headers={"content-type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as r:
            answer = json.load(r)
        assert answer["status"] == "localised"
        assert len(answer.get("matches", [])) == (answer["inliers"] if asked else 0), answer
    for _, a in answers:
        assert a.matches.shape == (0, 3)  # not asked for
        if not a.localised:
            assert a.reason and a.reason_code in {"not_significant", "ambiguous", "too_few_inliers", "no_consistent_matches"}


def test_the_client_raises_the_servers_reason(demo_server, tmp_path):
    client = objloc.Client(demo_server.url)
    objects = objloc.ObjectSet.from_arrays(np.zeros((1, 3)), [80])
    with pytest.raises(objloc.ServerError) as e:
        client.localize(objects, 200.0, 0.0)
    message, code = e.value.args
    assert code == "InvalidArgument" and "WGS84" in message
    with pytest.raises(ValueError, match="roll_deg and pitch_deg together"):
        client.localize(objects, 49.0, 8.4, roll_deg=1.0)
    with pytest.raises(objloc.ConnectError):
        objloc.Client(f"http://127.0.0.1:{1}", timeout_s=1)


def test_a_local_map_localises_the_latest_scan(demo_server, demo_queries):
    """Windows of the bundled second-drive frames (poses.csv as the odometry)
    ending at demo queries: the answer is the latest scan's pose."""
    poses = read_poses(KITTI00 / "poses.csv")
    client = objloc.Client(demo_server.url)
    by_frame = {int(q["request_id"].rsplit("-", 1)[1]): q for q in demo_queries}
    frames = sorted(f for f in poses if f >= 3578)
    checked = single = 0
    ends = [f for f in sorted(by_frame) if (KITTI00 / "frames" / f"{f:06d}.csv").exists()]
    assert len(ends) > 40
    for end in ends[5::5]:
        q = by_frame[end]
        window = objloc.LocalMap(window_m=30.0, odometry_sigma_pct=1.0)
        for f in frames:
            if f <= end and np.linalg.norm(poses[f][:3, 3] - poses[end][:3, 3]) <= 30.0:
                path = KITTI00 / "frames" / f"{f:06d}.csv"
                if path.exists():
                    window.add(read_frame(path), poses[f])
        assert 1 < len(window) <= 64 and window.span_m <= 30.0 + 3.0
        query = window.query()
        latest = read_frame(KITTI00 / "frames" / f"{end:06d}.csv")
        assert len(query) >= len(latest)
        a = client.localize(window, q["lat"], q["lon"], accuracy_m=10.0)
        s = client.localize(latest, q["lat"], q["lon"], accuracy_m=10.0)
        single += s.localised
        assert a.request_bytes <= 400, a.request_bytes
        if a.localised:
            checked += 1
            assert planar_m(WORLD_ORIGIN, q["lat"], q["lon"], a.lat, a.lon) < 1.0, end
    assert checked >= max(single, 8), f"windows localised {checked}, single scans {single}"


def test_a_stream_keeps_the_window_on_the_server(demo_server, demo_queries):
    poses = read_poses(KITTI00 / "poses.csv")
    by_frame = {int(q["request_id"].rsplit("-", 1)[1]): q for q in demo_queries}
    ends = [f for f in sorted(by_frame) if (KITTI00 / "frames" / f"{f:06d}.csv").exists()][:30]
    client = objloc.Client(demo_server.url)
    stream = client.stream()
    localised = 0
    for i, f in enumerate(ends):
        q = by_frame[f]
        scan = read_frame(KITTI00 / "frames" / f"{f:06d}.csv")
        if i == 3:
            # A refused item is an error of that item; the stream goes on.
            with pytest.raises(objloc.ServerError) as e:
                stream.localize(scan, poses[f], 200.0, q["lon"])
            assert e.value.args[1] == "InvalidArgument"
        a = stream.localize(scan, poses[f], q["lat"], q["lon"], accuracy_m=10.0, window_m=30.0)
        if a.localised:
            localised += 1
            assert planar_m(WORLD_ORIGIN, q["lat"], q["lon"], a.lat, a.lon) < 1.0, f
    assert localised >= 0.8 * len(ends), f"{localised} of {len(ends)}"


def test_a_drive_uploaded_from_python_makes_a_map_that_localises(empty_server):
    poses = read_poses(KITTI00 / "poses.csv")
    drive = [(f, read_frame(KITTI00 / "frames" / f"{f:06d}.csv"), poses[f]) for f in sorted(poses) if 628 <= f <= 1424]
    operator = objloc.Client(empty_server.url, token=TOKEN)
    with pytest.raises(objloc.ServerError) as e:
        objloc.Client(empty_server.url, token="not-the-token").upload("kitti00-a", drive[:2], WORLD_ORIGIN)
    assert e.value.args[1] == "Unauthenticated"
    assert operator.upload("kitti00-a", drive, WORLD_ORIGIN) == len(drive)
    stats = operator.stats()
    assert stats["landmarks"] > 300 and stats["open_drives"] == 0, stats
    vehicle = objloc.Client(empty_server.url)
    localised = wrong = 0
    second = [f for f in sorted(poses) if 3578 <= f <= 4396][::20]
    for f in second:
        e, n = poses[f][0, 3], poses[f][1, 3]
        lat, lon = objloc.to_geodetic(WORLD_ORIGIN, e + 2.0, n - 2.0)
        a = vehicle.localize(read_frame(KITTI00 / "frames" / f"{f:06d}.csv"), lat, lon, accuracy_m=5.0)
        if a.localised:
            localised += 1
            true_lat, true_lon = objloc.to_geodetic(WORLD_ORIGIN, e, n)
            wrong += planar_m(WORLD_ORIGIN, true_lat, true_lon, a.lat, a.lon) > 2.0
    assert wrong == 0 and localised >= len(second) // 3, f"{localised} of {len(second)} localised, {wrong} wrong"

    # The second drive as a bag (objloc bag --dataset), replayed against this map: scored, never wrong.
    bag = empty_server.log.name + ".mcap"
    run_objloc("bag", "--dataset", str(KITTI00), "--frames", "3578-4396", "-o", bag)
    summaries = []
    for window in ("0", "30"):
        out, summary = bag + f".{window}.out.mcap", bag + f".{window}.json"
        run_objloc("replay", "--mcap", bag, "--server", empty_server.url, "--out", out, "--json", summary, "--window-m", window)
        summaries.append(json.load(open(summary)))
    single, windows = summaries
    for r in summaries:
        assert r["scored"] == r["scans"] > 300 and r["wrong"] == 0 and r["errors"] == {}, r
    assert single["localised"] >= 0.25 * single["scans"] and windows["localised"] >= single["localised"], summaries
    assert windows["bytes_sent_mean"] <= 400 and windows["window_m"] == 30


def read_mcap(path, topics=None):
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        channels = {c.topic: (c.message_encoding, summary.schemas[c.schema_id].name) for c in summary.channels.values()}
        return channels, [(c.topic, m.log_time, d) for _, c, m, d in r.iter_decoded_messages(topics=topics)]


def test_a_replayed_bag_answers_as_objloc_demo_and_reads_back_without_objloc(demo_server, tmp_path):
    bag, out, summary, demo = (tmp_path / n for n in ("demo.mcap", "out.mcap", "replay.json", "demo.json"))
    run_objloc("bag", "--demo", "-o", str(bag))
    channels, messages = read_mcap(bag)
    assert channels["/objloc/objects"] == ("cdr", "sensor_msgs/msg/PointCloud2")
    assert channels["/gps/fix"] == ("cdr", "sensor_msgs/msg/NavSatFix")
    assert channels["/odom"] == ("cdr", "nav_msgs/msg/Odometry")
    scans = [(t, d) for topic, t, d in messages if topic == "/objloc/objects"]
    assert len(scans) == 78
    run_objloc("replay", "--mcap", str(bag), "--server", demo_server.url, "--out", str(out), "--json", str(summary))
    s = json.load(open(summary))
    run_objloc("demo", "--json", str(demo))
    d = json.load(open(demo))
    assert s["scans"] == d["queries"] == 78
    assert s["localised"] == d["localised"], f"replay {s['localised']}, objloc demo {d['localised']}"
    assert s["wrong"] == 0 and s["scored"] == 78
    assert sum(s["not_localised_reasons"].values()) == 78 - s["localised"]
    assert s["errors"] == {} and s["skipped"] == {}

    channels, messages = read_mcap(out, topics=["/objloc/pose"])
    assert channels["/objloc/pose"] == ("cdr", "geometry_msgs/msg/PoseWithCovarianceStamped")
    assert channels["/objloc/scene"] == ("json", "foxglove.SceneUpdate")
    assert channels["/objloc/answer_fix"] == ("json", "foxglove.LocationFix")
    stamps = {t for t, _ in scans}
    poses = [(t, d) for topic, t, d in messages if topic == "/objloc/pose"]
    assert len(poses) == s["localised"]
    for t, p in poses:
        assert t in stamps and p.header.stamp.sec * 10**9 + p.header.stamp.nanosec == t
        assert p.header.frame_id == "map"
        cov = np.array(p.pose.covariance).reshape(6, 6)
        assert np.all(np.diag(cov) > 0) and np.allclose(cov, cov.T)
        q = p.pose.pose.orientation
        assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1) < 1e-9
    with open(out, "rb") as f:
        answers = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=["/objloc/answer"])]
    assert len(answers) == 78
    assert sum(a["status"] == "localised" for a in answers) == s["localised"]
    assert all(a["reason_code"] and a["reason"] for a in answers if a["status"] == "not_localised")
    assert all(a["matched_landmarks"] == a["inliers"] > 0 for a in answers if a["status"] == "localised")
    with open(out, "rb") as f:
        entities = [e for _, c, m in make_reader(f).iter_messages(topics=["/objloc/scene"]) for e in json.loads(m.data)["entities"]]
    assert {e["id"] for e in entities} == {"objects", "matched_landmarks"}
    assert sum(len(e["spheres"]) for e in entities if e["id"] == "matched_landmarks") == sum(
        a["inliers"] for a in answers if a["status"] == "localised")


ROS2_TIME = "int32 sec\nuint32 nanosec\n"
ROS2_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
ROS2_POINT_FIELD = "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n"
SEP = "=" * 80 + "\n"


def test_replay_extracts_labelled_scans_a_ros2_writer_recorded(demo_server, tmp_path):
    """A bag from another writer (mcap-ros2-support): labelled PointCloud2
    scans on topics of its own; replay extracts them as objloc.extract does."""
    cloud_def = (
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n"
        "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n"
        + SEP + "MSG: std_msgs/Header\n" + ROS2_HEADER + SEP + "MSG: builtin_interfaces/Time\n" + ROS2_TIME
        + SEP + "MSG: sensor_msgs/PointField\n" + ROS2_POINT_FIELD
    )
    fix_def = (
        "std_msgs/Header header\nNavSatStatus status\nfloat64 latitude\nfloat64 longitude\nfloat64 altitude\n"
        "float64[9] position_covariance\nuint8 position_covariance_type\n"
        + SEP + "MSG: std_msgs/Header\n" + ROS2_HEADER + SEP + "MSG: builtin_interfaces/Time\n" + ROS2_TIME
        + SEP + "MSG: sensor_msgs/NavSatStatus\nint8 status\nuint16 service\n"
    )
    bag = tmp_path / "scans.mcap"
    expected = []
    with open(bag, "wb") as f:
        w = Ros2Writer(f)
        cloud_schema = w.register_msgdef("sensor_msgs/msg/PointCloud2", cloud_def)
        fix_schema = w.register_msgdef("sensor_msgs/msg/NavSatFix", fix_def)
        for i, scan in enumerate(sorted((FIXTURES / "scans").glob("kitti0[08]/*.bin.zst"))):
            points, labels = read_scan(str(scan)[: -len(".bin.zst")])
            expected.append(len(objloc.extract(points, labels)))
            t = 10**18 + i * 10**8
            header = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "lidar"}
            w.write_message("/fix", fix_schema, {"header": header, "status": {"status": 0, "service": 1},
                            "latitude": 48.5, "longitude": 9.0, "altitude": 0.0,
                            "position_covariance": [25.0, 0, 0, 0, 25.0, 0, 0, 0, 100.0],
                            "position_covariance_type": 2}, log_time=t)
            data = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "<f4"), ("sem", "<u4")])
            data["x"], data["y"], data["z"], data["sem"] = points[:, 0], points[:, 1], points[:, 2], labels
            fields = [{"name": n, "offset": o, "datatype": dt, "count": 1} for n, o, dt in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("sem", 16, 6))]
            w.write_message("/lidar/labelled", cloud_schema, {"header": header, "height": 1, "width": len(points),
                            "fields": fields, "is_bigendian": False, "point_step": 20, "row_step": 20 * len(points),
                            "data": data.tobytes(), "is_dense": True}, log_time=t)
        w.finish()
    out, summary = tmp_path / "out.mcap", tmp_path / "r.json"
    run_objloc("replay", "--mcap", str(bag), "--server", demo_server.url, "--out", str(out), "--json", str(summary),
               "--scan-topic", "/lidar/labelled", "--labels-field", "sem", "--fix-topic", "/fix")
    s = json.load(open(summary))
    assert s["scans"] == 4 and s["extracted"] and s["errors"] == {}
    with open(out, "rb") as f:
        answers = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=["/objloc/answer"])]
    # Frames far from the demo's blocks: refused, each with the objects objloc.extract finds.
    assert [a["objects"] for a in answers] == expected
    assert all(a["status"] == "not_localised" and a["reason_code"] == "no_map_here" for a in answers), answers

    # objloc bag --scans: the labelled scan of a frame as a PointCloud2 with a label field, extracted on replay.
    scans = tmp_path / "scans"
    scans.mkdir()
    first = sorted(f.name for f in (KITTI00 / "frames").glob("*.csv") if f.name >= "003578")[0][:6]
    for ext in ("bin.zst", "label.zst"):
        (scans / f"{first}.{ext}").write_bytes((FIXTURES / "scans" / "kitti00" / f"000052.{ext}").read_bytes())
    bag2, out2, summary2 = tmp_path / "with-scans.mcap", tmp_path / "out2.mcap", tmp_path / "r2.json"
    run_objloc("bag", "--dataset", str(KITTI00), "--frames", f"{int(first)}-{int(first) + 5}", "--scans", str(scans), "-o", str(bag2))
    channels, messages = read_mcap(bag2, topics=["/velodyne_points"])
    assert channels["/velodyne_points"] == ("cdr", "sensor_msgs/msg/PointCloud2")
    (cloud,) = [d for _, _, d in messages]
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity", "label"] and cloud.width > 10000
    run_objloc("replay", "--mcap", str(bag2), "--server", demo_server.url, "--out", str(out2), "--json", str(summary2),
               "--scan-topic", "/velodyne_points")
    assert json.load(open(summary2))["scans"] == 1
    with open(out2, "rb") as f:
        (answer,) = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=["/objloc/answer"])]
    points, labels = read_scan(str(FIXTURES / "scans" / "kitti00" / "000052"))
    assert answer["objects"] == len(objloc.extract(points, labels))
