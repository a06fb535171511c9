"""Sample encoding and the atomic, deterministic shard writer with its resume scan."""

import dataclasses
import io
import json
import shutil
import tarfile

import numpy as np
import pytest
import webdataset

from curate.archive import ArchiveError, ShardWriter, decode_sample, encode_sample
from curate.archive.sample_format import MEMBERS
from curate.archive.shards import resume_point, scan_completed, shard_name, span_columns

PREFIX = "kitti-00-scan"


def sample_arrays(seed: int, n_views: int = 3, dense: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    sizes = rng.integers(4, 30, n_views)
    poses = np.tile(np.eye(4), (n_views, 1, 1))
    poses[:, :3, 3] = rng.normal(scale=10.0, size=(n_views, 3))
    arrays = {
        "poses": poses,
        "view_sizes": sizes,
        "keypoints": rng.normal(size=(sizes.sum(), 3)),
        "features": rng.random((sizes.sum(), 8)),
    }
    if dense:
        dense_sizes = rng.integers(20, 60, n_views)
        arrays.update(dense=rng.normal(size=(dense_sizes.sum(), 3)), dense_sizes=dense_sizes)
    return arrays


def sample_members(key: str, seed: int, dense: bool = False) -> dict[str, bytes]:
    meta = {"dataset": "kitti", "sequence": "00", "kind": "scan", "overlap": np.eye(3), "seed": seed}
    return encode_sample(key, meta, **sample_arrays(seed, dense=dense))


def row_of(key: str) -> dict:
    return {"split": "train", "sequence": "00", "n_tokens": len(key), "overlap_mean": 0.25}


def write_samples(directory, keys, max_samples=3, max_bytes=10**7, start_index=0, dense=False):
    with ShardWriter(directory, PREFIX, max_samples, max_bytes, start_index) as writer:
        for i, key in enumerate(keys):
            writer.write(key, sample_members(key, int(key[-6:]), dense=dense), row_of(key))
    return writer.records


def keys_of(n: int, start: int = 0) -> list[str]:
    return [f"kitti_00_scan_{i:06d}" for i in range(start, start + n)]


# --- sample_format -------------------------------------------------------------------------------


@pytest.mark.parametrize("dense", [False, True])
def test_encode_decode_round_trip(dense):
    arrays = sample_arrays(1, dense=dense)
    members = encode_sample("kitti_00_scan_000001", {"kind": "scan", "overlap": np.eye(3)}, **arrays)
    assert list(members) == [m for m in MEMBERS if dense or not m.startswith("dense")]
    sample = decode_sample(members)
    assert sample.key == "kitti_00_scan_000001"
    assert sample.meta == {"key": "kitti_00_scan_000001", "kind": "scan", "overlap": np.eye(3).tolist()}
    assert sample.poses.dtype == np.float64 and sample.poses.shape == (3, 4, 4)
    assert sample.view_sizes.dtype == np.int32 and sample.keypoints.dtype == np.float32
    assert sample.features.dtype == np.float32
    np.testing.assert_array_equal(sample.keypoints, arrays["keypoints"].astype(np.float32))
    np.testing.assert_array_equal(sample.view_sizes, arrays["view_sizes"])
    assert sample.n_tokens == arrays["view_sizes"].sum() and sample.n_views == 3
    views = sample.views()
    np.testing.assert_array_equal(np.concatenate([v.keypoints for v in views]), sample.keypoints)
    np.testing.assert_array_equal(np.concatenate([v.features for v in views]), sample.features)
    assert [len(v.keypoints) for v in views] == list(arrays["view_sizes"])
    np.testing.assert_array_equal(sample.view_offsets, np.concatenate([[0], np.cumsum(arrays["view_sizes"])]))
    if dense:
        assert [len(v.dense) for v in views] == list(arrays["dense_sizes"])
        np.testing.assert_array_equal(np.concatenate([v.dense for v in views]), sample.dense)
    else:
        assert all(v.dense is None for v in views)


def test_encoding_is_deterministic():
    arrays = sample_arrays(2)
    first = encode_sample("k", {"b": 1, "a": [1.5, 2]}, **arrays)
    second = encode_sample("k", {"a": [1.5, 2], "b": 1}, **{k: v.copy() for k, v in arrays.items()})
    assert first == second
    assert first["meta.json"] == b'{"a": [1.5, 2], "b": 1, "key": "k"}'


def test_decode_accepts_webdataset_sample_dicts():
    members = sample_members("kitti_00_scan_000003", 3)
    sample = decode_sample({"__key__": "kitti_00_scan_000003", "__url__": "x.tar", **members})
    assert sample.key == "kitti_00_scan_000003"
    with pytest.raises(ArchiveError, match="kitti_00_scan_000009: meta.json names key"):
        decode_sample({"__key__": "kitti_00_scan_000009", **members})


def _replace(members, name, array):
    buffer = io.BytesIO()
    np.save(buffer, array)
    return {**members, name: buffer.getvalue()}


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda m: _replace(m, "view_sizes.npy", np.array([1, 2, 3], np.int32)), r"view_sizes.npy: sizes sum to 6"),
        (lambda m: _replace(m, "features.npy", np.zeros((2, 8), np.float32)), r"features.npy: 2 rows for"),
        (lambda m: _replace(m, "keypoints.npy", np.zeros((3, 3), np.float64)), r"keypoints.npy: expected 2-d float32"),
        (lambda m: _replace(m, "poses.npy", np.zeros((3, 3, 4))), r"poses.npy: expected shape \(N, 4, 4\)"),
        (lambda m: {k: v for k, v in m.items() if k != "features.npy"}, r"missing members features.npy"),
        (lambda m: {**m, "extra.txt": b"x"}, r"unknown members extra.txt"),
        (lambda m: {**m, "poses.npy": m["poses.npy"][:40]}, r"poses.npy: not a valid .npy"),
        (lambda m: {**m, "meta.json": b"{not json"}, r"meta.json: not valid JSON"),
        (lambda m: _replace(m, "dense.npy", np.zeros((4, 3), np.float32)), r"dense_sizes.npy: missing while dense.npy"),
    ],
)
def test_decode_rejects_malformed_members(corrupt, message):
    members = sample_members("kitti_00_scan_000004", 4)
    with pytest.raises(ArchiveError, match=message):
        decode_sample({"__key__": "kitti_00_scan_000004", **corrupt(members)})


def test_encode_rejects_bad_input():
    arrays = sample_arrays(5)
    with pytest.raises(ArchiveError, match="no dots"):
        encode_sample("kitti.00", {}, **arrays)
    with pytest.raises(ArchiveError, match="no dots"):
        encode_sample("__meta__", {}, **arrays)
    bad = dict(arrays, poses=arrays["poses"].copy())
    bad["poses"][0, 0, 3] = np.nan
    with pytest.raises(ArchiveError, match="k: poses.npy: contains non-finite"):
        encode_sample("k", {}, **bad)
    with pytest.raises(ArchiveError, match="meta.json has key 'other'"):
        encode_sample("k", {"key": "other"}, **arrays)
    with pytest.raises(ArchiveError, match="meta.json"):
        encode_sample("k", {"x": object()}, **arrays)
    with pytest.raises(ArchiveError, match="dense_sizes.npy: sizes sum"):
        encode_sample("k", {}, **arrays, dense=np.zeros((5, 3)), dense_sizes=[1, 1, 1])


# --- shard writer --------------------------------------------------------------------------------


def test_shards_are_valid_tars_with_exact_offsets(tmp_path):
    keys = keys_of(7)
    records = write_samples(tmp_path, keys, max_samples=3)
    assert [r.name for r in records] == [shard_name(PREFIX, i) for i in range(3)]
    assert [r.samples for r in records] == [3, 3, 1]
    assert [k for r in records for k in r.keys] == keys
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [r.name for r in records] + [r.name + ".json" for r in records]
    )
    for record in records:
        data = record.path.read_bytes()
        assert len(data) == record.bytes
        with tarfile.open(record.path) as tar:
            members = tar.getmembers()
            by_name = {m.name: m for m in members}
            assert {(m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) for m in members} == {(0, 0, 0, "", "", 0o644)}
            for row in record.rows:
                assert set(span_columns()) <= set(row) and row["split"] == "train"
                expected = sample_members(row["key"], int(row["key"][-6:]))
                for member, payload in expected.items():
                    stem = member.split(".")[0]
                    info = by_name[f"{row['key']}.{member}"]
                    assert info.offset_data == row[f"offset_{stem}"] and info.size == row[f"size_{stem}"]
                    assert data[row[f"offset_{stem}"] : row[f"offset_{stem}"] + row[f"size_{stem}"]] == payload
                assert row["offset_dense"] == row["size_dense"] == -1
                span = range(row["span_offset"], row["span_offset"] + row["span_size"])
                names = [m.name for m in members if m.offset in span]
                assert names == [f"{row['key']}.{m}" for m in expected]


def test_shard_bytes_equal_what_tarfile_writes(tmp_path):
    """Same bytes as the standard library's tar writer given the same headers: plain, portable tars."""
    keys = keys_of(4)
    (record,) = write_samples(tmp_path / "ours", keys, max_samples=10)
    reference = tmp_path / "reference.tar"
    with tarfile.open(reference, "w", format=tarfile.PAX_FORMAT) as tar:
        for key in keys:
            for member, payload in sample_members(key, int(key[-6:])).items():
                info = tarfile.TarInfo(f"{key}.{member}")
                info.size, info.mtime, info.mode = len(payload), 0, 0o644
                info.uname = info.gname = ""
                tar.addfile(info, io.BytesIO(payload))
    assert record.path.read_bytes() == reference.read_bytes()


def test_identical_input_gives_byte_identical_shards(tmp_path):
    first = write_samples(tmp_path / "a", keys_of(8), max_samples=3, dense=True)
    second = write_samples(tmp_path / "b", keys_of(8), max_samples=3, dense=True)
    for a, b in zip(first, second, strict=True):
        assert a.path.read_bytes() == b.path.read_bytes()
        assert (a.path.parent / (a.name + ".json")).read_bytes() == (b.path.parent / (b.name + ".json")).read_bytes()
        assert a.sha256 == b.sha256 and a.rows == b.rows


def test_shard_byte_bound(tmp_path):
    keys = keys_of(12)
    one_sample = write_samples(tmp_path / "probe", keys[:1])[0].bytes
    max_bytes = 3 * one_sample
    records = write_samples(tmp_path / "bounded", keys, max_samples=100, max_bytes=max_bytes)
    assert len(records) > 1
    assert all(r.bytes <= max_bytes for r in records)
    assert [k for r in records for k in r.keys] == keys
    # A shard closes only when the next sample would not fit (max_bytes is a whole number of tar records).
    for record, following in zip(records, records[1:]):
        assert record.bytes + following.rows[0]["span_size"] > max_bytes
    # A sample larger than the bound gets a shard of its own rather than failing.
    tiny = write_samples(tmp_path / "tiny", keys[:3], max_samples=100, max_bytes=1000)
    assert [r.samples for r in tiny] == [1, 1, 1] and all(r.bytes > 1000 for r in tiny)


def test_writer_refuses_bad_calls(tmp_path):
    with ShardWriter(tmp_path, PREFIX, 5, 10**6) as writer:
        writer.write("kitti_00_scan_000001", sample_members("kitti_00_scan_000001", 1), {})
        with pytest.raises(ArchiveError, match="kitti_00_scan_000001: written twice"):
            writer.write("kitti_00_scan_000001", sample_members("kitti_00_scan_000001", 1), {})
        with pytest.raises(ArchiveError, match="span_offset are set by the shard writer"):
            writer.write("kitti_00_scan_000002", sample_members("kitti_00_scan_000002", 2), {"span_offset": 0})
        with pytest.raises(ArchiveError, match="'overlap_min' is nan"):
            writer.write("kitti_00_scan_000002", sample_members("kitti_00_scan_000002", 2), {"overlap_min": np.nan})
        with pytest.raises(ArchiveError, match="unknown members notes.txt"):
            writer.write("kitti_00_scan_000002", {"notes.txt": b"x"}, {})
    with pytest.raises(ArchiveError, match="shard prefix 'kitti.00'"):
        ShardWriter(tmp_path, "kitti.00", 5, 10**6)
    with pytest.raises(ArchiveError, match="max_samples must be at least 1"):
        ShardWriter(tmp_path, PREFIX, 0, 10**6)
    # Writing over completed shards is refused: a resumed run must continue after them.
    with pytest.raises(ArchiveError, match="exists already"):
        with ShardWriter(tmp_path, PREFIX, 5, 10**6) as writer:
            writer.write("kitti_00_scan_000009", sample_members("kitti_00_scan_000009", 9), {})


def test_failure_inside_writer_leaves_only_completed_shards(tmp_path):
    with pytest.raises(RuntimeError):
        with ShardWriter(tmp_path, PREFIX, 2, 10**6) as writer:
            for key in keys_of(5):
                writer.write(key, sample_members(key, int(key[-6:])), {})
            raise RuntimeError("worker died")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        shard_name(PREFIX, 0), shard_name(PREFIX, 0) + ".json", shard_name(PREFIX, 1), shard_name(PREFIX, 1) + ".json"
    ]
    assert [r.keys for r in scan_completed(tmp_path, PREFIX)] == [keys_of(2), keys_of(2, 2)]


# --- resume --------------------------------------------------------------------------------------


def test_scan_of_interrupted_run_and_resume_reproduce_the_uninterrupted_shards(tmp_path):
    keys = keys_of(8)
    reference = write_samples(tmp_path / "reference", keys, max_samples=2)
    assert len(reference) == 4
    run = tmp_path / "run"
    run.mkdir()
    # What a killed run can leave: shards 0 and 1 complete, shard 2 renamed but without its sidecar,
    # shard 3 half-written under its temporary name, a sidecar temporary.
    for record in reference[:2]:
        shutil.copy(record.path, run)
        shutil.copy(record.path.with_name(record.name + ".json"), run)
    shutil.copy(reference[2].path, run)
    (run / (reference[3].name + ".tmp.4242")).write_bytes(reference[3].path.read_bytes()[:700])
    (run / (reference[2].name + ".json.tmp.4242")).write_bytes(b'{"format": ')
    (run / "other-prefix-000000.tar").write_bytes(b"not ours")

    completed = scan_completed(run, PREFIX)
    assert [r.name for r in completed] == [r.name for r in reference[:2]]
    assert completed == [dataclasses.replace(r, path=run / r.name) for r in reference[:2]]
    assert sorted(p.name for p in run.iterdir()) == sorted(
        [r.name for r in completed] + [r.name + ".json" for r in completed] + ["other-prefix-000000.tar"]
    )

    done, next_index = resume_point(completed)
    assert done == set(keys[:4]) and next_index == 2
    resumed = write_samples(run, [k for k in keys if k not in done], max_samples=2, start_index=next_index)
    assert [r.name for r in resumed] == [r.name for r in reference[2:]]
    for record in reference:
        assert (run / record.name).read_bytes() == record.path.read_bytes()
    assert [r.sha256 for r in scan_completed(run, PREFIX, verify_sha256=True)] == [r.sha256 for r in reference]


def test_scan_removes_truncated_and_mismatching_shards(tmp_path):
    records = write_samples(tmp_path, keys_of(6), max_samples=2)
    last = records[-1]
    last.path.write_bytes(last.path.read_bytes()[:-512])  # truncated after its sidecar was written
    assert [r.index for r in scan_completed(tmp_path, PREFIX)] == [0, 1]
    assert not last.path.exists() and not last.path.with_name(last.name + ".json").exists()

    # Same size, different bytes: only the checksum notices.
    middle = records[1]
    data = bytearray(middle.path.read_bytes())
    data[middle.rows[0]["offset_keypoints"] + 200] ^= 0xFF
    middle.path.write_bytes(bytes(data))
    assert [r.index for r in scan_completed(tmp_path, PREFIX)] == [0, 1]
    assert [r.index for r in scan_completed(tmp_path, PREFIX, verify_sha256=True)] == [0]

    # An orphan sidecar (its tar gone) and a sidecar that does not parse are removed.
    first = records[0]
    sidecar = first.path.with_name(first.name + ".json")
    record_json = json.loads(sidecar.read_text())
    sidecar.write_text("{broken")
    assert scan_completed(tmp_path, PREFIX) == []
    assert list(tmp_path.iterdir()) == []
    assert record_json["samples"] == 2


def test_scan_refuses_a_gap(tmp_path):
    records = write_samples(tmp_path, keys_of(6), max_samples=2)
    records[0].path.unlink()
    with pytest.raises(ArchiveError, match=f"shard {shard_name(PREFIX, 0)} is missing"):
        scan_completed(tmp_path, PREFIX)


def test_scan_of_missing_directory_is_empty(tmp_path):
    assert scan_completed(tmp_path / "nothing", PREFIX) == []
    assert resume_point([]) == (set(), 0)


# --- webdataset ----------------------------------------------------------------------------------


def test_webdataset_reads_the_shards(tmp_path):
    keys = keys_of(5)
    records = write_samples(tmp_path, keys, max_samples=2, dense=True)
    dataset = webdataset.WebDataset([str(r.path) for r in records], shardshuffle=False, empty_check=False)
    seen = []
    for item in dataset:
        expected = sample_members(item["__key__"], int(item["__key__"][-6:]), dense=True)
        assert {k: v for k, v in item.items() if not k.startswith("__")} == expected
        assert decode_sample(item).key == item["__key__"]
        seen.append(item["__key__"])
    assert seen == keys


def test_scan_refuses_shards_of_another_config(tmp_path):
    with ShardWriter(tmp_path, PREFIX, 2, 10**6, fingerprint="0123abcd") as writer:
        for key in keys_of(3):
            writer.write(key, sample_members(key, int(key[-6:])), {})
    assert [r.fingerprint for r in scan_completed(tmp_path, PREFIX, fingerprint="0123abcd")] == ["0123abcd"] * 2
    with pytest.raises(ArchiveError, match="config fingerprint 0123abcd, this run's is ffff0000"):
        scan_completed(tmp_path, PREFIX, fingerprint="ffff0000")
    assert len(scan_completed(tmp_path, PREFIX)) == 2
