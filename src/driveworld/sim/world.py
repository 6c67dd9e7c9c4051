"""Generate scenes of the embedded 4D driving world: town -> traffic -> sensors -> labels -> SceneRecord.

A *location* is one town (road network, scenery, ground texture); several scenes share a location, as nuScenes
scenes share its four maps. Each scene has its own traffic, time of day and sensor-calibration jitter. The
simulation runs at 10 Hz; keyframes (rendered and labelled) are every 0.5 s (2 Hz), like nuScenes.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import signal
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from driveworld.classes import LIDAR, NUSC_CATEGORY_TO_OCC, OCC
from driveworld.core import NUSCENES_VEHICLE, OCC3D_GRID, OPENSCENE_GRID, driving_command, yaw_to_quaternion
from driveworld.sim.ego import EgoState, ego_state
from driveworld.sim.geometry import (
    TEX_NOISE,
    TEX_VEHICLE,
    Boxes,
    Camera,
    Lighting,
    SceneGeometry,
)
from driveworld.sim.labels import (
    Actor,
    camera_visibility,
    ray_mask,
    visibility_level,
    visible_fraction,
    voxelize,
)
from driveworld.sim.record import Annotation, CanSample, FrameRecord, SceneRecord
from driveworld.sim.render import cast_lidar, render_cameras
from driveworld.sim.rig import build_rig
from driveworld.sim.scenery import Palette, StaticActor, build_map_layers, paint_ground, place_static
from driveworld.sim.town import Town, generate_town
from driveworld.sim.traffic import Traffic

DT = 0.1
KEYFRAME_EVERY = 5  # sim steps per keyframe: 2 Hz
FUTURE_KEYFRAMES = 6  # simulated past the last keyframe, for the 3 s driving command
ANNOTATION_RANGE = 55.0
EPOCH_US = 1_533_151_603_547_590  # a nuScenes-era timestamp origin


VAL_LOCATIONS = ("held_out", "shared")


@dataclass(frozen=True)
class WorldConfig:
    """Size of a generated world. ``image_size`` is (height, width)."""

    image_size: tuple[int, int] = (128, 352)
    keyframes: int = 20
    town_grid: tuple[int, int] = (3, 3)
    scenes_per_location: int = 3
    vehicles: int = 40
    pedestrians: int = 40
    ground_res: float = 0.1
    lidar_beams: int = 32
    lidar_azimuth: int = 1084
    warmup_s: float = 6.0
    val_fraction: float = 0.25
    # "held_out": the last scenes are val, so val towns are (mostly) towns no train scene visits: appearance
    # (each town samples its own palette) and layout are both new. "shared": as nuScenes' split, where val
    # scenes are other drives through the cities the train scenes cover: the last scene of a town is val.
    val_locations: str = "held_out"

    def __post_init__(self) -> None:
        if self.val_locations not in VAL_LOCATIONS:
            raise ValueError(f"WorldConfig.val_locations must be one of {VAL_LOCATIONS}, got {self.val_locations!r}")


WORLD_PRESETS: dict[str, WorldConfig] = {
    "tiny": WorldConfig(image_size=(64, 176), keyframes=10, town_grid=(3, 2), vehicles=22, pedestrians=16,
                        ground_res=0.2, lidar_azimuth=540, warmup_s=4.0),
    "small": WorldConfig(image_size=(128, 352), keyframes=20, town_grid=(3, 3), vehicles=35, pedestrians=35),
    "medium": WorldConfig(image_size=(256, 704), keyframes=40, town_grid=(4, 4), vehicles=70, pedestrians=70),
}


@dataclass
class Location:
    town: Town
    palette: Palette
    geometry: SceneGeometry  # static scenery only
    static_actors: list[StaticActor]
    layers: object
    ground_rasters: tuple[np.ndarray, tuple[float, float]]


def build_location(name: str, cfg: WorldConfig, rng: np.random.Generator) -> Location:
    town = generate_town(rng, name, *cfg.town_grid)
    palette = Palette.sample(rng)
    layers = build_map_layers(town)
    ground = paint_ground(town, layers, palette, rng, res=cfg.ground_res)
    boxes, ells, statics = place_static(town, ground, palette, rng)
    drivable = (ground.classes == OCC["driveable_surface"]).astype(np.uint8) * 255
    # nuScenes map rasters are 0.1 m per pixel from global (0, 0); upsample a coarser ground raster to that.
    rep = max(int(round(ground.res / 0.1)), 1)
    raster = np.repeat(np.repeat(drivable, rep, 0), rep, 1)
    return Location(town, palette, SceneGeometry(ground, boxes, ells), statics, layers,
                    (raster, (ground.x0, ground.y0)))


def sample_lighting(rng: np.random.Generator) -> tuple[Lighting, str]:
    kind = str(rng.choice(["day", "day", "day", "dusk", "overcast"]))
    az = rng.uniform(0, 2 * np.pi)
    elev = {"day": rng.uniform(0.5, 1.2), "dusk": rng.uniform(0.08, 0.25), "overcast": rng.uniform(0.6, 1.2)}[kind]
    sun = np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
    if kind == "day":
        return Lighting(sun, np.array([1.0, 0.97, 0.9]), 0.35), kind
    if kind == "dusk":
        return Lighting(sun, np.array([1.0, 0.7, 0.45]), 0.3, np.array([0.95, 0.65, 0.45]),
                        np.array([0.3, 0.35, 0.6]), 0.85), kind
    return Lighting(sun, np.array([0.5, 0.5, 0.52]), 0.6, np.array([0.72, 0.74, 0.76]),
                    np.array([0.6, 0.62, 0.66])), kind


def _actors(traffic: Traffic, statics: list[StaticActor]) -> list[Actor]:
    out = []
    for v in traffic.vehicles:
        if v.is_ego:
            continue
        xy, yaw = traffic.vehicle_pose(v)
        vel = v.v * np.array([np.cos(yaw), np.sin(yaw)])
        cycle = v.category in ("vehicle.bicycle", "vehicle.motorcycle")
        attr = "cycle.with_rider" if cycle else ("vehicle.moving" if v.v > 0.5 else "vehicle.stopped")
        out.append(Actor(v.id, v.category, np.r_[xy, v.size[2] / 2], v.size, yaw, vel, attr,
                         OCC[NUSC_CATEGORY_TO_OCC[v.category]]))
    for p in traffic.pedestrians:
        xy, yaw = traffic.pedestrian_pose(p)
        vel = p.v * np.array([np.cos(yaw), np.sin(yaw)])
        attr = "pedestrian.moving" if p.v > 0.3 else "pedestrian.standing"
        out.append(Actor(p.id, "human.pedestrian.adult", np.r_[xy, p.size[2] / 2], p.size, yaw, vel, attr,
                         OCC["pedestrian"]))
    base = 100_000
    for k, s in enumerate(statics):
        attr = "vehicle.parked" if s.category.startswith("vehicle") else ""
        out.append(Actor(base + k, s.category, s.center, s.size, s.yaw, np.zeros(2), attr,
                         OCC[NUSC_CATEGORY_TO_OCC[s.category]]))
    return out


def _actor_boxes(actors: list[Actor], traffic: Traffic, statics: list[StaticActor]) -> Boxes:
    """Render primitives of annotated actors: one box each, exactly the annotation box."""
    if not actors:
        return Boxes.empty()
    colors = {v.id: v.color for v in traffic.vehicles} | {p.id: p.color for p in traffic.pedestrians}
    colors |= {100_000 + k: s.color for k, s in enumerate(statics)}
    tex = [TEX_NOISE if a.category.startswith(("human", "movable")) else TEX_VEHICLE for a in actors]
    return Boxes(np.array([a.center for a in actors]), np.array([a.size for a in actors]),
                 np.array([a.yaw for a in actors]), np.array([colors[a.id] for a in actors]),
                 np.array([a.occ_class for a in actors], np.int64), np.array([a.id for a in actors], np.int64),
                 np.array(tex, np.int64))


def _can(ego: EgoState, utime: int) -> CanSample:
    yaw = ego.yaw
    lateral = ego.speed * ego.yaw_rate
    return CanSample(utime, ego.ego2global[:3, 3].copy(), np.array(yaw_to_quaternion(yaw)),
                     np.array([ego.speed, 0.0, 0.0]), np.array([ego.accel, lateral, 0.0]),
                     np.array([0.0, 0.0, ego.yaw_rate]), ego.steering, ego.speed * 3.6)


def start_traffic(loc: Location, cfg: WorldConfig, rng: np.random.Generator) -> tuple[Traffic, int]:
    """A scene's traffic after its warm-up, and the ego's id: the ego spawned, vehicles and pedestrians around it,
    ``cfg.warmup_s`` simulated. ``driveworld drive`` restarts scenes from here with the same generator draws."""
    traffic = Traffic(loc.town, rng, DT)
    ego = _spawn_ego(traffic, rng)
    focus = traffic.vehicle_pose(ego)[0]
    traffic.spawn_vehicles(cfg.vehicles, focus)
    traffic.spawn_pedestrians(cfg.pedestrians, focus)
    for _ in range(int(cfg.warmup_s / DT)):
        traffic.step()
    return traffic, ego


def simulate_scene(loc: Location, cfg: WorldConfig, name: str, location: str, split: str, seed: int,
                   start_us: int) -> SceneRecord:
    """Run one scene and render/label its keyframes."""
    rng = np.random.default_rng(seed)
    light, tod = sample_lighting(rng)
    traffic, ego = start_traffic(loc, cfg, rng)
    h, w = cfg.image_size
    calib = build_rig(w, h, rng)
    cams_calib = [c for c in calib if c.modality == "camera"]
    lidar_calib = next(c for c in calib if c.channel == LIDAR)

    total = cfg.keyframes + FUTURE_KEYFRAMES
    steps: list[tuple[EgoState, list[Actor] | None, int]] = []
    can = []
    for k in range(total * KEYFRAME_EVERY):
        utime = start_us + int(round(k * DT * 1e6))
        state = ego_state(traffic, ego)
        if k % KEYFRAME_EVERY == 0:
            keep = k // KEYFRAME_EVERY < cfg.keyframes
            steps.append((state, _actors(traffic, loc.static_actors) if keep else None, utime))
        if k < cfg.keyframes * KEYFRAME_EVERY:
            can.append(_can(state, utime))
        traffic.step()

    frames = []
    for i in range(cfg.keyframes):
        state, actors, utime = steps[i]
        future = np.array([steps[j][0].ego2global[:2, 3] for j in range(i + 1, i + 1 + FUTURE_KEYFRAMES)])
        frames.append(_keyframe(loc, cfg, state, actors, utime, light, cams_calib, lidar_calib, future, traffic))
    return SceneRecord(name=name, description=f"{tod}, {len(loc.town.edges)} roads, seed {seed}",
                       location=location, split=split, calibration=calib, frames=frames, can=can,
                       map_layers=loc.layers, map_raster=loc.ground_rasters[0], map_origin=loc.ground_rasters[1],
                       meta={"seed": seed, "time_of_day": tod})


def _spawn_ego(traffic: Traffic, rng: np.random.Generator):
    lanes = [ln for ln in traffic.town.lanes if ln.edge >= 0 and ln.length > 30]
    for _ in range(200):
        lane = lanes[rng.integers(len(lanes))]
        s = float(rng.uniform(10.0, lane.length - 15.0))
        if traffic.free_spot(lane, s, 14.0):
            return traffic.add_vehicle("vehicle.car", lane.id, s, size=np.array(NUSCENES_VEHICLE.size_lwh),
                                       v0=traffic.town.speed_limit, is_ego=True)
    raise RuntimeError("could not place the ego vehicle: the town is too crowded for its traffic settings")


def _keyframe(loc: Location, cfg: WorldConfig, ego: EgoState, actors: list[Actor], utime: int, light: Lighting,
              cams_calib, lidar_calib, future_xy: np.ndarray, traffic: Traffic) -> FrameRecord:
    e2g = ego.ego2global
    near = [a for a in actors if np.linalg.norm(a.center[:2] - e2g[:2, 3]) < 80.0]
    geom = SceneGeometry(loc.geometry.ground, Boxes.concat([loc.geometry.boxes, _actor_boxes(
        near, traffic, loc.static_actors)]), loc.geometry.ellipsoids)
    cameras = [Camera(c.channel, c.intrinsic, e2g @ c.sensor2ego, c.width, c.height) for c in cams_calib]
    r = render_cameras(geom, cameras, light)
    lidar2global = e2g @ lidar_calib.sensor2ego
    scan = cast_lidar(geom, lidar2global, n_beams=cfg.lidar_beams, n_azimuth=cfg.lidar_azimuth)

    scenery = loc.geometry
    sem, flow = voxelize(OCC3D_GRID, e2g, scenery.ground, scenery.boxes, scenery.ellipsoids, near)
    mask_lidar = ray_mask(OCC3D_GRID, e2g, scan.origins_global, scan.hits_global)
    mask_camera = camera_visibility(OCC3D_GRID, e2g, cameras, r["depth"])
    os_sem, os_flow = voxelize(OPENSCENE_GRID, e2g, scenery.ground, scenery.boxes, scenery.ellipsoids, near)

    annotations = []
    counts = np.bincount(scan.inst[scan.inst >= 0], minlength=1) if len(scan.inst) else np.zeros(1, int)
    for a in near:
        if np.linalg.norm(a.center[:2] - e2g[:2, 3]) > ANNOTATION_RANGE:
            continue
        n_pts = int(counts[a.id]) if a.id < len(counts) else 0
        frac = visible_fraction(a, cameras, r["instance"])
        if n_pts == 0 and frac == 0.0:
            continue  # nuScenes keeps only boxes that some sensor saw
        annotations.append(Annotation(a.id, a.category, a.center.copy(), a.size[[1, 0, 2]].copy(), a.yaw,
                                      a.velocity.copy(), a.attribute, n_pts, visibility_level(frac)))
    return FrameRecord(
        timestamp_us=utime, ego2global=e2g, images={c.name: r["rgb"][k] for k, c in enumerate(cameras)},
        lidar=scan.points, annotations=annotations, occ_semantics=sem, mask_lidar=mask_lidar,
        mask_camera=mask_camera, flow=flow.astype(np.float16), action=np.array([ego.speed, ego.steering]),
        command=driving_command(e2g, future_xy),
        depth={c.name: r["depth"][k] for k, c in enumerate(cameras)},
        semantic={c.name: r["semantic"][k] for k, c in enumerate(cameras)},
        openscene={"semantics": os_sem, "flow": os_flow.astype(np.float16)},
    )


def val_scenes(cfg: WorldConfig, n_scenes: int) -> set[int]:
    """Indices of the val scenes among ``n_scenes`` (``round(n_scenes * val_fraction)`` of them, none for one
    scene). ``held_out``: the last ones. ``shared``: the last scene of as many towns, spread evenly over the
    towns that have at least two scenes, so that every val town also has train scenes."""
    n_val = int(round(n_scenes * cfg.val_fraction)) if n_scenes > 1 else 0
    if cfg.val_locations == "held_out":
        return set(range(n_scenes - n_val, n_scenes))
    spl = cfg.scenes_per_location
    lasts = [min((loc + 1) * spl, n_scenes) - 1 for loc in range(-(-n_scenes // spl))
             if min((loc + 1) * spl, n_scenes) - loc * spl >= 2]
    if n_val > len(lasts):
        raise ValueError(f"val_locations='shared' needs {n_val} towns with two or more scenes for {n_val} val "
                         f"scenes, but {n_scenes} scenes at scenes_per_location={spl} give {len(lasts)}; "
                         "give more scenes or a smaller val_fraction")
    if n_val == 0:
        return set()
    return {lasts[int(k)] for k in np.round(np.linspace(len(lasts) - 1, 0, n_val)).astype(int)}


def scene_seed(seed: int, i: int) -> int:
    """The seed that scene i of world ``seed`` is simulated from (recorded in its ``meta``)."""
    return int(np.random.default_rng([seed, 1000 + i]).integers(2**31))


class LocationCache:
    """The last location built: consecutive scenes share a town, so one slot avoids most rebuilds while memory
    holds a single town. A location is a function of (cfg, seed, loc_id) only, so a rebuild is identical."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._loc: Location | None = None

    def get(self, cfg: WorldConfig, seed: int, loc_id: int) -> Location:
        if self._key != (cfg, seed, loc_id):
            self._key, self._loc = None, None  # drop the old town before building the next
            self._loc = build_location(f"town-{loc_id:02d}", cfg, np.random.default_rng([seed, loc_id]))
            self._key = (cfg, seed, loc_id)
        assert self._loc is not None
        return self._loc


_PROCESS_LOCATIONS = LocationCache()  # in a pool worker: the town of the scene it simulated last


def simulate_world_scene(cfg: WorldConfig, n_scenes: int, seed: int, i: int,
                         locations: LocationCache | None = None) -> SceneRecord:
    """Scene i of the ``n_scenes``-scene world ``seed``, alone: its town, seed, split and start time depend only
    on (cfg, n_scenes, seed, i), so any process can simulate any scene. ``locations`` defaults to this process's
    cache (what a pool worker uses)."""
    if not 0 <= i < n_scenes:
        raise IndexError(f"scene {i} of a {n_scenes}-scene world")
    loc_id = i // cfg.scenes_per_location
    loc = (_PROCESS_LOCATIONS if locations is None else locations).get(cfg, seed, loc_id)
    split = "val" if i in val_scenes(cfg, n_scenes) else "train"
    return simulate_scene(loc, cfg, f"scene-{i + 1:04d}", f"town-{loc_id:02d}", split, seed=scene_seed(seed, i),
                          start_us=EPOCH_US + i * 100_000_000)


def _init_worker() -> None:
    # The sim's labelling runs torch ops (raycast already pins itself to one thread): with N workers on N cores,
    # intra-op threads in every worker would oversubscribe the cores. Ctrl-C is the parent's to handle: it
    # terminates the pool, so a worker must not die of it mid-task first.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import torch

    torch.set_num_threads(1)


def generate_world(cfg: WorldConfig, n_scenes: int, seed: int, workers: int = 1) -> Iterator[SceneRecord]:
    """Yield ``n_scenes`` scenes in index order (one at a time, to bound memory). Locations are shared by
    consecutive scenes; which scenes are val follows ``cfg.val_locations`` (see ``val_scenes``).

    ``workers > 1`` simulates scenes in that many spawned processes; the scenes are the same as the serial run's
    (each is a function of its index, see ``simulate_world_scene``), and they still arrive in order."""
    val_scenes(cfg, n_scenes)  # an impossible split fails here, before any process starts
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    workers = min(workers, n_scenes)
    if workers == 1:
        locations = LocationCache()
        for i in range(n_scenes):
            yield simulate_world_scene(cfg, n_scenes, seed, i, locations)
        return
    # An ordered map with bounded look-ahead. Pool.imap would queue every task at once and keep finished scenes
    # until the consumer takes them, so an exporter slower than the workers would let scenes pile up in memory.
    # Here at most 2 * workers scenes are submitted and not yet yielded: each worker has its next scene queued
    # while the consumer exports, and memory holds at most 2 * workers scenes (simulating, or finished and waiting
    # for an earlier one) besides the one being exported. Workers take scenes in index order, so each builds a
    # town at most once. Spawn, not fork: the parent may have started torch's OpenMP threads, which fork breaks.
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_init_worker)
    try:
        pending: deque = deque()
        submitted = 0
        for _ in range(n_scenes):
            while submitted < n_scenes and len(pending) < 2 * workers:
                pending.append(pool.apply_async(simulate_world_scene, (cfg, n_scenes, seed, submitted)))
                submitted += 1
            yield pending.popleft().get()  # no local name: the consumer's `del` releases the scene
        pool.close()
    finally:
        pool.terminate()  # on an error or a consumer that stopped early (generator closed), stop the workers
        pool.join()


WORLD_FILE = "driveworld_world.json"  # in an exported root: how its scenes were generated


def write_world_file(root: Path | str, cfg: WorldConfig, scenes: int, seed: int) -> Path:
    """Record the generation arguments of an exported root (``driveworld sim`` writes it beside the export), so
    that its scenes can be rebuilt exactly (``driveworld drive`` starts from them)."""
    from driveworld.train.checkpoint import atomic_write_json

    path = Path(root) / WORLD_FILE
    atomic_write_json(path, {"config": dataclasses.asdict(cfg), "scenes": scenes, "seed": seed})
    return path
