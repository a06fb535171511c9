"""One stage timer for the whole pipeline: `with timer("deskew"): ...` adds the block's wall time to
`timer.seconds["deskew"]`; timers of workers are merged into the sequence's with `add`."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Iterator


class StageTimer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start

    def add(self, seconds: dict[str, float]) -> None:
        for stage, value in seconds.items():
            self.seconds[stage] += value

    def as_dict(self) -> dict[str, float]:
        return dict(self.seconds)
