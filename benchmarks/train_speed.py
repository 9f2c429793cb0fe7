"""Benchmark: training speed of each preset's network (forward, backward and Adam step).

Times ``--batches`` training steps of the preset's network on random inputs of its shape
(its points per sphere, batch size, 10 input channels: xyz, normal, curvature, RGB; K
keypoints), after two warm-up steps, and projects the time of an epoch of ``--examples``
examples and of the preset's epochs: what a run of that size costs on this machine. A preset
that cuts its batches to several point counts (``training.point_counts``) is timed at each,
and its step is their mean as the draw weighs them. Example generation (about 2 frames/s on
two cores) and validation come on top.

    .venv/bin/python benchmarks/train_speed.py [--presets fast,paper] [--batches 10]
        [--examples 30000] [--keypoints 60] [--device cpu] [--dtypes float32,bfloat16]
"""
from __future__ import annotations

import argparse
import time

import torch

from pointvotenet.config import preset
from pointvotenet.model.network import PointVoteNet, torch_dtype
from pointvotenet.training.train import training_step

IN_CHANNELS = 10


def time_steps(config, batches: int, keypoints: int, device: str, dtype_name: str,
               in_channels: int = IN_CHANNELS, num_points: int | None = None) -> float:
    """Seconds per training step of the config's network on its batch shape (random inputs,
    after two warm-up steps), in ``dtype_name``, on ``num_points`` points (None: all of
    ``sampling.num_points``)."""
    generator = torch.Generator().manual_seed(0)
    net = PointVoteNet(in_channels, keypoints, config.network).to(device).train()
    optimiser = torch.optim.Adam(net.parameters(), lr=config.training.learning_rate)
    shape = (config.training.batch_size, in_channels, num_points or config.sampling.num_points)
    x = torch.randn(shape, generator=generator).to(device)
    y_cls = (torch.rand(shape[0], generator=generator) < 0.5).float().to(device)
    y_seg = torch.randint(0, keypoints + 1, (shape[0], shape[2]), generator=generator).to(device)
    dtype = torch_dtype(dtype_name, device)

    def step() -> None:
        training_step(net, optimiser, x, y_cls, y_seg, config.training, dtype)

    for _ in range(2):
        step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(batches):
        step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / batches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", default="fast,paper")
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--examples", type=int, default=30000, help="examples per epoch (a 200-scene run: 25,000-32,000)")
    parser.add_argument("--keypoints", type=int, default=60)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtypes", default="float32,bfloat16", help="the training arithmetic(s) to time")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    print("| preset | arithmetic | points | batch | epochs | ms / batch | examples / s | minutes / epoch | hours for all epochs |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.presets.split(","):
        config = preset(name)
        full = config.sampling.num_points
        counts = [min(n, full) for n in config.training.point_counts] or [full]
        for dtype_name in args.dtypes.split(","):
            at = {n: time_steps(config, args.batches, args.keypoints, args.device, dtype_name, num_points=n)
                  for n in sorted(set(counts))}
            seconds = sum(at[n] for n in counts) / len(counts)
            rate = config.training.batch_size / seconds
            epoch_min = args.examples / rate / 60
            points = "/".join(map(str, counts))
            print(f"| {name} | {dtype_name} | {points} | {config.training.batch_size} | "
                  f"{config.training.epochs} | {seconds * 1e3:.0f} | {rate:.0f} | {epoch_min:.1f} | "
                  f"{epoch_min * config.training.epochs / 60:.1f} |")


if __name__ == "__main__":
    main()
