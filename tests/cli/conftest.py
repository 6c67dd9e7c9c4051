"""Tiny simulated worlds for the command-line tests: ``make_world``, and the session's one-scene ``tiny_world`` that
the run-side reliability tests share (``test_errors3``, ``test_fuzz_run``)."""

from __future__ import annotations

import pytest

from driveworld.cli import main


def make_world(root, scenes: int, seed: int):
    """``sim`` + ``prepare``: a tiny nuScenes-format root of ``scenes`` 8-keyframe scenes with its index
    (``root / "index.npz"``); returns ``root``."""
    assert main(["sim", "--preset", "tiny", "--scenes", str(scenes), "--keyframes", "8", "--seed", str(seed), "--out",
                 str(root), "--quiet"]) == 0
    assert main(["prepare", "--dataroot", str(root), "--version", "v1.0-trainval", "--occ", "occ3d", "--out",
                 str(root / "index.npz")]) == 0
    return root


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A one-scene root with its index."""
    return make_world(tmp_path_factory.mktemp("tiny_world") / "world", scenes=1, seed=1)
