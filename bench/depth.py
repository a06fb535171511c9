"""Depth back-projection throughput: VGA (640x480) depth frames back-projected per second, one process.

    python -m bench.depth [--frames 500] [--data ../shared/data]

Prints, measured on the real slambook2 (PGM) and Redwood (PNG) frames:
- back-projection alone (curate.sources.depth.BackProjector on a decoded uint16 image; target >= 200/s);
- decoding plus back-projection (read_depth + BackProjector: what a source's read() does per frame).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from curate.sources.depth import BackProjector, Intrinsics, read_depth

TARGET = 200.0


def rate(function, frames: int) -> float:
    function()
    start = time.perf_counter()
    for _ in range(frames):
        function()
    return frames / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    default = Path(os.environ.get("RAP_TEST_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=500)
    p.add_argument("--data", type=Path, default=default)
    args = p.parse_args(argv)
    cases = [("slambook2 PGM", args.data / "rgbd-slambook2" / "depth" / "1.pgm", Intrinsics(518, 519, 325.5, 253.5, 640, 480)),
             ("redwood PNG", args.data / "rgbd-redwood" / "depth" / "00000.png", Intrinsics(525, 525, 319.5, 239.5, 640, 480))]
    for name, path, intrinsics in cases:
        project = BackProjector(intrinsics, 1000.0, max_depth=6.0)
        depth = read_depth(path)
        alone = rate(lambda: project(depth), args.frames)
        with_read = rate(lambda: project(read_depth(path)), max(args.frames // 5, 20))
        verdict = "meets" if alone >= TARGET else "below"
        print(f"{name}: back-projection {alone:.0f} VGA frames/s ({verdict} the {TARGET:.0f}/s target), "
              f"decode + back-projection {with_read:.0f} frames/s, {len(project(depth))} points per frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
