"""Benchmark: DeepVIO inference latency per frame at batch 1 (paper: 7.81 ms on a GTX 1080 Ti, KITTI).

One pair per call with the LSTM and bias state carried and the status update on (VIO-U), as
`trainer eval` runs it, for the paper configuration (640x192 RGB) and the small one (320x128).
Weights are random (created here): latency does not depend on their values.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from trainer.models import DeepVIO, ModelConfig


@torch.no_grad()
def latency_ms(config: ModelConfig, device: torch.device, calls: int, warmup: int = 3) -> float:
    """Median ms per call of one pair at batch 1."""
    model = DeepVIO(config).to(device).eval()
    frames = torch.randn(1, 1, config.channels, config.height, config.width, device=device)
    imu = torch.randn(1, 1, 11, 6, device=device)
    hidden, bias, times = None, None, []
    for k in range(warmup + calls):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = model(frames, imu, bias, hidden)
        if device.type == "cuda":
            torch.cuda.synchronize()
        if k >= warmup:
            times.append(1000 * (time.perf_counter() - start))
        hidden, bias = out["hidden"], out["next_bias"]
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--tiny", action="store_true", help="the small network at 128x64 only: a dry run")
    args = parser.parse_args()
    device = torch.device(args.device)
    paper = [("paper 640x192 RGB", ModelConfig(in_channels=6))]
    paper.append(("small 320x128 grey", ModelConfig.small(in_channels=2)))
    tiny = [("tiny 128x64 grey", ModelConfig.small(height=64, width=128, in_channels=2))]
    configs = tiny if args.tiny else paper
    for name, config in configs:
        ms = latency_ms(config, device, args.calls)
        print(f"{args.device} {name}: {ms:.2f} ms per frame (median of {args.calls} calls, batch 1)")


if __name__ == "__main__":
    main()
