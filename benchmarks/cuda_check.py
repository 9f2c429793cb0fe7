"""Prepared check for a machine with a CUDA GPU (not run on the 2-core development machine).

    python benchmarks/cuda_check.py [RUN_DIR DATASET_DIR] [--frames 8] [--split test]

1. Voting: ``vote_batch`` on 16 anchors of random correspondences around a known pose, on
   the CPU and on the GPU: the poses must agree (1e-6) and the times are printed.
2. The network: ``PointVoteNet`` on the GPU (float32 and bfloat16) against the CPU's folded
   float32 copy on the same inputs: logits within bfloat16's precision.
3. With a run and a dataset: ``Detector(run, device="cuda")`` against ``device="cpu"`` on the
   first ``--frames`` frames of the split: the time per stage on each, and how many frames
   give the same pose (within 1 mm and 0.1 degree).

Exit status 1 when CUDA is missing or a check fails. Runs in well under a minute without a
run folder; about ``--frames`` x 3 s with one.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch


def voting_check() -> bool:
    from pointvotenet.detection.voting import Correspondences, vote_batch
    from pointvotenet.geometry.transforms import apply, make_transform, random_rotation, rotate

    rng = np.random.default_rng(0)
    batch = []
    for _ in range(16):
        d = rng.standard_normal((300, 3))
        normals = d / np.linalg.norm(d, axis=1, keepdims=True)
        points = normals * [0.06, 0.04, 0.03]
        T = make_transform(random_rotation(rng), rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.8])
        batch.append(Correspondences(points, normals, apply(T, points) + rng.normal(0, 0.001, (300, 3)), rotate(T, normals)))
    results, seconds = {}, {}
    for device in ("cpu", "cuda"):
        vote_batch(batch, np.zeros(3), 30, candidates=64, device=device)  # warm-up
        start = time.perf_counter()
        results[device] = vote_batch(batch, np.zeros(3), 30, candidates=64, device=device)
        seconds[device] = time.perf_counter() - start
    worst = max(np.abs(a.T_cam_model - b.T_cam_model).max() for a, b in zip(results["cpu"], results["cuda"]))
    print(f"voting, 16 anchors x 300 correspondences x 30 angles: cpu {seconds['cpu'] * 1e3:.1f} ms, "
          f"cuda {seconds['cuda'] * 1e3:.1f} ms; largest pose difference {worst:.2e}")
    return worst < 1e-6


def network_check() -> bool:
    from pointvotenet.config import preset
    from pointvotenet.model.network import FoldedPointVoteNet, PointVoteNet

    torch.manual_seed(0)
    net = PointVoteNet(10, 40, preset("fast").network).eval()
    x = torch.randn(64, 10, 256)
    with torch.inference_mode():
        reference = FoldedPointVoteNet(net).classify(x)
        ok = True
        for dtype in (torch.float32, torch.bfloat16):
            gpu = PointVoteNet(10, 40, preset("fast").network)
            gpu.load_state_dict(net.state_dict())
            gpu = gpu.to("cuda", dtype).eval()
            logits = gpu.classify(x.to("cuda", dtype)).float().cpu()
            error = float((logits - reference).abs().max())
            bound = 0.05 * float(reference.abs().max()) + 1e-3 if dtype == torch.bfloat16 else 1e-3
            print(f"network on cuda in {str(dtype).replace('torch.', '')}: largest logit difference {error:.2e} (bound {bound:.2e})")
            ok &= error <= bound
    return ok


def detector_check(run: str, dataset: str, split: str, frames: int) -> bool:
    from pointvotenet.detection.detector import Detector
    from pointvotenet.geometry.transforms import rotation_angle
    from pointvotenet.io.bop import BopDataset

    chosen = BopDataset(dataset).frames(split)[:frames]
    poses, stages = {}, {}
    for device in ("cpu", "cuda"):
        detector = Detector(run, device=device)
        detector.detect_frame(chosen[0])  # warm-up
        poses[device], stages[device] = [], {}
        for frame in chosen:
            result = detector.detect_frame(frame)
            poses[device].append(result.detections[0].T_cam_model if result.detections else None)
            for stage, seconds in result.timings.items():
                stages[device][stage] = stages[device].get(stage, 0.0) + seconds / len(chosen)
        print(f"detector on {device}: " + "  ".join(f"{k} {v * 1e3:.0f} ms" for k, v in stages[device].items()))
    same = sum(1 for a, b in zip(poses["cpu"], poses["cuda"]) if (a is None) == (b is None) and (
        a is None or (np.linalg.norm(a[:3, 3] - b[:3, 3]) < 1e-3 and np.rad2deg(rotation_angle(a[:3, :3], b[:3, :3])) < 0.1)))
    print(f"the same pose on {same} of {len(chosen)} frames (the network's bfloat16 differs between the devices)")
    return same >= 0.75 * len(chosen)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", nargs="?")
    parser.add_argument("dataset", nargs="?")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=8)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("no CUDA device: this check is for a GPU machine", file=sys.stderr)
        sys.exit(1)
    print(f"torch {torch.__version__}, {torch.cuda.get_device_name(0)}")
    ok = voting_check() and network_check()
    if args.run and args.dataset:
        ok &= detector_check(args.run, args.dataset, args.split, args.frames)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
