"""The end-of-run report: summary table and JSON, histograms and sample previews."""

import json

import numpy as np
import pandas as pd
import pytest

from curate.archive import (
    ArchiveError,
    SampleReader,
    ShardWriter,
    decode_sample,
    encode_sample,
    read_manifest,
    sample_row,
    write_manifest,
)
from curate.report import format_summary, summarize, write_report
from curate.report_figures import preview_figure

EPS_OVERLAP = 0.05
RUN_INFO = {"config": {"scan": {"search": {"eps_overlap": EPS_OVERLAP}}}, "seed": 0, "version": "0.1.0"}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

STATS = {
    "sequences": {
        "00": {"keyframes": 120, "attempts": 400, "accepted": 5, "rejected": {"disconnected": 300, "too_far": 95},
               "skipped_frames": [{"frame": 17, "reason": "empty cloud"}]},
        "01": {"keyframes": 80, "attempts": 100, "accepted": 3, "rejected": {"disconnected": 90, "too_few_views": 7},
               "skipped_frames": []},
    },
    "elapsed_s": 12.5,
}


def street(rng) -> np.ndarray:
    """A 200 m street: two facades, the ground and a few poles, as world points."""
    n = 6000
    x = rng.uniform(0, 200, n)
    side = rng.choice([-8.0, 8.0], n)
    facades = np.stack([x, side + rng.normal(0, 0.05, n), rng.uniform(0, 6, n)], axis=1)
    ground = np.stack([rng.uniform(0, 200, n), rng.uniform(-8, 8, n), rng.normal(0, 0.03, n)], axis=1)
    poles = np.concatenate([np.stack([np.full(60, px), np.full(60, py), np.linspace(0, 4, 60)], axis=1)
                            for px, py in zip(rng.uniform(0, 200, 12), rng.choice([-6.0, 6.0], 12))])
    return np.concatenate([facades, ground, poles])


def voxel_iou_matrix(clouds: list[np.ndarray], voxel: float = 2.0) -> np.ndarray:
    """Voxel IoU between every two world-frame clouds (the overlap the curation stage records)."""
    occupied = [set(map(tuple, np.unique(np.floor(c / voxel).astype(int), axis=0))) for c in clouds]
    return np.array([[len(a & b) / len(a | b) for b in occupied] for a in occupied])


def street_sample(key: str, seed: int, dense: bool):
    """Views cut from the street around sensor positions along it, each in its own (yawed) frame."""
    rng = np.random.default_rng(seed)
    world = street(np.random.default_rng(0))
    n = int(rng.integers(2, 6))
    start = rng.uniform(20, 120)
    centres = np.stack([start + np.sort(rng.uniform(0, 50, n)), rng.uniform(-2, 2, n), np.full(n, 1.7)], axis=1)
    poses, clouds = [], []
    for centre in centres:
        yaw = rng.uniform(-np.pi, np.pi)
        pose = np.eye(4)
        pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        pose[:3, 3] = centre
        seen = world[np.linalg.norm(world[:, :2] - centre[:2], axis=1) < 30.0]
        poses.append(pose)
        clouds.append((seen - centre) @ pose[:3, :3])  # world -> view frame
    in_world = [c @ pose[:3, :3].T + pose[:3, 3] for c, pose in zip(clouds, poses)]
    overlap = voxel_iou_matrix(in_world)
    keypoints = [c[rng.choice(len(c), min(len(c), 150), replace=False)] for c in clouds]
    sizes = np.array([len(k) for k in keypoints])
    members = encode_sample(
        key, {"kind": "scan", "overlap": overlap}, np.stack(poses), sizes, np.concatenate(keypoints),
        rng.random((sizes.sum(), 8)),
        dense=np.concatenate(clouds) if dense else None,
        dense_sizes=[len(c) for c in clouds] if dense else None,
    )
    row = sample_row(split="validation" if seed % 4 == 3 else "train", dataset="kitti", sequence="00", kind="scan",
                     view_sizes=sizes, overlap=overlap, descriptor="fpfh", descriptor_dim=8)
    return members, row


def make_archive(directory, n_samples: int, dense: bool):
    with ShardWriter(directory, "kitti-00-scan", 4, 10**8) as writer:
        for i in range(n_samples):
            key = f"kitti_00_scan_{i:06d}"
            writer.write(key, *street_sample(key, i, dense))
    write_manifest(directory, writer.records, RUN_INFO)
    return read_manifest(directory)[0], SampleReader(directory)


@pytest.mark.parametrize(
    "dense, n_previews, previewed",
    [(False, 3, [0, 4, 7]), (True, 1, [0])],  # previews spread over the manifest
)
def test_write_report_creates_readable_files(tmp_path, dense, n_previews, previewed):
    samples, reader = make_archive(tmp_path / "archive", 8, dense)
    written = write_report(tmp_path / "report", samples, STATS, reader, n_previews=n_previews)
    names = sorted(p.name for p in written)
    previews = [n for n in names if n.startswith("preview_")]
    assert previews == [f"preview_kitti_00_scan_{i:06d}.png" for i in previewed]
    assert {"views.png", "tokens.png", "overlap.png", "summary.txt", "summary.json"} <= set(names)
    for path in written:
        data = path.read_bytes()
        assert len(data) > 1000 if path.suffix == ".png" else len(data) > 100
        if path.suffix == ".png":
            assert data.startswith(PNG_SIGNATURE)

    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["totals"] == {"keyframes": 200, "attempts": 500, "accepted": 8, "rejected": 492, "skipped": 1}
    assert summary["rejected_by_reason"] == {"disconnected": 390, "too_far": 95, "too_few_views": 7}
    assert summary["skipped_frames"] == [{"sequence": "00", "frame": 17, "reason": "empty cloud"}]
    assert summary["elapsed_s"] == 12.5
    archive = summary["archive"]
    assert archive["samples"] == 8 and archive["shards"] == 2
    assert archive["by_split"] == {"train": 6, "validation": 2}
    assert sum(archive["views_per_sample"].values()) == 8
    assert archive["tokens_total"] == int(samples["n_tokens"].sum())
    assert (tmp_path / "report" / "summary.txt").read_text() == format_summary(STATS) + "\n"
    reader.close()


def test_format_summary_table():
    text = format_summary(STATS)
    lines = text.splitlines()
    assert lines[0].split() == ["sequence", "keyframes", "attempts", "accepted", "rejected", "skipped", "frames"]
    assert lines[1].split() == ["00", "120", "400", "5", "395", "1"]
    assert lines[2].split() == ["01", "80", "100", "3", "97", "0"]
    assert lines[3].split() == ["total", "200", "500", "8", "492", "1"]
    reasons = text[text.index("rejections by reason"):].splitlines()
    assert [line.split() for line in reasons[2:5]] == [
        ["disconnected", "390", "79.3", "%"], ["too_far", "95", "19.3", "%"], ["too_few_views", "7", "1.4", "%"]
    ]
    assert "00 frame 17: empty cloud" in text
    many = {"sequences": {"00": {**STATS["sequences"]["00"],
                                 "skipped_frames": [{"frame": i, "reason": "bad"} for i in range(30)]}}}
    assert "... and 10 more" in format_summary(many)


@pytest.mark.parametrize(
    "stats, message",
    [
        ({}, "expected a dict with a 'sequences' mapping"),
        ({"sequences": {"00": {"keyframes": 1, "attempts": 1}}}, r"sequences\['00'\].accepted: expected an integer"),
        ({"sequences": {"00": {"keyframes": 1, "attempts": 1, "accepted": 1, "rejected": [3], "skipped_frames": []}}},
         r"rejected: expected a mapping"),
        ({"sequences": {"00": {"keyframes": 1, "attempts": 1, "accepted": 1, "rejected": {}, "skipped_frames": [3]}}},
         r"skipped_frames: expected a list"),
    ],
)
def test_bad_stats_are_refused(stats, message):
    with pytest.raises(ArchiveError, match=message):
        summarize(stats)


def test_empty_archive_report(tmp_path):
    write_manifest(tmp_path / "archive", [], RUN_INFO)
    samples = read_manifest(tmp_path / "archive")[0]
    with SampleReader(tmp_path / "archive") as reader:
        written = write_report(tmp_path / "report", samples, {"sequences": {}}, reader)
    assert sorted(p.name for p in written) == ["overlap.png", "summary.json", "summary.txt", "tokens.png", "views.png"]
    assert json.loads((tmp_path / "report" / "summary.json").read_text())["archive"]["samples"] == 0


def test_preview_needs_the_overlap_matrix(tmp_path):
    members, _ = street_sample("kitti_00_scan_000001", 1, dense=False)
    sample = decode_sample(members)
    sample.meta.pop("overlap")
    with pytest.raises(ArchiveError, match="kitti_00_scan_000001: meta.json needs an 'overlap' matrix"):
        preview_figure(sample, EPS_OVERLAP, tmp_path / "p.png")


def test_report_needs_the_edge_threshold(tmp_path):
    write_manifest(tmp_path, [], {"config": {}, "seed": 0, "version": "0"})
    with SampleReader(tmp_path) as reader:
        with pytest.raises(ArchiveError, match="config.<kind>.search.eps_overlap"):
            write_report(tmp_path / "report", pd.DataFrame(), STATS, reader)
