"""The project's one seeding scheme: every random draw derives from the run seed and the names of what it
is for, so a run is reproducible whatever the number of processes and the order they work in.

    entropy = [run_seed, *parts]   (a str part enters as crc32 of its UTF-8 bytes, an int as itself)
    rng(run_seed, *parts)      = numpy.random.default_rng(numpy.random.SeedSequence(entropy))
    int_seed(run_seed, *parts) = the SeedSequence's first 64-bit word >> 1 (for APIs that take an int)

Curation draws with parts (dataset, sequence, kind index[, sample or frame index, view index]); the
synthetic recordings with (sequence, purpose[, frame]); training with (stream constant, epoch, step, ...).
crc32, not hash(): Python salts string hashes per process.
"""

from __future__ import annotations

import zlib

import numpy as np


def entropy(run_seed: int, *parts: int | str) -> list[int]:
    return [int(run_seed), *(zlib.crc32(p.encode()) if isinstance(p, str) else int(p) for p in parts)]


def seed_sequence(run_seed: int, *parts: int | str) -> np.random.SeedSequence:
    return np.random.SeedSequence(entropy(run_seed, *parts))


def rng(run_seed: int, *parts: int | str) -> np.random.Generator:
    return np.random.default_rng(seed_sequence(run_seed, *parts))


def int_seed(run_seed: int, *parts: int | str) -> int:
    return int(seed_sequence(run_seed, *parts).generate_state(1, np.uint64)[0] >> 1)
