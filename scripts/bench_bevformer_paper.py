"""The BEVFormer encoder alone (the paper preset's view transform): one training forward (+ backward) with a
previous BEV, fp32, CPU. Defaults are the paper size: BEV 200 x 200 x 256, 6 layers, 8 heads, 6 cameras, 4 FPN
levels at strides 8-64 of 900 x 1600. Prints one JSON object: wall seconds, peak resident MB of this process
(``ru_maxrss``; run one size per process, since the peak never goes down), the resident MB before the step, the
sizes, threads, torch version and the load average.

    PYTHONPATH=src OMP_NUM_THREADS=1 python scripts/bench_bevformer_paper.py --bev 100 --image 450x800 --layers 2
"""

import argparse
import ctypes
import json
import math
import os
import resource
import time

import torch

from driveworld.bench.step import nuscenes_rig
from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.view_transform import BEVGrid, scale_intrinsics


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bev", type=int, default=200, help="BEV cells per side (paper: 200)")
    ap.add_argument("--image", default="900x1600", help="image HxW; levels at strides 8, 16, 32, 64")
    ap.add_argument("--layers", type=int, default=6)
    ap.add_argument("--cameras", type=int, default=6)
    ap.add_argument("--checkpointing", type=int, default=1, help="1: activation checkpointing (the paper preset's)")
    ap.add_argument("--chunk", type=int, default=0, help="chunk_cameras (0: the encoder's default)")
    ap.add_argument("--forward-only", action="store_true", help="the training forward without the backward")
    ap.add_argument("--mmap-threshold", type=int, default=0,
                    help="bytes: glibc serves allocations from this size up with mmap and unmaps them when freed "
                         "(mallopt M_MMAP_THRESHOLD); 0 leaves glibc's default, a threshold that grows to the largest "
                         "freed block (up to 32 MB) and keeps freed heap resident")
    args = ap.parse_args()
    if args.mmap_threshold:
        ctypes.CDLL("libc.so.6").mallopt(-3, args.mmap_threshold)  # M_MMAP_THRESHOLD (malloc.h)
    h, w = (int(s) for s in args.image.lower().split("x"))
    n = args.cameras
    torch.manual_seed(0)
    grid = BEVGrid(nx=args.bev, ny=args.bev)
    enc = BEVFormerEncoder(256, grid, n, args.layers, 8, 4, 4, 8, 4, chunk_cameras=args.chunk).train()
    shapes = [(math.ceil(h / s), math.ceil(w / s)) for s in (8, 16, 32, 64)]
    feats = [torch.randn(1, n, 256, fh, fw, requires_grad=True) for fh, fw in shapes]
    k, e = nuscenes_rig(n, (h, w))
    k, e = scale_intrinsics(k.reshape(1, n, 3, 3), 8), e.reshape(1, n, 4, 4)
    prev, cur2prev = torch.randn(1, 256, args.bev, args.bev), torch.eye(4)[None].clone()
    cur2prev[0, 0, 3] = 0.5
    before = _rss_mb()
    start = time.perf_counter()
    out = enc(feats, k, e, prev, cur2prev, checkpointing=bool(args.checkpointing))
    forward = time.perf_counter() - start
    if not args.forward_only:
        out.square().mean().backward()
    wall = time.perf_counter() - start
    report = {"bev": args.bev, "image": [h, w], "levels": shapes, "layers": args.layers, "cameras": n,
              "checkpointing": bool(args.checkpointing), "chunk_cameras": args.chunk,
              "backward": not args.forward_only, "fwd_s": round(forward, 2), "wall_s": round(wall, 2),
              "rss_before_mb": round(before), "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                                                                   / 1024),
              "peak_vm_mb": round(_status_kb("VmPeak") / 1024), "mmap_threshold": args.mmap_threshold,
              "threads": torch.get_num_threads(), "torch": torch.__version__,
              "loadavg": [round(x, 2) for x in os.getloadavg()]}
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
