"""One curated sample (a multi-view registration instance) as WebDataset members, and back.

Members (file names inside a shard are `<key>.<member>`):
  meta.json        key, dataset, sequence, kind, views, overlap matrix, curation parameters, ... (sorted keys)
  poses.npy        (N, 4, 4) float64, world-from-view
  view_sizes.npy   (N,) int32, keypoints per view
  keypoints.npy    (K, 3) float32, each view's keypoints in its own frame, views concatenated
  features.npy     (K, D) float32, one descriptor per keypoint
  dense_sizes.npy  (N,) int32, optional: points per dense view
  dense.npy        (P, 3) float32, optional: the voxelized dense views, each in its own frame

The dense members come last so that a reader that does not need them reads one contiguous prefix
of the sample. Arrays are written with `np.save` (no pickle), so equal inputs give equal bytes.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass

import numpy as np

from .errors import ArchiveError

MEMBERS = (
    "meta.json",
    "poses.npy",
    "view_sizes.npy",
    "keypoints.npy",
    "features.npy",
    "dense_sizes.npy",
    "dense.npy",
)
REQUIRED_MEMBERS = MEMBERS[:5]
DENSE_MEMBERS = MEMBERS[5:]

# WebDataset splits a file name into key and member at the first dot, and skips names starting with "__".
_KEY_PATTERN = re.compile(r"^(?!__)[A-Za-z0-9_-]+$")


def member_stem(member: str) -> str:
    """`view_sizes.npy` -> `view_sizes`: the member's name in manifest columns."""
    return member.split(".", 1)[0]


def check_key(key: str) -> str:
    if not isinstance(key, str) or not _KEY_PATTERN.match(key):
        raise ArchiveError(
            f"sample key {key!r}: use letters, digits, '_' and '-' only (no dots, not starting with '__')"
        )
    return key


@dataclass(frozen=True)
class View:
    pose: np.ndarray  # (4, 4) float64, world-from-view
    keypoints: np.ndarray  # (K_i, 3) float32, view frame
    features: np.ndarray  # (K_i, D) float32
    dense: np.ndarray | None  # (P_i, 3) float32, view frame, when the sample stores dense views


@dataclass
class Sample:
    key: str
    meta: dict
    poses: np.ndarray  # (N, 4, 4) float64
    view_sizes: np.ndarray  # (N,) int32
    keypoints: np.ndarray  # (K, 3) float32
    features: np.ndarray  # (K, D) float32
    dense: np.ndarray | None = None  # (P, 3) float32
    dense_sizes: np.ndarray | None = None  # (N,) int32

    @property
    def n_views(self) -> int:
        return len(self.view_sizes)

    @property
    def n_tokens(self) -> int:
        return len(self.keypoints)

    @property
    def view_offsets(self) -> np.ndarray:
        """(N + 1,) int64 cumulative keypoint offsets: view i is keypoints[o[i]:o[i+1]]."""
        return np.concatenate([[0], np.cumsum(self.view_sizes, dtype=np.int64)])

    def views(self) -> list[View]:
        offsets = self.view_offsets
        dense_offsets = (
            None if self.dense_sizes is None else np.concatenate([[0], np.cumsum(self.dense_sizes, dtype=np.int64)])
        )
        out = []
        for i in range(self.n_views):
            a, b = offsets[i], offsets[i + 1]
            dense = None if dense_offsets is None else self.dense[dense_offsets[i] : dense_offsets[i + 1]]
            out.append(View(self.poses[i], self.keypoints[a:b], self.features[a:b], dense))
        return out


def json_default(value):
    """numpy values as plain JSON (for json.dumps' default=)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def encode_meta(key: str, meta: dict) -> bytes:
    if not isinstance(meta, dict):
        raise ArchiveError(f"sample {key}: meta must be a dict, got {type(meta).__name__}")
    if "key" in meta and meta["key"] != key:
        raise ArchiveError(f"sample {key}: meta.json has key {meta['key']!r}")
    try:
        text = json.dumps({**meta, "key": key}, sort_keys=True, allow_nan=False, default=json_default)
    except (TypeError, ValueError) as e:
        raise ArchiveError(f"sample {key}: meta.json: {e}") from None
    return text.encode("utf-8")


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _check_arrays(key: str, arrays: dict[str, np.ndarray | None]) -> None:
    """Shapes, dtypes, finiteness and size bookkeeping of one sample's arrays."""

    def fail(member: str, message: str):
        raise ArchiveError(f"sample {key}: {member}: {message}")

    expected = {
        "poses.npy": (np.float64, 3),
        "view_sizes.npy": (np.int32, 1),
        "keypoints.npy": (np.float32, 2),
        "features.npy": (np.float32, 2),
        "dense_sizes.npy": (np.int32, 1),
        "dense.npy": (np.float32, 2),
    }
    for member, (dtype, ndim) in expected.items():
        array = arrays.get(member)
        if array is None:
            continue
        if array.dtype != dtype or array.ndim != ndim:
            fail(member, f"expected {ndim}-d {np.dtype(dtype).name}, got {array.ndim}-d {array.dtype.name}")
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            fail(member, "contains non-finite values")

    poses, sizes = arrays["poses.npy"], arrays["view_sizes.npy"]
    keypoints, features = arrays["keypoints.npy"], arrays["features.npy"]
    if poses.shape[1:] != (4, 4):
        fail("poses.npy", f"expected shape (N, 4, 4), got {poses.shape}")
    if len(poses) < 1:
        fail("poses.npy", "a sample needs at least one view")
    if len(sizes) != len(poses):
        fail("view_sizes.npy", f"{len(sizes)} sizes for {len(poses)} poses")
    if (sizes < 0).any():
        fail("view_sizes.npy", "negative view size")
    if keypoints.shape[1] != 3:
        fail("keypoints.npy", f"expected shape (K, 3), got {keypoints.shape}")
    if int(sizes.sum(dtype=np.int64)) != len(keypoints):
        total = int(sizes.sum(dtype=np.int64))
        fail("view_sizes.npy", f"sizes sum to {total}, but there are {len(keypoints)} keypoints")
    if len(features) != len(keypoints):
        fail("features.npy", f"{len(features)} rows for {len(keypoints)} keypoints")

    dense, dense_sizes = arrays.get("dense.npy"), arrays.get("dense_sizes.npy")
    if (dense is None) != (dense_sizes is None):
        present, missing = ("dense.npy", "dense_sizes.npy") if dense is not None else ("dense_sizes.npy", "dense.npy")
        fail(missing, f"missing while {present} is present")
    if dense is not None:
        if dense.shape[1] != 3:
            fail("dense.npy", f"expected shape (P, 3), got {dense.shape}")
        if len(dense_sizes) != len(poses):
            fail("dense_sizes.npy", f"{len(dense_sizes)} sizes for {len(poses)} poses")
        if (dense_sizes < 0).any():
            fail("dense_sizes.npy", "negative view size")
        if int(dense_sizes.sum(dtype=np.int64)) != len(dense):
            total = int(dense_sizes.sum(dtype=np.int64))
            fail("dense_sizes.npy", f"sizes sum to {total}, but there are {len(dense)} points")


def encode_sample(
    key: str,
    meta: dict,
    poses: np.ndarray,
    view_sizes: np.ndarray,
    keypoints: np.ndarray,
    features: np.ndarray,
    dense: np.ndarray | None = None,
    dense_sizes: np.ndarray | None = None,
) -> dict[str, bytes]:
    """Member name -> bytes, in MEMBERS order; byte-identical for identical inputs."""
    check_key(key)

    def cast(value, dtype):
        return None if value is None else np.asarray(value).astype(dtype, copy=False)

    arrays = {
        "poses.npy": cast(poses, np.float64),
        "view_sizes.npy": cast(view_sizes, np.int32),
        "keypoints.npy": cast(keypoints, np.float32),
        "features.npy": cast(features, np.float32),
        "dense_sizes.npy": cast(dense_sizes, np.int32),
        "dense.npy": cast(dense, np.float32),
    }
    _check_arrays(key, arrays)
    members = {"meta.json": encode_meta(key, meta)}
    members.update({name: _npy_bytes(array) for name, array in arrays.items() if array is not None})
    return members


def decode_sample(members: dict[str, bytes]) -> Sample:
    """Inverse of encode_sample. Also takes a WebDataset sample dict (its `__key__`, `__url__`, ... are
    checked or ignored). Raises ArchiveError naming the key and member for anything malformed."""
    key = members.get("__key__")
    where = key if key is not None else "<unknown key>"
    unknown = sorted(name for name in members if not name.startswith("__") and name not in MEMBERS)
    if unknown:
        raise ArchiveError(f"sample {where}: unknown members {', '.join(unknown)}")
    missing = [name for name in REQUIRED_MEMBERS if name not in members]
    if missing:
        raise ArchiveError(f"sample {where}: missing members {', '.join(missing)}")

    try:
        meta = json.loads(members["meta.json"])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArchiveError(f"sample {where}: meta.json: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("key"), str):
        raise ArchiveError(f"sample {where}: meta.json: expected an object with a string 'key'")
    if key is not None and meta["key"] != key:
        raise ArchiveError(f"sample {key}: meta.json names key {meta['key']!r}")
    key = meta["key"]

    arrays: dict[str, np.ndarray | None] = {}
    for name in MEMBERS[1:]:
        if name not in members:
            continue
        try:
            arrays[name] = np.load(io.BytesIO(members[name]), allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise ArchiveError(f"sample {key}: {name}: not a valid .npy array ({e})") from None
    _check_arrays(key, arrays)
    return Sample(
        key=key,
        meta=meta,
        poses=arrays["poses.npy"],
        view_sizes=arrays["view_sizes.npy"],
        keypoints=arrays["keypoints.npy"],
        features=arrays["features.npy"],
        dense=arrays.get("dense.npy"),
        dense_sizes=arrays.get("dense_sizes.npy"),
    )
