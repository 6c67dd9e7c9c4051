"""Occupancy readers, grids and majority resampling."""

from __future__ import annotations

import numpy as np
import pytest

from driveworld.classes import FREE, OCC
from driveworld.data import DataError
from driveworld.data.index import ClipIndex
from driveworld.data.occupancy import (
    OCC3D_GRID,
    OPENSCENE_GRID,
    OPENSCENE_TO_OCC3D,
    read_occ3d,
    read_openscene,
    resample,
    resample_flow,
    resample_majority,
    resample_mask,
)
from driveworld.sim.export_openscene import OCC3D_TO_OPENSCENE, OPENSCENE_CLASSES, occupancy_to_sparse

CAR, POLE, ROAD = OCC["car"], OCC["manmade"], OCC["driveable_surface"]


def test_majority_prefers_any_occupied_class_and_breaks_ties_to_the_lower_id():
    sem = np.full((4, 2, 2), FREE)
    sem[0, 0, 0] = POLE  # block 0: one pole among 7 free voxels -> pole (thin structures survive)
    sem[2:4, :, :] = CAR  # block 1: 4 car ...
    sem[2, :, :] = ROAD  # ... becomes 4 road + 4 car: a tie -> the lower id (car = 4 < road = 11)
    out = resample_majority(sem, (2, 1, 1))
    assert out.dtype == np.int64 and out[:, 0, 0].tolist() == [POLE, CAR]
    assert resample_majority(np.full((2, 2, 2), FREE), (1, 1, 1))[0, 0, 0] == FREE
    mixed = np.array([CAR, CAR, ROAD, FREE, FREE, FREE, FREE, FREE]).reshape(2, 2, 2)
    assert resample_majority(mixed, (1, 1, 1))[0, 0, 0] == CAR  # 5 free lose to 2 car
    with pytest.raises(ValueError, match="must divide"):
        resample_majority(sem, (3, 1, 1))


def test_masks_resample_with_any_or_all_and_flow_follows_the_winning_class():
    mask = np.zeros((2, 2, 2), bool)
    mask[0, 0, 0] = True
    assert resample_mask(mask, (1, 1, 1))[0, 0, 0] and not resample_mask(mask, (1, 1, 1), "all")[0, 0, 0]
    assert resample_mask(np.ones((2, 2, 2), bool), (1, 1, 1), "all")[0, 0, 0]
    sem = np.array([CAR, CAR, ROAD, ROAD, ROAD, FREE, FREE, FREE]).reshape(2, 2, 2)
    flow = np.zeros((2, 2, 2, 2), np.float32)
    flow.reshape(-1, 2)[:2] = [[4.0, 2.0], [2.0, 0.0]]  # the two car voxels; the road is static
    coarse = resample_majority(sem, (1, 1, 1))
    assert coarse[0, 0, 0] == ROAD  # 3 road beat 2 car
    assert np.allclose(resample_flow(flow, sem, coarse), 0.0)  # road voxels do not move
    sem.reshape(-1)[2] = CAR  # now 3 car, 2 road: the car's mean flow, not diluted by the road
    coarse = resample_majority(sem, (1, 1, 1))
    assert np.allclose(resample_flow(flow, sem, coarse)[0, 0, 0], [2.0, 2.0 / 3.0])


def test_occ3d_reader_checks_the_grid_and_the_archive(world, tmp_path):
    sample = world.scenes[0].frames[0]
    labels = read_occ3d(world.nus_root / _first(world, "occ"), world.nus_root / _first(world, "flow"))
    assert labels.grid == OCC3D_GRID and labels.semantics.dtype == np.int64
    assert np.array_equal(labels.semantics, sample.occ_semantics)
    assert np.array_equal(labels.mask_camera, sample.mask_camera > 0) and labels.flow.shape == (200, 200, 16, 2)
    small = resample(labels, (100, 100, 8))
    assert small.grid.shape == (100, 100, 8) and small.grid.voxel == pytest.approx((0.8, 0.8, 0.8))
    wrong = tmp_path / "labels.npz"
    np.savez(wrong, semantics=np.zeros((100, 200, 16), np.uint8), mask_lidar=np.zeros((100, 200, 16), np.uint8),
             mask_camera=np.zeros((100, 200, 16), np.uint8))
    with pytest.raises(DataError, match=r"labels.npz: semantics has shape \(100, 200, 16\), expected \(200, 200, 16\)"):
        read_occ3d(wrong)
    cut = tmp_path / "cut.npz"
    cut.write_bytes((world.nus_root / _first(world, "occ")).read_bytes()[:500])
    with pytest.raises(DataError, match="cut.npz: truncated or corrupt npz"):
        read_occ3d(cut)


def test_openscene_reader_maps_classes_back_to_occ3d_ids_on_its_own_grid(world):
    frame = world.scenes[0].frames[0]
    labels = read_openscene(world.os_root / _first(world, "occ", world.os_index),
                            world.os_root / _first(world, "flow", world.os_index))
    assert labels.grid == OPENSCENE_GRID and labels.mask_camera.all()
    # Every class the exporter writes comes back as its representative, which the exporter maps onto itself.
    for name in set(OCC3D_TO_OPENSCENE.values()):
        assert OCC3D_TO_OPENSCENE[OPENSCENE_TO_OCC3D[name]] == name
    assert set(OPENSCENE_TO_OCC3D) == set(OPENSCENE_CLASSES)
    expected = frame.openscene["semantics"].astype(np.int64)
    representative = {i: OCC[OPENSCENE_TO_OCC3D[OCC3D_TO_OPENSCENE[c]]] for c, i in OCC.items()}
    assert np.array_equal(labels.semantics, np.vectorize(representative.get)(expected))
    _, rows = occupancy_to_sparse(frame.openscene["semantics"], frame.openscene["flow"])
    moving = labels.flow.reshape(-1, 2).any(axis=1).sum()
    assert moving == rows.any(axis=1).sum() > 0


def _first(world, field, index=None):
    return ClipIndex.load(index or world.nus_index).samples[0][field]
