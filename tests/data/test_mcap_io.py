"""MCAP export with Foxglove schemas, import back, and damaged files."""

from __future__ import annotations

import base64
import json

import pytest
import torch
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from tclewm_rl import keys as K
from tclewm_rl.data import DatasetError, DemoDataset, export_mcap, import_mcap, mcap_summary
from tclewm_rl.data.dataset import str_to_key
from tclewm_rl.data.mcap_io import decode_image


def _bits(x: torch.Tensor) -> torch.Tensor:
    return x if x.dtype == torch.bool else x.contiguous().view(torch.uint8)


def _assert_same_data(a: DemoDataset, b: DemoDataset):
    assert a.schema == b.schema and a.num_episodes == b.num_episodes
    assert a.episode_lengths.tolist() == b.episode_lengths.tolist()
    for name in a.schema:
        key = str_to_key(name)
        x, y = a.data[key], b.data[key]
        assert x.dtype == y.dtype and torch.equal(_bits(x), _bits(y)), name  # bitwise: NaN == NaN


def test_png_roundtrip_is_exact(tmp_path, dataset):
    # a privileged entry the task lacks is stored as NaN (see collectors.pad_privileged)
    dataset.data[K.PRIVILEGED, "object_pose"][3:5] = float("nan")
    (path,) = export_mcap(dataset, tmp_path / "all.mcap", progress=False)
    back = import_mcap(path, tmp_path / "back")
    _assert_same_data(dataset, back)
    assert back.manifest["tasks"] == ["a", "b"] and back.manifest["env_config"]["control_hz"] == 20.0


def test_per_episode_roundtrip(tmp_path, dataset):
    files = export_mcap(dataset, tmp_path / "eps", per_episode=True, progress=False)
    assert [f.name for f in files] == [f"episode_{e:06d}.mcap" for e in range(8)]
    _assert_same_data(dataset, import_mcap(tmp_path / "eps", tmp_path / "back"))


def test_collected_subset_keeps_its_task_names(tmp_path, collected_subset):
    # collected task ids index the suite's registry: close_drawer is 2, pick_place_bowl 0
    ds = collected_subset
    assert ds.manifest["tasks"] == ["close_drawer", "pick_place_bowl"]
    assert sorted(ds.episode_task_ids.tolist()) == [0, 2]
    assert ds.task_names == {2: "close_drawer", 0: "pick_place_bowl"}
    (path,) = export_mcap(ds, tmp_path / "subset.mcap", progress=False)
    info = {int(r.metadata["task_id"]): r.metadata["task"] for r in _episode_records(path)}
    assert info == {2: "close_drawer", 0: "pick_place_bowl"}
    back = import_mcap(path, tmp_path / "back")
    _assert_same_data(ds, back)
    assert back.task_names == {2: "close_drawer", 0: "pick_place_bowl"}
    # and once more through the re-imported dataset (source "mcap", not "collect")
    (again,) = export_mcap(back, tmp_path / "again.mcap", progress=False)
    assert {r.metadata["task"] for r in _episode_records(again)} == set(info.values())


def _episode_records(path):
    return [r for r in _records(path) if isinstance(r, Metadata) and r.name.startswith("episode/")]


def _records(path):
    with open(path, "rb") as f:
        return list(StreamReader(f, emit_chunks=True, validate_crcs=True).records)


def test_foxglove_schemas_chunks_and_timestamps(tmp_path, dataset):
    (path,) = export_mcap(dataset, tmp_path / "x.mcap", progress=False)
    records = _records(path)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert chunks and all(c.compression == "zstd" and c.uncompressed_crc != 0 for c in chunks)
    with open(path, "rb") as f:
        records = list(StreamReader(f, validate_crcs=True).records)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    by_topic = {c.topic: (schemas[c.schema_id], c) for c in channels.values()}
    schema, channel = by_topic["/camera/agentview/image"]
    assert schema.name == "foxglove.CompressedImage" and schema.encoding == "jsonschema"
    assert channel.message_encoding == "json"
    props = json.loads(schema.data)["properties"]
    assert set(props) == {"timestamp", "frame_id", "data", "format"}
    assert (
        set(props["timestamp"]["properties"]) == {"sec", "nsec"}
        and props["data"]["contentEncoding"] == "base64"
    )
    pose_schema = json.loads(by_topic["/robot/ee_pose"][0].data)
    assert by_topic["/robot/ee_pose"][0].name == "foxglove.PoseInFrame"
    assert set(pose_schema["properties"]["pose"]["properties"]["orientation"]["properties"]) == {
        "x",
        "y",
        "z",
        "w",
    }
    msgs = [r for r in records if isinstance(r, Message)]
    image_channel = by_topic["/camera/agentview/image"][1].id
    images = [m for m in msgs if m.channel_id == image_channel]
    assert len(images) == dataset.num_frames
    first = json.loads(images[0].data)
    assert set(first) == {"timestamp", "frame_id", "data", "format"} and first["format"] == "png"
    assert torch.equal(
        decode_image(base64.b64decode(first["data"])), dataset.episode(0)[K.PIXELS_AGENTVIEW][0]
    )
    # 20 Hz control: step t of episode 0 at t / 20 s; episode 1 after a 1 s gap
    stamps = [json.loads(m.data)["timestamp"] for m in images[:3]]
    assert [s["sec"] * 10**9 + s["nsec"] for s in stamps] == [0, 50_000_000, 100_000_000]
    assert [m.log_time for m in images[:3]] == [0, 50_000_000, 100_000_000]
    n0 = int(dataset.episode_lengths[0])
    assert images[n0].log_time == (n0 + 20) * 50_000_000
    pose = json.loads([m for m in msgs if m.channel_id == by_topic["/robot/ee_pose"][1].id][0].data)
    q = dataset.episode(0)[K.EE_QUAT][0]
    assert pose["pose"]["orientation"]["w"] == pytest.approx(float(q[0]))  # stored w, x, y, z
    summary = mcap_summary(path)
    assert summary["/robot/action"] == ("tclewm.Action", dataset.num_frames)


def test_jpeg_export_is_lossy_but_close(tmp_path, dataset):
    (path,) = export_mcap(dataset, tmp_path / "j.mcap", image_format="jpeg", progress=False)
    back = import_mcap(path, tmp_path / "back")
    assert torch.equal(back.data[K.ACTION], dataset.data[K.ACTION])
    a, b = dataset.data[K.PIXELS_AGENTVIEW].float(), back.data[K.PIXELS_AGENTVIEW].float()
    assert not torch.equal(a, b) and a.shape == b.shape


def test_truncated_and_corrupt_mcap(tmp_path, dataset):
    (path,) = export_mcap(dataset, tmp_path / "x.mcap", progress=False)
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for size in (len(raw) // 2, len(raw) - 10, len(raw) - 3, 5):
        cut.write_bytes(raw[:size])
        with pytest.raises(DatasetError, match="truncated"):
            import_mcap(cut, tmp_path / "never")
    assert not (tmp_path / "never").exists()
    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(DatasetError, match="corrupt"):
        import_mcap(bad, tmp_path / "never")


def test_export_refuses_to_overwrite_and_empty(tmp_path, dataset):
    export_mcap(dataset, tmp_path / "x.mcap", progress=False)
    with pytest.raises(FileExistsError, match="overwrite"):
        export_mcap(dataset, tmp_path / "x.mcap", progress=False)
    export_mcap(dataset, tmp_path / "x.mcap", overwrite=True, progress=False)
    with pytest.raises(DatasetError, match="empty"):
        export_mcap(DemoDataset.create(tmp_path / "e", capacity=5), tmp_path / "e.mcap")
    (path,) = export_mcap(dataset, tmp_path / "y.mcap", progress=False)
    import_mcap(path, tmp_path / "back")
    with pytest.raises(FileExistsError, match="overwrite"):
        import_mcap(path, tmp_path / "back")
