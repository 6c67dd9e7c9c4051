"""A tiny simulated world shared by the run-side reliability tests (``test_errors3``, ``test_fuzz_run``)."""

from __future__ import annotations

import pytest

from driveworld.cli import main


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A one-scene, 8-keyframe nuScenes-format root with its index (``root / "index.npz"``)."""
    root = tmp_path_factory.mktemp("tiny_world") / "world"
    assert main(["sim", "--preset", "tiny", "--scenes", "1", "--keyframes", "8", "--seed", "1", "--out", str(root),
                 "--quiet"]) == 0
    assert main(["prepare", "--dataroot", str(root), "--version", "v1.0-trainval", "--occ", "occ3d", "--out",
                 str(root / "index.npz")]) == 0
    return root
