"""Driving policies behind one interface: ``reset(scene)`` then ``plan(observation)`` every keyframe (2 Hz).

A plan is either (K, 2) waypoints in the current ego frame (rear axle, x forward, y left), 0.5 s apart from
0.5 s on -- the planning head's output (paper Tab. 8, UniAD's format) -- or a (2,) action: target speed (m/s)
and steering-wheel angle (rad, positive left). ``rollout.track`` drives the ego along it.

* ``expert``: the world's own driver (lane keeping on its route, IDM car-following, lights, junction
  right of way; ``sim.traffic``), privileged: it reads the closed-loop traffic. The upper bound.
* ``constant_velocity``: current speed straight ahead (NAVSIM's constant-velocity baseline).
* ``ego_mlp``: AD-MLP (Zhai et al. arXiv 2305.10430; "Is Ego Status All You Need?", Li et al. CVPR 2024):
  an MLP from ego speed / acceleration / yaw rate / steering over the last 2 s and the driving command to the
  6 future waypoints, trained in seconds on the world's train scenes (their expert logs).
* a fine-tuned run directory: encoder + planning head on the last T rendered frames (``FineTunedPolicy``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from driveworld.core import driving_command
from driveworld.drive.world import ego2global
from driveworld.sim.traffic import _idm
from driveworld.sim.world import DT, KEYFRAME_EVERY

PLAN_STEPS, PLAN_DT = 6, 0.5
HISTORY_KEYFRAMES = 4  # 2 s of ego status, as AD-MLP's history


@dataclass
class Observation:
    """What a policy sees at one keyframe.

    t (s since the start); pose (3,) global rear-axle x, y, yaw; status (HISTORY_KEYFRAMES, 4) speed (m/s),
    acceleration (m/s^2), yaw rate (rad/s) and steering-wheel angle (rad) at this and the previous keyframes
    (oldest first); command (0 right, 1 left, 2 straight, from the route 3 s ahead); images (6, H, W, 3)
    uint8 in nuScenes camera order, or None for a policy that needs no cameras; world: the closed-loop
    ``rollout.Drive`` (privileged: only the expert reads it).
    """

    t: float
    pose: np.ndarray
    status: np.ndarray
    command: int
    images: np.ndarray | None = None
    world: Any = None


class Policy(Protocol):
    name: str
    needs_images: bool

    def reset(self, scene) -> None: ...

    def plan(self, obs: Observation) -> np.ndarray: ...


def to_ego(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Global (..., 2) points -> the ego frame of rear-axle ``pose``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.asarray(xy) - pose[:2]
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], -1)


class ExpertPolicy:
    """The world's driver from the ego's lane position: IDM speed against the gap ahead on its route (a
    leading vehicle moving at constant speed, or a stop), rolled out 3 s along the lane centreline."""

    name, needs_images = "expert", False

    def reset(self, scene) -> None:
        pass

    def plan(self, obs: Observation) -> np.ndarray:
        drive = obs.world
        traffic, veh = drive.traffic, drive.ego_vehicle
        claims = dict(traffic.claims)
        gap, v_lead = traffic._gap_ahead(veh)
        if not drive.reactive:
            traffic.claims = claims  # the logged traffic is replayed: the ego's claims must not change it
        v, dist, out = float(veh.v), 0.0, []
        for k in range(PLAN_STEPS * KEYFRAME_EVERY):
            acc = _idm(v, veh.v0, max(gap, 0.05), v_lead)
            v_next = max(v + acc * DT, 0.0)
            step = 0.5 * (v + v_next) * DT
            dist, gap, v = dist + step, gap - step + v_lead * DT, v_next
            if (k + 1) % KEYFRAME_EVERY == 0:
                out.append(dist)
        return to_ego(obs.pose, drive.along_route(np.array(out), center=True))


class ConstantVelocityPolicy:
    """Keeps the current speed and heading."""

    name, needs_images = "constant_velocity", False

    def reset(self, scene) -> None:
        pass

    def plan(self, obs: Observation) -> np.ndarray:
        t = PLAN_DT * np.arange(1, PLAN_STEPS + 1)
        return np.stack([obs.status[-1, 0] * t, np.zeros(PLAN_STEPS)], -1)


def _features(status: np.ndarray, command: int) -> np.ndarray:
    """(HISTORY_KEYFRAMES, 4) status + command -> (HISTORY_KEYFRAMES * 4 + 3,) float32."""
    return np.r_[status.ravel(), np.eye(3)[command]].astype(np.float32)


class EgoMLPPolicy:
    """AD-MLP: ego status history + command -> waypoints. ``fit`` trains it on expert logs."""

    name, needs_images = "ego_mlp", False

    def __init__(self, hidden: int = 64) -> None:
        n_in = HISTORY_KEYFRAMES * 4 + 3
        self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, PLAN_STEPS * 2))
        self.mean, self.std = np.zeros(n_in, np.float32), np.ones(n_in, np.float32)

    def reset(self, scene) -> None:
        pass

    @staticmethod
    def samples(logs: list) -> tuple[np.ndarray, np.ndarray]:
        """Training pairs from logs (``world.Log``): every 10 Hz step with 2 s of past and 3 s of future."""
        xs, ys = [], []
        past, future = (HISTORY_KEYFRAMES - 1) * KEYFRAME_EVERY, PLAN_STEPS * KEYFRAME_EVERY
        for log in logs:
            e = log.ego
            for k in range(past, len(e) - future):
                hist = e[k - past:k + 1:KEYFRAME_EVERY, 3:7]
                fut = e[k + KEYFRAME_EVERY:k + future + 1:KEYFRAME_EVERY, :2]
                cmd = driving_command(ego2global(e[k, :3]), fut)
                xs.append(_features(hist, cmd))
                ys.append(to_ego(e[k, :3], fut).ravel())
        return np.asarray(xs, np.float32).reshape(-1, HISTORY_KEYFRAMES * 4 + 3), np.asarray(ys, np.float32)

    def fit(self, logs: list, steps: int = 400, seed: int = 0) -> float:
        """Full-batch Adam on L1 to the expert waypoints; returns the final train L1 (m per coordinate)."""
        x, y = self.samples(logs)
        if len(x) == 0:
            raise ValueError("the train scenes are too short for ego_mlp (need 5 s of driving)")
        self.mean, self.std = x.mean(0), x.std(0) + 1e-3
        torch.manual_seed(seed)
        for m in self.net:
            if isinstance(m, nn.Linear):
                m.reset_parameters()
        opt = torch.optim.Adam(self.net.parameters(), lr=3e-3)
        xt, yt = torch.from_numpy((x - self.mean) / self.std), torch.from_numpy(y)
        loss = torch.zeros(())
        for _ in range(steps):
            loss = (self.net(xt) - yt).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        return float(loss.detach())

    def plan(self, obs: Observation) -> np.ndarray:
        x = (_features(obs.status, obs.command) - self.mean) / self.std
        with torch.no_grad():
            return self.net(torch.from_numpy(x[None])).numpy().reshape(PLAN_STEPS, 2).astype(np.float64)


class FineTunedPolicy:
    """A ``driveworld finetune`` run with a planning head: the encoder sees the last T rendered frames (a rolling
    buffer: the first frame repeated until T have been seen), with their rear-axle poses (``keys.EGO2GLOBAL``)
    for a temporal model's ego-motion alignment, the head gets the route command and, if it was trained with it,
    the ego status (speed, steering, acceleration). Each frame is encoded once, when it is rendered: the buffer keeps
    its BEV (``keys.BEV``), which is what re-encoding it would give, since the encoder sees one frame at a time in
    eval mode; an encoder with temporal self-attention, whose BEV depends on the frames before, re-encodes the
    window."""

    needs_images = True

    def __init__(self, run: str | Path) -> None:
        from driveworld.config import apply_overrides
        from driveworld.finetune import load_config_text
        from driveworld.models.downstream import build_downstream
        from driveworld.train.checkpoint import load_checkpoint

        loaded = load_checkpoint(run)
        cfg = apply_overrides(load_config_text(loaded.meta.get("config"), Path(run)), ["downstream.init=scratch"])
        if "planning" not in cfg.downstream.tasks:
            raise ValueError(f"{run}: this run has no planning head (tasks {list(cfg.downstream.tasks)}); "
                             "fine-tune with --tasks including planning")
        self.model = build_downstream(cfg.model, cfg.downstream)
        missing, unexpected = self.model.load_state_dict(loaded.weights, strict=False)
        if missing or unexpected:
            raise ValueError(f"{loaded.path}: not a downstream model of its configuration ({len(missing)} missing, "
                             f"{len(unexpected)} unexpected keys)")
        self.model.eval()
        self.name = f"run:{Path(run).name}"
        self.T, self.size, self.n_cam = cfg.model.observe_steps, tuple(cfg.model.image_size), cfg.model.num_cameras
        self.channels = tuple(cfg.data.cameras)  # the run's cameras (data.cameras), empty for all of the world's
        self.buffer: list[tuple] = []
        self.scene, self.columns = None, []

    def reset(self, scene) -> None:
        """Picks the run's cameras out of the world's six by channel, as the dataset does (``data.cameras``)."""
        world = [c.channel for c in scene.cameras]
        wanted = list(self.channels) or world
        missing = [c for c in wanted if c not in world]
        if missing or len(wanted) != self.n_cam:
            raise ValueError(f"{self.name}: the run sees {self.n_cam} cameras ({', '.join(wanted)}), the world has "
                             f"{', '.join(world)}")
        self.buffer, self.scene, self.columns = [], scene, [world.index(c) for c in wanted]

    def _frame(self, obs: Observation) -> tuple:
        from PIL import Image

        from driveworld.data.transforms import apply, normalise

        imgs, ks, es = [], [], []
        for c in self.columns:
            calib = self.scene.cameras[c]
            px, k, e = apply(Image.fromarray(obs.images[c]), calib.intrinsic, calib.sensor2ego, self.size)
            imgs.append(normalise(px))
            ks.append(k)
            es.append(e)
        st = obs.status[-1]
        frame = (np.asarray(imgs, np.float32), np.asarray(ks), np.asarray(es), [st[0], st[3]], int(obs.t * 1e6),
                 ego2global(obs.pose))
        return (*frame, None if self.model.chained else self._bev(frame))

    def _bev(self, frame: tuple) -> torch.Tensor:
        """(C, Y, X) BEV of one frame from the run's encoder (eval mode, no gradients)."""
        from driveworld import keys
        from driveworld.models.temporal import encode_single

        batch = {k: torch.from_numpy(np.asarray(v, np.float32))[None, None]
                 for k, v in zip((keys.IMAGES, keys.INTRINSICS, keys.CAM2EGO), frame[:3], strict=True)}
        with torch.no_grad():
            return encode_single(self.model.encoder, batch, [0])[0, 0]

    def plan(self, obs: Observation) -> np.ndarray:
        from driveworld import keys

        self.buffer = (self.buffer + [self._frame(obs)])[-self.T:]
        frames = [self.buffer[0]] * (self.T - len(self.buffer)) + self.buffer
        stamps = [f[4] for f in frames]
        if len(self.buffer) < self.T:  # padded frames: 0.5 s apart, so the status's acceleration is 0
            stamps = [stamps[-1] - int(PLAN_DT * 1e6) * (self.T - 1 - i) for i in range(self.T)]
        batch = {keys.IMAGES: torch.from_numpy(np.stack([f[0] for f in frames]))[None],
                 keys.INTRINSICS: torch.from_numpy(np.stack([f[1] for f in frames]).astype(np.float32))[None],
                 keys.CAM2EGO: torch.from_numpy(np.stack([f[2] for f in frames]).astype(np.float32))[None],
                 keys.ACTIONS: torch.tensor([[f[3] for f in frames]], dtype=torch.float32),
                 keys.TIMESTAMPS: torch.tensor([stamps], dtype=torch.int64),
                 keys.EGO2GLOBAL: torch.from_numpy(np.stack([f[5] for f in frames]).astype(np.float64))[None],
                 keys.COMMAND: torch.full((1, self.T), obs.command, dtype=torch.int64)}
        if frames[0][6] is not None:  # the frames' own BEVs in place of their images (the model reads keys.BEV)
            batch[keys.BEV] = torch.stack([f[6] for f in frames])[None]
            batch[keys.IMAGES] = torch.empty(1, self.T, 0)
        with torch.no_grad():
            return self.model.predict(batch)["plan"][0].numpy().astype(np.float64)


class PlanFilePolicy:
    """Replays plans from a JSON file {scene: [[x, y] * K] per keyframe} (ego-frame waypoints, 0.5 s apart);
    past the file's last keyframe the last plan's tail is held: a stop."""

    name, needs_images = "plan_file", False

    def __init__(self, path: str | Path) -> None:
        import json

        self.plans = {k: np.asarray(v, np.float64) for k, v in json.loads(Path(path).read_text()).items()}
        self.scene, self.k = None, 0

    def reset(self, scene) -> None:
        if scene.name not in self.plans:
            raise ValueError(f"plan file has no scene {scene.name} (it has {sorted(self.plans)})")
        self.scene, self.k = scene, 0

    def plan(self, obs: Observation) -> np.ndarray:
        plans = self.plans[self.scene.name]
        out = plans[min(self.k, len(plans) - 1)] if self.k < len(plans) else np.zeros((PLAN_STEPS, 2))
        self.k += 1
        return out


def route_command(drive, pose: np.ndarray, speed: float) -> int:
    """The driving command from the route point 3 s ahead at the current speed (at least 8 m ahead)."""
    ahead = drive.along_route(np.array([max(3.0 * speed, 8.0)]), center=False)
    return driving_command(ego2global(pose), ahead)
