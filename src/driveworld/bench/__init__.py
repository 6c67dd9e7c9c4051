"""``driveworld bench``: how fast and how big one training step is, and what this machine can do.

``peak`` measures the machine (matmul / conv FLOP/s, memory high-water marks), ``step`` a training step of a
preset (time, FLOPs, MFU, per-module breakdown, activation checkpointing), ``compare`` the fast paths against
their references and our modules against lift-splat-shoot and MILE at their settings, ``cli`` the command.
"""
