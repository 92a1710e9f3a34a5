"""SessionWriter, Foxglove schemas, rotation, `log_info` and `log_recover` on real MCAP files (no Zenoh here)."""

from __future__ import annotations

import base64
import json
import time
from collections import Counter
from pathlib import Path

import foxglove.messages
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from recording_samples import IMAGE_HEIGHT, IMAGE_WIDTH, bus_samples, expected_tf_count, node_counts
from rus_service import bus_keys
from rus_service.recording import RotationPolicy, SessionWriter, log_info, log_recover
from rus_service.recording.writer import FOXGLOVE_SCHEMAS, TF_TOPIC, quaternion_from_rotation

ROBOT = "r1"


def write_all(writer: SessionWriter, samples, t0_ns: int = 1_700_000_000_000_000_000, dt_ns: int = 1_000_000):
    """Write samples with log times t0, t0+dt, ...; returns the log times used."""
    times = []
    for i, (_, key, payload, attachment) in enumerate(samples):
        times.append(t0_ns + i * dt_ns)
        writer.write_sample(key, payload, attachment, times[-1])
    return times


def read_messages(path):
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        return [(schema.name, channel.topic, message) for schema, channel, message in reader.iter_messages()]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """200 samples of every topic kind written into one session file."""
    out_dir = tmp_path_factory.mktemp("session")
    samples = bus_samples(ROBOT, per_topic=200, seed=7)
    writer = SessionWriter(out_dir, ROBOT)
    times = write_all(writer, samples)
    report = writer.close()
    return samples, times, report


# --- schemas ---------------------------------------------------------------------------------


def sdk_descriptor(schema_name: str):
    """The protobuf descriptor foxglove-sdk publishes for a well-known schema (an independent definition)."""
    sdk_schema = getattr(foxglove.messages, schema_name.removeprefix("foxglove.")).get_schema()
    assert sdk_schema.name == schema_name
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(sdk_schema.data).file:
        pool.Add(file)
    return pool.FindMessageTypeByName(schema_name)


def assert_schema_covers(schema: dict, descriptor, path: str) -> None:
    """Our JSON schema names every field of the Foxglove message, recursively where it spells out a sub-message."""
    proto_fields = {f.name for f in descriptor.fields} - {"lineage", "message_id", "uuid"}
    assert set(schema["properties"]) == proto_fields, path
    for f in descriptor.fields:
        sub = schema["properties"].get(f.name)
        if sub is None or f.message_type is None or f.message_type.full_name.startswith("google.protobuf"):
            continue
        sub = sub.get("items", sub) if f.is_repeated else sub
        if "properties" in sub:
            assert_schema_covers(sub, f.message_type, f"{path}.{f.name}")


@pytest.mark.parametrize("schema_name", sorted(FOXGLOVE_SCHEMAS))
def test_foxglove_schemas_match_the_sdk_definitions(schema_name):
    schema = FOXGLOVE_SCHEMAS[schema_name]
    assert schema["title"] == schema_name
    assert_schema_covers(schema, sdk_descriptor(schema_name), schema_name)


_JSON_TYPES = {"integer": int, "number": (int, float), "string": str, "boolean": bool, "array": list, "object": dict}


def assert_fits(schema: dict, value, path: str = "$") -> None:
    """Required fields present and JSON types right, recursively (the parts of JSON Schema our schemas use)."""
    if "type" in schema:
        assert isinstance(value, _JSON_TYPES[schema["type"]]), f"{path}: {type(value).__name__} is not {schema['type']}"
        assert not (schema["type"] in ("integer", "number") and isinstance(value, bool)), path
    for name in schema.get("required", []):
        assert name in value, f"{path}: required field {name!r} missing"
    for name, sub in schema.get("properties", {}).items():
        if isinstance(value, dict) and name in value:
            assert_fits(sub, value[name], f"{path}.{name}")
    if "items" in schema:
        for i, item in enumerate(value):
            assert_fits(schema["items"], item, f"{path}[{i}]")
    if "minimum" in schema:
        assert value >= schema["minimum"], path
    if "maximum" in schema:
        assert value <= schema["maximum"], path


def to_proto_json(value, descriptor):
    """Foxglove JSON -> protobuf JSON mapping: {sec, nsec} times become RFC 3339 strings / durations."""
    out = {}
    for f in descriptor.fields:
        if f.name not in value:
            continue
        v = value[f.name]
        kind = f.message_type.full_name if f.message_type else None
        if kind == "google.protobuf.Timestamp":
            v = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(v["sec"])) + f".{v['nsec']:09d}Z"
        elif kind == "google.protobuf.Duration":
            v = f"{v['sec']}.{v['nsec']:09d}s"
        elif kind is not None:
            v = (
                [to_proto_json(item, f.message_type) for item in v]
                if f.is_repeated
                else to_proto_json(v, f.message_type)
            )
        out[f.name] = v
    return out


def test_recorded_foxglove_messages_are_what_foxglove_expects(recorded):
    _, _, report = recorded
    seen = Counter()
    descriptors = {name: sdk_descriptor(name) for name in FOXGLOVE_SCHEMAS}
    for schema_name, _, message in read_messages(report["files"][0]):
        if not schema_name.startswith("foxglove."):
            continue
        value = json.loads(message.data)
        assert_fits(FOXGLOVE_SCHEMAS[schema_name], value)
        descriptor = descriptors[schema_name]
        json_format.ParseDict(to_proto_json(value, descriptor), message_factory.GetMessageClass(descriptor)())
        seen[schema_name] += 1
    assert set(seen) == set(FOXGLOVE_SCHEMAS)


@pytest.mark.parametrize(
    "rotvec", [(0, 0, 0), (np.pi, 0, 0), (0, np.pi, 0), (0, 0, np.pi), (2.5, -1.0, 0.3), (0.1, 0.2, -0.3)]
)
def test_quaternion_from_rotation_matches_scipy_on_every_branch(rotvec):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    q, ref = quaternion_from_rotation(R), Rotation.from_matrix(R).as_quat()
    assert min(np.linalg.norm(q - ref), np.linalg.norm(q + ref)) < 1e-12


# --- content -------------------------------------------------------------------------------


def test_log_info_counts_match_what_was_written(recorded):
    samples, times, report = recorded
    info = log_info(report["files"][0])
    assert info["summary_present"] and info["index_present"] and not info["truncated"]
    counts = {row["topic"]: row["count"] for row in info["channels"]}
    published = Counter(key for _, key, _, _ in samples)
    assert {topic: counts[topic] for topic in published} == dict(published)
    assert counts[TF_TOPIC] == expected_tf_count(200)
    assert info["message_count"] == len(samples) + expected_tf_count(200)
    assert (info["start_ns"], info["end_ns"]) == (times[0], times[-1])
    assert info["chunk_count"] >= 2
    schemas = {row["topic"]: row["schema"] for row in info["channels"]}
    assert schemas[bus_keys.topic_key(ROBOT, "us_image")] == "foxglove.RawImage"
    assert schemas[bus_keys.topic_key(ROBOT, "tactile_cloud")] == "foxglove.PointCloud"
    assert schemas[bus_keys.topic_key(ROBOT, "template_registered")] == "foxglove.PointCloud"
    assert schemas[bus_keys.topic_key(ROBOT, "tool_pose")] == "foxglove.PoseInFrame"
    assert schemas[bus_keys.topic_key(ROBOT, "path_mapped")] == "foxglove.SceneUpdate"
    assert schemas[bus_keys.topic_key(ROBOT, "joints")] == "rus.joints"
    assert schemas[TF_TOPIC] == "foxglove.FrameTransform"
    assert all(row["schema_encoding"] == "jsonschema" and row["message_encoding"] == "json" for row in info["channels"])


def test_message_times_and_payloads_survive(recorded):
    samples, times, report = recorded
    by_topic: dict[str, list] = {}
    for schema_name, topic, message in read_messages(report["files"][0]):
        by_topic.setdefault(topic, []).append(message)
    sent = {}
    for (topic, key, payload, attachment), log_time in zip(samples, times):
        sent.setdefault(key, []).append((topic, payload, attachment, log_time))
    for key, items in sent.items():
        got = by_topic[key]
        assert [m.log_time for m in got] == [t for *_, t in items]
        assert [m.sequence for m in got] == list(range(len(items)))
        for message, (topic, payload, attachment, _) in zip(got, items):
            source = json.loads(attachment if topic == "us_image" else payload)
            assert message.publish_time == source["stamp_ns"]
            value = json.loads(message.data)
            if topic == "us_image":
                assert base64.b64decode(value["data"]) == payload
                assert (value["width"], value["height"], value["step"]) == (IMAGE_WIDTH, IMAGE_HEIGHT, IMAGE_WIDTH)
                assert value["encoding"] == "mono8" and value["frame_id"] == "us_image"
            elif topic == "tactile_cloud":
                packed = np.frombuffer(base64.b64decode(value["data"]), dtype="<f4").reshape(-1, 4)
                np.testing.assert_allclose(packed[:, :3], source["points_m"], atol=1e-7)
                np.testing.assert_array_equal(packed[:, 3], source["labels"])
            elif topic == "tool_pose":
                T = np.asarray(source["T_base_tool"])
                q = value["pose"]["orientation"]
                np.testing.assert_allclose(
                    Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix(), T[:3, :3], atol=1e-9
                )
                p = value["pose"]["position"]
                np.testing.assert_allclose([p["x"], p["y"], p["z"]], T[:3, 3])
            elif topic == "path_planned":
                points = value["entities"][0]["lines"][0]["points"]
                np.testing.assert_allclose([[p["x"], p["y"], p["z"]] for p in points], source["waypoints_m"])
            elif not topic.startswith(("template", "path")):
                assert message.data == payload  # recorded verbatim
            if "t_s" in source and topic != "estop" and schema_name_of(topic).startswith("foxglove"):
                stamp = value.get("timestamp") or value["entities"][0]["timestamp"]
                assert stamp["sec"] * 1e9 + stamp["nsec"] == pytest.approx(source["t_s"] * 1e9, abs=1)
    frames = Counter(
        (json.loads(m.data)["parent_frame_id"], json.loads(m.data)["child_frame_id"]) for m in by_topic[TF_TOPIC]
    )
    assert frames == {("base", "tool"): 200, ("base", "phantom"): 200, ("base", "us_image"): 200}


def schema_name_of(topic: str) -> str:
    return {
        "us_image": "foxglove.RawImage",
        "tactile_cloud": "foxglove.PointCloud",
        "template_registered": "foxglove.PointCloud",
        "tool_pose": "foxglove.PoseInFrame",
        "path_planned": "foxglove.SceneUpdate",
        "path_mapped": "foxglove.SceneUpdate",
    }.get(topic, f"rus.{topic}")


def test_typescript_reader_counts_match(recorded):
    _, _, report = recorded
    info = log_info(report["files"][0])
    result = node_counts(report["files"][0])
    assert "error" not in result, result
    assert result["counts"] == {row["topic"]: row["count"] for row in info["channels"]}
    assert result["schemas"] == {row["topic"]: row["schema"] for row in info["channels"]}
    assert result["chunk_count"] == info["chunk_count"]


def test_chunks_are_zstd_compressed(recorded):
    _, _, report = recorded
    with open(report["files"][0], "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    assert chunks and {c.compression for c in chunks} == {"zstd"}
    assert sum(c.compressed_size for c in chunks) < sum(c.uncompressed_size for c in chunks)


# --- rotation ----------------------------------------------------------------------------------


def test_rotation_by_size_gives_several_valid_files_whose_counts_add_up(tmp_path):
    samples = bus_samples(ROBOT, per_topic=120, seed=3)
    writer = SessionWriter(tmp_path, ROBOT, chunk_size=64 * 1024, rotation=RotationPolicy(max_bytes=400_000))
    write_all(writer, samples)
    report = writer.close()
    assert len(report["files"]) >= 3
    assert [Path(f).name for f in report["files"]] == [
        f"session_{i:04d}.mcap" for i in range(1, len(report["files"]) + 1)
    ]
    total = Counter()
    for path in report["files"]:
        info = log_info(path)
        assert info["summary_present"] and info["index_present"]
        assert info["size_bytes"] < 400_000 + 2 * 64 * 1024 + 4 * 1024 * 1024  # one chunk and a summary past the limit
        total.update({row["topic"]: row["count"] for row in info["channels"]})
    assert total == Counter(report["counts"])
    assert sum(total.values()) == len(samples) + expected_tf_count(120)


def test_rotation_by_duration_splits_at_the_receive_time_limit(tmp_path):
    samples = bus_samples(ROBOT, per_topic=30, seed=4)  # 30 per topic, 10 ms apart: 17 topics -> 5.1 s
    writer = SessionWriter(tmp_path, ROBOT, rotation=RotationPolicy(max_bytes=None, max_duration_s=1.0))
    write_all(writer, samples, dt_ns=10_000_000)
    report = writer.close()
    infos = [log_info(path) for path in report["files"]]
    assert len(infos) == -(-len(samples) // 100)  # one file per started second of receive time
    assert all(info["duration_s"] < 1.0 for info in infos)
    assert sum(info["message_count"] for info in infos) == len(samples) + expected_tf_count(30)


# --- truncation and recovery -----------------------------------------------------------------------


def test_recover_keeps_every_complete_chunk_of_a_truncated_file(tmp_path):
    samples = bus_samples(ROBOT, per_topic=60, seed=5)
    writer = SessionWriter(tmp_path, ROBOT)
    path = writer.files[0]
    boundaries = []  # (file size after a flush, MCAP messages written so far)
    for i, (_, key, payload, attachment) in enumerate(samples):
        writer.write_sample(key, payload, attachment, 1_700_000_000_000_000_000 + i)
        if i % 97 == 96:
            writer.flush()
            boundaries.append((path.stat().st_size, sum(writer.counts.values())))
    writer.close()
    data = path.read_bytes()
    for (size_k, count_k), (size_next, count_next) in zip(boundaries, boundaries[1:]):
        for cut in (size_k, (size_k + size_next) // 2, size_next - 1):
            cut_path = tmp_path / f"cut_{cut}.mcap"
            cut_path.write_bytes(data[:cut])
            info = log_info(cut_path)
            assert not info["summary_present"] and info["truncated"]
            out = tmp_path / f"recovered_{cut}.mcap"
            result = log_recover(cut_path, out)
            assert count_k <= result["messages_kept"] <= count_next
            if cut == size_k:
                assert result["messages_kept"] == count_k
            recovered = log_info(out)
            assert recovered["summary_present"] and recovered["index_present"]
            assert recovered["message_count"] == result["messages_kept"] == len(read_messages(out))
            assert {r["topic"]: r["count"] for r in recovered["channels"] if r["count"]} == result["kept_per_topic"]
    last = tmp_path / f"recovered_{boundaries[-1][0] - 1}.mcap"
    result = node_counts(last)
    assert "error" not in result and result["message_count"] == log_info(last)["message_count"]


def test_recover_of_a_complete_file_keeps_everything(recorded, tmp_path):
    _, _, report = recorded
    result = log_recover(report["files"][0], tmp_path / "copy.mcap")
    assert result["was_complete"] and result["stopped_by"] is None
    assert result["messages_kept"] == log_info(report["files"][0])["message_count"]
    original = [(m.channel_id, m.log_time, m.publish_time, m.data) for *_, m in read_messages(report["files"][0])]
    copy = [(m.channel_id, m.log_time, m.publish_time, m.data) for *_, m in read_messages(tmp_path / "copy.mcap")]
    assert copy == original


# --- bad input -----------------------------------------------------------------------------------


def _joints(**fields) -> bytes:
    return json.dumps({"t_s": 1.0, "stamp_ns": 5, "q_rad": [0.0] * 7, **fields}).encode()


@pytest.mark.parametrize(
    "key, payload, attachment, field",
    [
        (bus_keys.topic_key(ROBOT, "joints"), b"{not json", None, "not JSON"),
        (bus_keys.topic_key(ROBOT, "joints"), b"[1, 2]", None, "JSON must be an object"),
        (bus_keys.topic_key(ROBOT, "joints"), json.dumps({"q_rad": []}).encode(), None, "'t_s'"),
        (bus_keys.topic_key(ROBOT, "joints"), _joints(t_s=-1.0), None, "'t_s'"),
        (bus_keys.topic_key(ROBOT, "joints"), _joints(t_s="1.5"), None, "'t_s'"),  # a string, not a number
        (bus_keys.topic_key(ROBOT, "control"), b'{"t_s": 1e999, "q_rad": [[0.5]]}', None, "'t_s'"),  # inf
        (bus_keys.topic_key(ROBOT, "control"), b'{"t_s": NaN}', None, "'t_s'"),
        (bus_keys.topic_key(ROBOT, "control"), b'{"t_s": 1.5, "q_rad": [0.5,]}', None, "not JSON"),
        (bus_keys.topic_key(ROBOT, "joints"), _joints(stamp_ns="soon"), None, "'stamp_ns'"),
        (
            bus_keys.topic_key(ROBOT, "tool_pose"),
            json.dumps({"t_s": 1.0, "T_base_tool": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}).encode(),
            None,
            "T_base_tool",
        ),
        (bus_keys.topic_key(ROBOT, "tool_pose"), json.dumps({"t_s": 1.0}).encode(), None, "'T_base_tool'"),
        (
            bus_keys.topic_key(ROBOT, "tactile_cloud"),
            json.dumps({"t_s": 1.0, "points_m": [[0, 0]]}).encode(),
            None,
            "'points_m'",
        ),
        (
            bus_keys.topic_key(ROBOT, "tactile_cloud"),
            json.dumps({"t_s": 1.0, "points_m": [[0, 0, 0]], "labels": [1, 0]}).encode(),
            None,
            "'labels'",
        ),
        (
            bus_keys.topic_key(ROBOT, "tactile_cloud"),
            json.dumps({"t_s": 1.0, "points_m": [[0, 0, 0]], "labels": ["bone"]}).encode(),
            None,
            "unknown classes",
        ),
        (
            bus_keys.topic_key(ROBOT, "us_image"),
            b"\x00" * 10,
            json.dumps({"t_s": 1.0, "width": 4, "height": 4}).encode(),
            "width*height",
        ),
        (bus_keys.topic_key(ROBOT, "us_image"), b"\x00" * 16, None, "attachment"),
        (
            bus_keys.topic_key(ROBOT, "us_image"),
            b"\x00" * 16,
            json.dumps({"t_s": 1.0, "width": 4}).encode(),
            "'height'",
        ),
        (bus_keys.topic_key("other", "joints"), _joints(), None, "not a stream of robot"),
        (f"{bus_keys.PREFIX}/{ROBOT}/state/unknown", _joints(), None, "not a stream of robot"),
    ],
)
def test_bad_samples_are_rejected_with_the_field_named_and_change_nothing(tmp_path, key, payload, attachment, field):
    writer = SessionWriter(tmp_path, ROBOT)
    writer.write_sample(bus_keys.topic_key(ROBOT, "joints"), _joints(), None, 10)
    with pytest.raises(ValueError, match=field.replace("*", r"\*").replace("[", r"\[")):
        writer.write_sample(key, payload, attachment, 11)
    assert dict(writer.counts) == {bus_keys.topic_key(ROBOT, "joints"): 1}
    report = writer.close()
    assert log_info(report["files"][0])["message_count"] == 1


def test_a_tactile_cloud_labelled_by_class_name_as_the_daemon_publishes_it_is_recorded(tmp_path):
    writer = SessionWriter(tmp_path, ROBOT)
    cloud = {"t_s": 1.0, "points_m": [[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]], "labels": ["rib", "gap", "sternum"]}
    writer.write_sample(bus_keys.topic_key(ROBOT, "tactile_cloud"), json.dumps(cloud).encode(), None, 10)
    report = writer.close()
    [(_, _, message)] = [m for m in read_messages(report["files"][0]) if m[0] == "foxglove.PointCloud"]
    packed = np.frombuffer(base64.b64decode(json.loads(message.data)["data"]), dtype="<f4").reshape(-1, 4)
    np.testing.assert_array_equal(packed[:, 3], [1.0, 0.0, 2.0])


def test_bad_writer_and_tool_arguments_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="robot name"):
        SessionWriter(tmp_path, "bad robot")
    with pytest.raises(ValueError, match="chunk_size"):
        SessionWriter(tmp_path, ROBOT, chunk_size=0)
    with pytest.raises(ValueError, match="max_bytes"):
        RotationPolicy(max_bytes=-1)
    with pytest.raises(ValueError, match="max_duration_s"):
        RotationPolicy(max_duration_s=float("nan"))
    SessionWriter(tmp_path, ROBOT).close()
    with pytest.raises(ValueError, match="log_time_ns"):
        SessionWriter(tmp_path / "b", ROBOT).write_sample(bus_keys.topic_key(ROBOT, "joints"), _joints(), None, -1)
    with pytest.raises(ValueError, match="is not a file"):
        log_info(tmp_path / "missing.mcap")
    (tmp_path / "plain.txt").write_text("hello, this is not an MCAP file")
    with pytest.raises(ValueError, match="not an MCAP file"):
        log_recover(tmp_path / "plain.txt", tmp_path / "out.mcap")
    with pytest.raises(ValueError, match="out_path"):
        log_recover(tmp_path / "session_0001.mcap", tmp_path / "session_0001.mcap")


def test_an_existing_log_never_blocks_a_new_writer_and_is_never_overwritten(tmp_path):
    with SessionWriter(tmp_path, ROBOT) as first:
        first.write_sample(bus_keys.topic_key(ROBOT, "joints"), _joints(), None, 1_000)
    (tmp_path / "session_0002.mcap").write_bytes(b"a killed recorder's truncated file")
    before = (tmp_path / "session_0001.mcap").read_bytes()
    with SessionWriter(tmp_path, ROBOT) as second:  # a restarted recorder in the same folder
        second.write_sample(bus_keys.topic_key(ROBOT, "joints"), _joints(), None, 2_000)
    assert [f.name for f in second.files] == ["session_0003.mcap"]
    assert (tmp_path / "session_0001.mcap").read_bytes() == before
    assert (tmp_path / "session_0002.mcap").read_bytes() == b"a killed recorder's truncated file"
    assert log_info(tmp_path / "session_0003.mcap")["message_count"] == 1


def test_the_raw_image_json_is_the_compact_json_of_its_message_with_the_pixels_last():
    from rus_service.recording.writer import raw_image_json

    pixels = bytes(range(256)) * 3  # every byte value, 16 x 48
    data = raw_image_json(pixels, {"t_s": 2.5, "width": 16, "height": 48})
    message = json.loads(data)
    assert json.dumps(message, separators=(",", ":")).encode() == data
    assert list(message)[-1] == "data" and base64.b64decode(message["data"]) == pixels
    assert (message["timestamp"], message["step"]) == ({"sec": 2, "nsec": 500_000_000}, 16)
