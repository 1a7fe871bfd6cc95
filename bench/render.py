"""Benchmark: time to render one 1241x376 stereo pair with all ground truth (target <= 1 s).

Prints medians over several frames of a KITTI-like sequence: the render
(left + right ray casting and shading, depth, disparity, flow to the next
frame, dynamic mask, object ids) and, separately, writing the frame (two
PNGs and the truth file).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from labelgen.synth.config import SynthConfig
from labelgen.synth.frame import FrameRenderer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=9, help="frames to time")
    parser.add_argument("--threads", type=int, default=0, help="open3d threads (0 = library default)")
    args = parser.parse_args()
    if args.threads:
        import open3d as o3d

        o3d.utility.set_max_threads(args.threads)
    cfg = SynthConfig.preset("kitti", frames=args.frames + 1)
    t0 = time.perf_counter()
    frames = FrameRenderer.from_config(cfg)
    setup = time.perf_counter() - t0
    render, write = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.frames):
            t0 = time.perf_counter()
            frame = frames.render(k)
            t1 = time.perf_counter()
            frames.write(Path(tmp), k, frame)
            render.append(t1 - t0)
            write.append(time.perf_counter() - t1)
    med_r, med_w = statistics.median(render), statistics.median(write)
    print(f"synthetic render, {cfg.width}x{cfg.height} KITTI-like, {args.frames} frames")
    print(f"  scene + renderer set-up      {setup * 1000:8.1f} ms (once per sequence)")
    print(f"  render stereo pair + truth   {med_r * 1000:8.1f} ms median (min {min(render) * 1000:.1f})")
    print(f"  write PNGs + truth file      {med_w * 1000:8.1f} ms median")
    print(f"  target <= 1000 ms per pair:  {'met' if med_r <= 1.0 else 'MISSED'} ({med_r / 1.0:.2f} of budget)")


if __name__ == "__main__":
    main()
