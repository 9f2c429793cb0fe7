"""Benchmark: rendering speed of the synthetic generator (frames per second, 640x480).

    .venv/bin/python benchmarks/synth_speed.py [--workers 2] [--scenes 4] [--frames 5] [--style clutter]

The built-in objects, 4 targets per scene (all 8 with --style clutter, whose sensor is then
the structured-light model).
"""
from __future__ import annotations

import argparse
import tempfile
import time

from pointvotenet.synth.generate import SynthConfig, generate
from pointvotenet.synth.sources import builtin


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--style", default="plain", choices=["plain", "clutter"])
    args = parser.parse_args()
    objects = builtin()
    clutter = args.style == "clutter"
    config = SynthConfig(style=args.style, sensor_kind="structured-light" if clutter else "simple",
                         targets_per_scene=8 if clutter else 4)
    with tempfile.TemporaryDirectory() as tmp:
        generate(tmp, objects, 1, 1, seed=0, split="warmup", config=config, progress=False)
        for workers in sorted({1, args.workers}):
            start = time.perf_counter()
            n = generate(tmp, objects, args.scenes, args.frames, seed=1, split=f"w{workers}", config=config,
                         progress=False, workers=workers)
            elapsed = time.perf_counter() - start
            print(f"{args.style}  workers={workers}  frames={n}  {config.width}x{config.height}  "
                  f"{elapsed / n * 1e3:.0f} ms/frame  {n / elapsed:.2f} frames/s (start-up included)")


if __name__ == "__main__":
    main()
