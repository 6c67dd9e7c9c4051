"""Run configuration: typed dataclasses, presets, YAML round-trip and dotted overrides.

A ``RunConfig`` is the whole recipe of a pre-training run: the world model (``models.build.WorldModelConfig``),
the data window and loader, the optimisation, and the objective. The model declares the temporal window it
needs (T observed, L future frames, image and occupancy sizes); ``DataConfig`` mirrors it so the resolved
``config.yaml`` of a run says what the dataset built, and a disagreement is an error rather than a silent
resize. The other way round, the index decides the model's grid and camera count (``data.grid``, ``data.cameras``;
``driveworld.train.compat`` fills ``model.grid``'s extent and ``model.num_cameras`` in at the start of a run).

    cfg = run_preset("debug")
    cfg = apply_overrides(cfg, ["train.lr=1e-4", "model.latent=rssm", "model.ssp.enabled=false", ...])
    text = to_yaml(cfg); assert from_yaml(text) == cfg; config_hash(cfg)  # sha256 of that text

Every key and value is checked against the dataclass annotations; an unknown key or a wrong type raises
``ConfigError`` naming the full key path, with a did-you-mean suggestion.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from driveworld.data.cache import DEFAULT_MB as LABEL_CACHE_MB
from driveworld.models.build import WorldModelConfig, preset
from driveworld.models.downstream import DownstreamConfig
from driveworld.models.view_transform import BEV_GRIDS, BEVGrid, describe_grid, grid_name, same_extent


class ConfigError(ValueError):
    """An invalid configuration: the message names the key path and what was expected."""


@dataclass
class DataConfig:
    """Where the clips come from and how they are loaded.

    ``observe_steps`` (T), ``imagine_steps`` (L), ``image_size`` (H, W) and ``occ_size`` (X, Y, Z) follow the
    model: leave them unset (null) and they are filled in from ``model``; a different value is an error.

    ``grid``: the label grid the model's BEV grid and occupancy cover. "auto" (every preset's): the index's
    (index.json ``occ_grid``), filled into ``model.grid``'s extent at the start of a run, its cells (nx, ny) and
    ``model.occ_size`` staying the preset's. "occ3d" / "openscene" pin one (``models.view_transform.BEV_GRIDS``):
    ``model.grid``'s extent is that grid's, and an index of the other grid is an error. Setting ``model.grid``'s
    ranges with an override pins the grid they are. ``cameras``: the channels to load (of index.json
    ``cameras``), empty for all of the index's; ``model.num_cameras`` follows (from the index when empty).
    """

    root: str = ""  # a nuScenes-format root, or an index written by `driveworld prepare`
    # more roots / indices whose "train" clips join the training set (validation stays ``root``'s); same
    # window, occupancy grid and cameras as ``root`` (``data.dataset.ClipConcat``)
    extra_train: tuple[str, ...] = ()
    grid: Literal["auto", "occ3d", "openscene"] = "auto"
    cameras: tuple[str, ...] = ()
    observe_steps: int | None = None
    imagine_steps: int | None = None
    image_size: tuple[int, int] | None = None
    occ_size: tuple[int, int, int] | None = None
    batch_size: int = 1  # clips per process and micro-batch
    num_workers: int = 2
    stride: int = 1  # keyframes between the first frames of consecutive clips
    augment: bool = True
    # MB of resampled occupancy labels each loading process keeps (data.cache.LabelCache): at stride 1 a keyframe
    # is in T + L clips, so this saves up to T + L - 1 of every T + L label reads; 0 turns it off. 512 MB holds a
    # small world's train split at the cpu preset's 100 x 100 x 8 grid (~0.9 MB a keyframe, flow included).
    label_cache_mb: float = LABEL_CACHE_MB

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.num_workers < 0 or self.stride < 1:
            raise ConfigError("data.batch_size and data.stride must be >= 1 and data.num_workers >= 0")
        if not (math.isfinite(self.label_cache_mb) and self.label_cache_mb >= 0):
            raise ConfigError(f"data.label_cache_mb must be a finite number >= 0 (0 turns the cache off), got "
                              f"{self.label_cache_mb}")
        if not all(self.cameras) or len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"data.cameras must name distinct camera channels (or be empty for all of the "
                              f"index's), got {list(self.cameras)}")


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping.

    Defaults follow BEVFormer / UniAD, on which the paper builds (Sec. 4.1: lr 2e-4): AdamW with weight decay
    0.01 on weight matrices and kernels (not on norms and biases), a linear warm-up from ``warmup_start`` x lr,
    cosine decay to ``min_lr_ratio`` x lr, gradient-norm clipping at 35 (``grad_clip=dict(max_norm=35)`` in
    those configs; the summed Eq. 3 loss has large early gradients). ``grad_clip = 0`` disables clipping.

    amp: "bf16" autocast, "fp32", or "auto": bf16 where the device runs it natively (CUDA with bf16 support; a
        CPU with AVX512-BF16 or AMX), else fp32. bf16 needs no loss scaling, so there is no GradScaler.
    grad_accum: micro-batches per optimiser step; the global batch is data.batch_size x grad_accum x world size.
    ckpt_every / eval_every: 0 means only at the end of the run. log_every: also the progress-bar refresh.
    max_bad_steps: consecutive steps with a non-finite loss or gradient (each one skipped) before aborting.
    activation_checkpointing: recompute the backbone's residual blocks in the backward pass (memory for time).
    backbone_lr_mult: the image backbone's lr is lr x this (BEVFormer / UniAD: 0.1 for the pre-trained ResNet).
    epochs: > 0: the run's length in passes over the training clips; at the start of a run ``train.steps``
        becomes ceil(epochs x clips / global batch) (``driveworld.train.schedule``). 0: ``steps`` says it.
        Setting ``train.steps`` by an override (``--steps``) sets epochs to 0.
    """

    steps: int = 1000
    epochs: int = 0
    lr: float = 2e-4
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 500
    warmup_start: float = 1.0 / 3.0
    min_lr_ratio: float = 1e-3
    grad_clip: float = 35.0
    grad_accum: int = 1
    amp: Literal["auto", "bf16", "fp32"] = "auto"
    device: Literal["auto", "cpu", "cuda"] = "auto"
    log_every: int = 10
    ckpt_every: int = 500
    keep_last: int = 3
    eval_every: int = 0
    eval_clips: int = 0  # validation clips per evaluation; 0 = all
    seed: int = 0
    compile: bool = False
    activation_checkpointing: bool = False
    max_bad_steps: int = 5
    backbone_lr_mult: float = 1.0

    def __post_init__(self) -> None:
        checks = {
            "steps": self.steps >= 1, "epochs": self.epochs >= 0, "lr": 0 < self.lr < math.inf,
            "weight_decay": 0 <= self.weight_decay < math.inf,
            "betas": len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),  # AdamW's (beta1, beta2)
            "seed": 0 <= self.seed < SEED_LIMIT,
            "warmup_steps": self.warmup_steps >= 0, "warmup_start": 0 < self.warmup_start <= 1,
            "min_lr_ratio": 0 <= self.min_lr_ratio <= 1, "grad_clip": 0 <= self.grad_clip < math.inf,
            "grad_accum": self.grad_accum >= 1, "log_every": self.log_every >= 1,
            "ckpt_every": self.ckpt_every >= 0, "keep_last": self.keep_last >= 1, "eval_every": self.eval_every >= 0,
            "eval_clips": self.eval_clips >= 0, "max_bad_steps": self.max_bad_steps >= 1,
            "backbone_lr_mult": 0 < self.backbone_lr_mult < math.inf}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ConfigError(f"out of range: {', '.join(f'train.{k}={getattr(self, k)!r}' for k in bad)}")


SEED_LIMIT = 2**64  # seeds feed numpy's SeedSequence and torch.manual_seed: 0 .. 2**64 - 1

# data field -> the model field it mirrors
_WINDOW = {"observe_steps": "observe_steps", "imagine_steps": "imagine_steps", "image_size": "image_size",
           "occ_size": "occ_size"}
_RANGES = ("x_range", "y_range", "z_range")  # model.grid's extent (its cells are nx, ny)


@dataclass
class RunConfig:
    """objective: "driveworld" (the world model, Eq. 3) or "occ_single_frame" (the OccNet-style baseline)."""

    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    objective: Literal["driveworld", "occ_single_frame"] = "driveworld"
    downstream: DownstreamConfig = field(default_factory=DownstreamConfig)  # used by `driveworld finetune`

    def __post_init__(self) -> None:
        if not 0 <= self.model.seed < SEED_LIMIT:
            raise ConfigError(f"out of range: model.seed={self.model.seed!r} (expected 0 .. 2**64 - 1)")
        for data_key, model_key in _WINDOW.items():
            want, have = getattr(self.model, model_key), getattr(self.data, data_key)
            if have is None:
                setattr(self.data, data_key, want)
            elif have != want:
                raise ConfigError(f"data.{data_key}={have!r} but model.{model_key}={want!r}: the dataset builds "
                                  f"the window the model declares; set model.{model_key} (data follows it)")
        named = BEV_GRIDS.get(self.data.grid)
        if named is not None and not same_extent(self.model.grid, named):
            m = self.model
            raise ConfigError(f"model.grid covers {describe_grid(m.grid, m.occ_size)} but data.grid="
                              f"{self.data.grid!r} is {describe_grid(m.grid.with_extent(*named.extent), m.occ_size)}: "
                              f"set one of them (--set data.grid={self.data.grid} alone also sets model.grid's "
                              "extent), or data.grid=auto for the index's")
        cams = self.data.cameras
        if cams and self.model.num_cameras != len(cams):
            raise ConfigError(f"model.num_cameras={self.model.num_cameras} but data.cameras names {len(cams)} "
                              f"({', '.join(cams)}): set data.cameras (model.num_cameras follows it)")


def _debug() -> RunConfig:
    """Tests: seconds on one core. fp32 so that resumed and distributed runs compare bit for bit."""
    return RunConfig(model=preset("debug"), data=DataConfig(num_workers=0, augment=False),
                     train=TrainConfig(steps=40, lr=1e-3, warmup_steps=5, amp="fp32", log_every=1, ckpt_every=20,
                                       eval_clips=4))


def _cpu() -> RunConfig:
    """The README demo on 2 cores: 1.3-1.6 s a step with bf16 or fp32 (2 Xeon cores with AMX; docs/benchmarks.md,
    with the BEV encoder); 1000 training steps with data loading and evaluation took about 30 minutes."""
    return RunConfig(model=preset("cpu"), data=DataConfig(num_workers=1),
                     train=TrainConfig(steps=1000, lr=5e-4, warmup_steps=50, log_every=10, ckpt_every=250,
                                       eval_every=500, eval_clips=32))


# nuScenes train: 700 scenes, 28,130 keyframes -> 28,130 - 700 x 7 = 23,230 clips of T + L = 8 keyframes at
# stride 1; 8 GPUs x 1 clip per step (BEVFormer's per-GPU batch) -> 24 epochs (Sec. 4.1) = 69,690 steps. The
# paper preset says 24 epochs (train.epochs), which a run turns into steps from its own index and world size;
# PAPER_STEPS is that count on nuScenes with 8 GPUs, what ``config show`` prints before a run resolves it.
PAPER_EPOCHS = 24
PAPER_STEPS = -(-PAPER_EPOCHS * (28130 - 700 * 7) // 8)


def _paper() -> RunConfig:
    """Paper Sec. 4.1 on 8 GPUs (torchrun --nproc_per_node 8): lr 2e-4, 24 epochs, bf16."""
    return RunConfig(model=preset("paper"), data=DataConfig(num_workers=6),
                     train=TrainConfig(steps=PAPER_STEPS, epochs=PAPER_EPOCHS, warmup_steps=500, log_every=50,
                                       ckpt_every=2000, eval_every=0, activation_checkpointing=True,
                                       backbone_lr_mult=0.1))


PRESETS = {"debug": _debug, "cpu": _cpu, "paper": _paper}


def run_preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}{_suggest(name, PRESETS)}; choose from {sorted(PRESETS)}")
    return PRESETS[name]()


# --- typed (de)serialisation -------------------------------------------------------------------------------


def _suggest(name: str, choices: typing.Iterable[str], parent: str = "") -> str:
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f"; did you mean {parent + close[0]!r}?" if close else ""


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is None and hasattr(tp, "__name__"):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """``value`` (from YAML) checked against annotation ``tp``; returns it in the field's own type."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arm, path)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in args:
            hint = _suggest(value, args) if isinstance(value, str) else ""
            raise ConfigError(f"{path}: expected one of {', '.join(map(repr, args))}, got {value!r}{hint}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list for {_type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values for {_type_name(tp)}, got {len(value)}")
        return tuple(_coerce(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping of {tp.__name__} fields, got {value!r}")
        return _from_dict(tp, value, path)
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif tp is str:
        if isinstance(value, str):
            return value
    else:
        raise ConfigError(f"{path}: unsupported annotation {_type_name(tp)}")
    raise ConfigError(f"{path}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")


def _from_dict(cls: type, data: dict, path: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    try:  # a component's own checks: keys an earlier version wrote (``drop_retired``), then its __post_init__
        data = cls.drop_retired(data) if hasattr(cls, "drop_retired") else data
        kwargs = {}
        for key, value in data.items():
            where = f"{path}.{key}" if path else str(key)
            if key not in names:
                raise ConfigError(f"unknown key {where!r}{_suggest(str(key), names, f'{path}.' if path else '')}")
            kwargs[key] = _coerce(value, hints[key], where)
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{path or 'config'}: {err}") from None


def _plain(value: Any) -> Any:
    """Dataclasses -> dicts and tuples -> lists, so ``yaml.safe_dump`` writes plain YAML."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def to_dict(cfg: RunConfig) -> dict:
    return _plain(cfg)


def from_dict(data: dict) -> RunConfig:
    return _from_dict(RunConfig, data)


class _Dumper(yaml.SafeDumper):
    """Block mappings, one-line lists: ``image_size: [32, 88]``."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


def to_yaml(cfg: RunConfig) -> str:
    return yaml.dump(to_dict(cfg), Dumper=_Dumper, sort_keys=False, default_flow_style=False)


def from_yaml(text: str) -> RunConfig:
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1} column {mark.column + 1}: " if mark is not None else ""
        raise ConfigError(f"not valid YAML: {where}{getattr(err, 'problem', None) or err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"a run config is a YAML mapping, got {type(data).__name__}")
    return from_dict(data)


def load_config(path: str | Path) -> RunConfig:
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read the config file ({type(err).__name__}: {err})") from None
    try:
        return from_yaml(text)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def config_hash(cfg: RunConfig) -> str:
    """sha256 of the resolved YAML: two runs share a hash iff they share every setting."""
    return hashlib.sha256(to_yaml(cfg).encode()).hexdigest()


def diff_keys(a: RunConfig, b: RunConfig) -> list[str]:
    """Dotted keys whose values differ between two configs."""

    def flat(d: dict, prefix: str = "") -> dict:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    fa, fb = flat(to_dict(a)), flat(to_dict(b))
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k))


def _admits_str(tp: Any) -> bool:
    return tp is str or str in typing.get_args(tp)


def apply_overrides(cfg: RunConfig, overrides: typing.Sequence[str]) -> RunConfig:
    """A new config with ``key.path=value`` overrides applied; values are parsed as YAML (``true``, ``1e-4``,
    ``[1, 2]``, ``null``) and type-checked. The data window keys follow a changed model window; a set
    ``train.steps`` turns ``train.epochs`` off (unless it is set too); ``model.grid``'s
    extent follows a changed ``data.grid``, ``data.grid`` pins the grid that changed ranges of ``model.grid`` are,
    and ``model.num_cameras`` follows a changed ``data.cameras``."""
    data = to_dict(cfg)
    touched: dict[str, Any] = {}  # key -> its new value
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like key.path=value, e.g. train.lr=1e-4")
        parts = key.split(".")
        node, tp = data, RunConfig
        for i, part in enumerate(parts):
            where = ".".join(parts[: i + 1])
            if not isinstance(node, dict) or not dataclasses.is_dataclass(tp):
                raise ConfigError(f"{'.'.join(parts[:i])!r} is a value, not a section: cannot set {key!r}")
            if part not in node:
                parent = ".".join(parts[:i]) + "." if i else ""
                raise ConfigError(f"unknown key {where!r}{_suggest(part, node, parent)}")
            tp = typing.get_type_hints(tp)[part]
            if i < len(parts) - 1:
                node = node[part]
        value = yaml.safe_load(raw) if raw.strip() else ""
        try:
            _coerce(value, tp, key)
        except ConfigError:
            if not _admits_str(tp):
                raise
            value = raw  # a path or a name that YAML reads as a number or a date
        node[parts[-1]] = _plain(value)
        touched[key] = value
    for data_key, model_key in _WINDOW.items():
        if f"model.{model_key}" in touched and f"data.{data_key}" not in touched:
            data["data"][data_key] = None
    if "train.steps" in touched and "train.epochs" not in touched:  # a step count given last wins over epochs
        data["train"]["epochs"] = 0
    _follow_grid_and_cameras(data, touched)
    return from_dict(data)


def _follow_grid_and_cameras(data: dict, touched: dict[str, Any]) -> None:
    """``apply_overrides``' grid and camera rules, on the plain dict of the config."""
    whole = touched.get("model.grid")  # a whole mapping sets the ranges only where it names them
    ranges_set = any(f"model.grid.{r}" in touched or (isinstance(whole, dict) and r in whole) for r in _RANGES)
    model = data["model"]
    if "data.grid" in touched and not ranges_set and data["data"]["grid"] in BEV_GRIDS:
        named = BEV_GRIDS[data["data"]["grid"]]
        model["grid"].update({r: list(getattr(named, r)) for r in _RANGES})
    elif ranges_set and "data.grid" not in touched:
        grid = _coerce(model["grid"], BEVGrid, "model.grid")
        name = grid_name(grid)
        if name is None:
            known = "; ".join(f"{n} {describe_grid(grid.with_extent(*g.extent), model['occ_size'])}"
                              for n, g in BEV_GRIDS.items())
            raise ConfigError(f"model.grid covers {describe_grid(grid, model['occ_size'])}, which is no label grid "
                              f"(data.grid): occupancy labels come on {known}; leave model.grid's ranges alone "
                              "(data.grid=auto takes the index's) or set them to one of these")
        data["data"]["grid"] = name
    if data["data"]["cameras"] and "data.cameras" in touched and "model.num_cameras" not in touched:
        model["num_cameras"] = len(data["data"]["cameras"])
