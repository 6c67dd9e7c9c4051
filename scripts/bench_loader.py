"""The clip loader's image path against an earlier source tree's, side by side in one process: the same clips,
loads alternating, and a bit-for-bit comparison of every clip's tensors.

    git archive <commit> src | tar -x -C /tmp/before
    OMP_NUM_THREADS=1 python scripts/bench_loader.py --data INDEX --before /tmp/before/src [--rounds 5]

The earlier tree's ``data/transforms.py`` and ``data/dataset.py`` are loaded from their files under other module
names (the rest of the package is shared), so a change confined to those two files is what is compared. Prints one
JSON object: seconds per clip (median over rounds) of each, their ratio, and whether every tensor is identical.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from driveworld.data.dataset import ClipDataset


def _before_dataset(src: Path) -> type:
    def load(name: str, path: Path):
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module

    transforms = load("before_transforms", src / "driveworld/data/transforms.py")
    dataset = load("before_dataset", src / "driveworld/data/dataset.py")
    dataset.apply, dataset.ImageAug = transforms.apply, transforms.ImageAug  # its own image path, not ours
    return dataset.ClipDataset


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else a[k] == b[k] for k in a)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data", type=Path, required=True, help="a prepared index.npz")
    p.add_argument("--before", type=Path, required=True, help="the earlier tree's src/ folder")
    p.add_argument("--image-size", default="128x352", help="HEIGHTxWIDTH the clips are loaded at")
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    size = tuple(int(v) for v in args.image_size.split("x"))
    kinds = {"before": _before_dataset(args.before), "now": ClipDataset}
    results = {}
    for augment in (True, False):
        sets = {k: cls(args.data, image_size=size, augment=augment, occupancy=False, split="train")
                for k, cls in kinds.items()}
        picks = [i * max(1, len(sets["now"]) // args.clips) for i in range(args.clips)]
        identical = all(_same(sets["before"][i], sets["now"][i]) for i in picks)  # also the warm-up
        times: dict[str, list[float]] = {k: [] for k in sets}
        for _ in range(args.rounds):
            for k, ds in sets.items():
                t = time.perf_counter()
                for i in picks:
                    ds[i]
                times[k].append((time.perf_counter() - t) / len(picks))
        med = {k: statistics.median(v) for k, v in times.items()}
        results["augment" if augment else "plain"] = {
            "before_s_per_clip": round(med["before"], 4), "now_s_per_clip": round(med["now"], 4),
            "speedup": round(med["before"] / med["now"], 3), "identical": identical}
    print(json.dumps({"image_size": list(size), "clips": args.clips, "rounds": args.rounds, **results}))


if __name__ == "__main__":
    main()
