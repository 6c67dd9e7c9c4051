"""The BEVFormer encoder alone at the paper size: one forward + backward, fp32, CPU, under checkpointing (chunk 1),
then one eval forward. Prints JSON: seconds and peak resident GB (``bench.peak.PeakMemory``)."""

import json
import time

import torch

from driveworld.bench.peak import PeakMemory
from driveworld.bench.step import nuscenes_rig
from driveworld.models.bevformer import BEVFormerEncoder
from driveworld.models.view_transform import BEVGrid, scale_intrinsics

torch.manual_seed(0)
memory = PeakMemory(torch.device("cpu"))
enc = BEVFormerEncoder(256, BEVGrid(nx=200, ny=200), 6, 6, 8, 4, 4, 8, 4).train()
shapes = [(113, 200), (57, 100), (29, 50), (15, 25)]  # strides 8-64 of 900 x 1600
feats = [torch.randn(1, 6, 256, h, w, requires_grad=True) for h, w in shapes]
k, e = nuscenes_rig(6, (900, 1600))
k, e = scale_intrinsics(k.reshape(1, 6, 3, 3), 8), e.reshape(1, 6, 4, 4)
prev, cur2prev = torch.randn(1, 256, 200, 200), torch.eye(4)[None].clone()
cur2prev[0, 0, 3] = 0.5
memory.reset()
start = time.perf_counter()
out = enc(feats, k, e, prev, cur2prev, checkpointing=True)
forward = time.perf_counter()
out.square().mean().backward()
report = {"fwd_s": forward - start, "fwd_bwd_s": time.perf_counter() - start, "peak_gb": memory.peak_gb()}
print(json.dumps(report), flush=True)
enc.eval()
memory.reset()
with torch.no_grad():
    start = time.perf_counter()
    enc(feats, k, e, prev, cur2prev)
report |= {"eval_fwd_s": time.perf_counter() - start, "eval_peak_gb": memory.peak_gb()}
print(json.dumps(report))
