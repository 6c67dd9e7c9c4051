"""Run an experiment of ``plan.EXPERIMENTS``: worlds -> pre-training runs -> fine-tuning runs -> report.

Layout under ``--out`` (runs are named by what determines them, so main, ablation and scale share the worlds
and every run they have in common, and a second invocation only runs what is missing)::

    worlds/{pretrain,finetune,detection}/   nuScenes-format roots + index.npz + world.json (written last: complete)
    pretrain/<variant>_p<steps>/    a `driveworld pretrain` run directory (+ cost.json: wall time)
    probe/<init>_h<steps>_s<seed>/  a frozen-encoder probe run (``experiment.probe``), laid out as a fine-tuning run
    finetune/<init>_f<steps>_fr<fraction>_s<seed>/   a `driveworld finetune` run directory (eval.json)
    <experiment>.json / .md / .png  the report (``report.write_report``)

A run counts as done when its ``eval.json`` exists (both commands write it last). An interrupted run is
resumed from its latest checkpoint; one interrupted before its first checkpoint is started again. A run
directory holding a different configuration than the one asked for is an error, never overwritten.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from driveworld.config import ConfigError, RunConfig, apply_overrides, diff_keys, from_yaml, run_preset
from driveworld.experiment.plan import (
    EXPERIMENTS,
    PROBES,
    WORLD_SEEDS,
    Budget,
    Pretraining,
    Row,
    finetune_dir_name,
    for_experiment,
    pretrain_dir_name,
    probe_dir_name,
)
from driveworld.train.checkpoint import atomic_write_json, find_latest
from driveworld.train.compat import resolve_run

log = logging.getLogger(__name__)
Say = Callable[[str], None]


class ExperimentInterrupted(RuntimeError):
    """A run stopped early (SIGTERM / SIGINT) after saving its checkpoint: the same command resumes it."""


def _say(msg: str) -> None:
    print(msg, flush=True)


# The world each experiment fine-tunes on and scores its rows on; "finetune" where not named.
FINETUNE_WORLD = {"detection": "detection"}


def world_args(budget: Budget, which: str, root: Path) -> list[str]:
    scenes = {"pretrain": budget.pretrain_scenes, "finetune": budget.finetune_scenes,
              "detection": budget.detection_scenes}[which]
    args = ["sim", "--preset", budget.world_preset, "--scenes", str(scenes), "--seed", str(WORLD_SEEDS[which]),
            "--out", str(root), "--overwrite", "--quiet"]
    if budget.keyframes is not None:
        args += ["--keyframes", str(budget.keyframes)]
    if budget.workers != 1:  # only then: the worlds of budgets without workers keep their recorded arguments
        args += ["--workers", str(budget.workers)]
    return args


def ensure_world(budget: Budget, which: str, out: Path, say: Say = _say, generate: bool = True) -> Path:
    """The index of the ``which`` ("pretrain" / "finetune" / "detection") world, generated unless a complete one
    with the same generation arguments is there. Each step runs as its own ``driveworld`` process, as a user would run
    it (and so that the experiment package does not import the command line that dispatches to it)."""
    root = out / "worlds" / which
    args = world_args(budget, which, root)
    stamp = root / "world.json"
    if stamp.is_file():
        if json.loads(stamp.read_text()).get("sim") == args:
            return root / "index.npz"
        raise ConfigError(f"{root} holds a world generated with other arguments ({stamp}); the experiment would "
                          f"need `driveworld {' '.join(args)}`: use another --out")
    if not generate:
        raise ConfigError(f"{root} holds no complete world yet: run the experiment without --report-only first")
    say(f"[experiment] generating the {which} world: driveworld {' '.join(args)}")
    start = time.monotonic()
    # fine-tuning reads no occupancy labels (``finetune.downstream_dataset``): the detection world, which no run
    # pre-trains on, is indexed without them
    occ = "none" if which == "detection" else "occ3d"
    prepare = ["prepare", "--dataroot", str(root), "--version", "v1.0-trainval", "--occ", occ, "--out",
               str(root / "index.npz")]
    for argv in (args, prepare):
        if subprocess.run([sys.executable, "-m", "driveworld", *argv]).returncode != 0:
            raise RuntimeError(f"`driveworld {' '.join(argv)}` failed")
    atomic_write_json(stamp, {"sim": args, "prepare": prepare, "wall_s": time.monotonic() - start})
    return root / "index.npz"


def pretrain_config(p: Pretraining, budget: Budget, index: Path) -> RunConfig:
    return apply_overrides(run_preset(budget.model_preset), [
        f"data.root={index}", f"objective={p.objective}", f"train.steps={budget.pretrain_steps}", "train.seed=0",
        "train.eval_every=0", f"train.eval_clips={budget.eval_clips}", *p.model, *budget.extra])


def finetune_config(row: Row, budget: Budget, index: Path, init: str, seed: int) -> RunConfig:
    model = row.pretraining.model if row.pretraining is not None else ()
    return apply_overrides(run_preset(budget.model_preset), [
        f"data.root={index}", f"train.steps={budget.finetune_steps}", f"train.seed={seed}", "train.eval_every=0",
        f"downstream.init={init}", f"downstream.fraction={row.finetune_fraction}", *model, *budget.extra,
        *row.finetune])


def _prepare_run_dir(run: Path, cfg: RunConfig) -> bool | None:
    """None: the run is complete; else whether to resume. Refuses a directory of another configuration."""
    stored = run / "config.yaml"
    if stored.is_file():
        differs = diff_keys(from_yaml(stored.read_text()), cfg)
        if cfg.model.loss.class_weighting != "none" and cfg.model.loss.class_weights is None:
            differs = [k for k in differs if k != "model.loss.class_weights"]  # the run derived them from data
        if differs:
            raise ConfigError(f"{run} holds a run of another configuration (differs in {', '.join(differs)}): "
                              f"remove it or choose another --out")
    if (run / "eval.json").is_file():
        return None
    if find_latest(run) is not None:
        return True
    if run.exists():  # interrupted before its first checkpoint: nothing to keep
        shutil.rmtree(run)
    return False


@contextlib.contextmanager
def run_lock(run: Path, say: Say = _say) -> Iterator[None]:
    """An exclusive lock on ``run`` (a file beside it), so that two experiment commands sharing an ``--out``
    (main and scale both fine-tune "scratch") never train one run directory at once: the second waits and then
    finds the run finished."""
    run.parent.mkdir(parents=True, exist_ok=True)
    with open(run.parent / f".{run.name}.lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            say(f"[experiment] {run} is being trained by another process: waiting for it")
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _timed(run: Path, fn: Callable[[], dict]) -> dict:
    """Run ``fn`` and add its wall time to ``run/cost.json`` (summed over resumed segments). Each segment also
    records the machine it ran on and the 1-minute load average at its start and end, since a wall time means
    little without the CPU and the other jobs beside it."""
    from driveworld.bench.peak import load_avg_1m, machine

    cost_path = run / "cost.json"
    before = json.loads(cost_path.read_text()) if cost_path.is_file() else {}
    start, where = time.monotonic(), machine()
    result = fn()
    wall = time.monotonic() - start
    where["load_avg_1m_end"] = load_avg_1m()
    # a cost.json from before segments were recorded keeps its time as one segment of unknown machine
    earlier = before.get("segments", [{"wall_s": before["wall_s"], "steps": before.get("steps"), "machine": None}]
                         if "wall_s" in before else [])
    segments = [*earlier, {"wall_s": wall, "steps": result["step"], "machine": where}]
    # written for an interrupted segment too, so that a resumed run's cost counts every segment
    atomic_write_json(cost_path, {"wall_s": before.get("wall_s", 0.0) + wall, "steps": result["step"],
                                  "segments": segments})
    if result["status"] != "completed":
        raise ExperimentInterrupted(f"{run} stopped at step {result['step']} ({result['status']}); run the "
                                    f"same command again to resume it")
    return result


def ensure_pretrain(p: Pretraining, budget: Budget, index: Path, out: Path, say: Say = _say,
                    train: bool = True) -> Path:
    """The run directory of pre-training ``p``, trained (or resumed) to the end unless it is complete;
    ``train=False``: only the path (``--report-only``; the run may be missing or in progress elsewhere)."""
    from driveworld.finetune import keep_fraction
    from driveworld.pretrain import default_dataset_factory, run_pretrain

    run = out / "pretrain" / pretrain_dir_name(p, budget)
    if not train:
        return run
    cfg = resolve_run(pretrain_config(p, budget, index))  # as run_pretrain does, so that it compares with config.yaml

    def factory(c: RunConfig, split: str):
        dataset = default_dataset_factory(c, split)
        if split == "train" and p.fraction < 1.0:
            keep_fraction(dataset, p.fraction, seed=0)
        return dataset

    with run_lock(run, say):
        resume = _prepare_run_dir(run, cfg)
        if resume is not None:
            say(f"[experiment] pre-training {run.name} ({budget.pretrain_steps} steps"
                f"{', resumed' if resume else ''})")
            _timed(run, lambda: run_pretrain(cfg, run, resume=resume, dataset_factory=factory))
    return run


def ensure_finetune(row: Row, budget: Budget, index: Path, init: Path | None, seed: int, out: Path,
                    say: Say = _say, train: bool = True) -> Path:
    """As ``ensure_pretrain``, for one fine-tuning run of ``row``."""
    from driveworld.finetune import run_finetune

    run = out / "finetune" / finetune_dir_name(row, budget, seed)
    if not train:
        return run
    cfg = resolve_run(finetune_config(row, budget, index, "scratch" if init is None else str(init), seed))
    with run_lock(run, say):
        resume = _prepare_run_dir(run, cfg)
        if resume is not None:
            say(f"[experiment] fine-tuning {run.name} ({budget.finetune_steps} steps"
                f"{', resumed' if resume else ''})")
            _timed(run, lambda: run_finetune(cfg, run, resume=resume))
    return run


def ensure_probes(row: Row, budget: Budget, index: Path, init: Path | None, seeds: Sequence[int], out: Path,
                  say: Say = _say, train: bool = True) -> list[Path]:
    """The probe run directories of ``row`` (``experiment.probe``), one per seed, trained (or resumed) unless
    complete. The row's feature cache is built once, on the first seed that still has to train."""
    from driveworld.experiment.probe import build_cache, run_probe

    runs = [out / "probe" / probe_dir_name(row, budget, s) for s in seeds]
    if not train:
        return runs
    cache = None
    for seed, run in zip(seeds, runs, strict=True):
        cfg = resolve_run(apply_overrides(finetune_config(row, budget, index, "scratch" if init is None else str(init),
                                                          seed), [f"train.steps={budget.probe_steps}"]))
        with run_lock(run, say):
            resume = _prepare_run_dir(run, cfg)
            if resume is None:
                continue
            if cache is None:
                say(f"[experiment] caching the frozen {row.name} encoder's features")
                cache = build_cache(cfg, init)
            say(f"[experiment] probing {run.name} ({budget.probe_steps} steps{', resumed' if resume else ''})")
            _timed(run, lambda: run_probe(cfg, run, cache, resume=resume))  # noqa: B023 (called at once)
    return runs


def ensure_drive(run: Path, world: Path, budget: Budget, seed: int, say: Say = _say, train: bool = True) -> dict:
    """The closed-loop scores (``drive.metrics.aggregate``) of a finished fine-tuning run's planner driving the first
    ``budget.drive_scenes`` val scenes of the fine-tuning world ``world`` (``driveworld drive``, non-reactive), kept in
    ``run/drive``; {} where the budget drives none, the run has not finished, or (``train`` False) it has not driven."""
    done = run / "drive" / "drive.json"
    if budget.drive_scenes == 0 or not (run / "eval.json").is_file():
        return {}
    if done.is_file():
        return _read(done).get("aggregate", {})
    if not train:
        return {}
    from driveworld.drive.cli import run_drive

    say(f"[experiment] driving {run.name} in closed loop ({budget.drive_scenes} val scenes, "
        f"{budget.drive_horizon_s:g} s)")
    return run_drive(str(run), str(world), budget.drive_scenes, str(run / "drive"), horizon_s=budget.drive_horizon_s,
                     seed=seed, media=False, quiet=True)["aggregate"]


def ensure_baselines(budget: Budget, index: Path, say: Say = _say) -> dict:
    """The label-only occupancy baselines (``eval.baselines``) on the clips the pre-training runs are scored on
    (the first ``eval_clips`` of the pre-training world's val split; its train split where val is empty)."""
    from driveworld.data import DataError
    from driveworld.tools.baselines import occupancy_baselines

    path = index.parent / f"baselines_{budget.model_preset}_{budget.eval_clips}.json"
    if path.is_file():
        return json.loads(path.read_text())
    say("[experiment] scoring the label-only occupancy baselines")
    try:
        scores = {"split": "val", **occupancy_baselines(str(index), budget.model_preset, split="val",
                                                        max_clips=budget.eval_clips)}
    except DataError:
        scores = {"split": "train", **occupancy_baselines(str(index), budget.model_preset, split="train",
                                                          max_clips=budget.eval_clips)}
    atomic_write_json(path, scores)
    return scores


def _read(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def run_experiment(name: str, budget: Budget, seeds: Sequence[int], out: str | Path, say: Say = _say,
                   report_only: bool = False) -> dict:
    """Run (or complete) experiment ``name`` and return its results: per row, the pre-training run's cost and
    occupancy scores and every seed's fine-tuning metrics. ``report_only``: run nothing, collect what has
    finished (a run still going, or not started, contributes no values; the tables count the seeds)."""
    train = not report_only
    if name not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {name!r}; choose from {sorted(EXPERIMENTS)}")
    if not seeds:
        raise ConfigError("--seeds must be >= 1")
    out = Path(out)
    budget = for_experiment(name, budget)
    rows = EXPERIMENTS[name]
    # an experiment whose rows all fine-tune from scratch (``temporal``) needs no pre-training world
    pretrains = any(row.pretraining is not None for row in rows)
    pre_index = ensure_world(budget, "pretrain", out, say, generate=train) if pretrains else None
    ft_index = ensure_world(budget, FINETUNE_WORLD.get(name, "finetune"), out, say, generate=train)
    pre_runs: dict[str, Path] = {}
    for row in rows:
        p = row.pretraining
        if p is not None and p.name not in pre_runs:
            pre_runs[p.name] = ensure_pretrain(p, budget, pre_index, out, say, train)
    results = []
    for row in rows:
        init = None if row.pretraining is None else pre_runs[row.pretraining.name]
        if name in PROBES:
            runs = ensure_probes(row, budget, ft_index, init, seeds, out, say, train)
        else:
            runs = [ensure_finetune(row, budget, ft_index, init, seed, out, say, train) for seed in seeds]
        scores = [_read(r / "eval.json") for r in runs]
        if name == "main":  # the planning rows also drive in closed loop, as closed_<metric> keys
            for s, r, score in zip(seeds, runs, scores, strict=True):
                drive = ensure_drive(r, ft_index.parent, budget, s, say, train)
                score.update({f"closed_{k}": v for k, v in drive.items()})
        entry: dict = {"name": row.name, "label": row.label, "flags": list(row.flags),
                 "pretrain_fraction": 0.0 if row.pretraining is None else row.pretraining.fraction,
                 "finetune_fraction": row.finetune_fraction, "seeds": list(seeds),
                 "finetune": [{"seed": s, "run": str(r), **score}
                              for s, r, score in zip(seeds, runs, scores, strict=True)]}
        if init is not None:
            done = (init / "eval.json").is_file()  # cost.json of an unfinished run holds only earlier segments
            entry["pretrain"] = {"run": str(init), **(_read(init / "cost.json") if done else {}),
                                 "eval": _read(init / "eval.json")}
        results.append(entry)
    baselines = ensure_baselines(budget, pre_index, say) if pre_runs else {}
    return {"experiment": name, "budget": budget.__dict__, "sizes": data_sizes(budget, pre_index, ft_index),
            "baselines": baselines, "rows": results}


def data_sizes(budget: Budget, pre_index: Path | None, ft_index: Path) -> dict:
    """Scenes and clips of the three splits (pre-training, fine-tuning, evaluation) for the report; no pre-training
    entry without a pre-training world (``pre_index`` None)."""
    from driveworld.data.dataset import ClipDataset

    cfg = run_preset(budget.model_preset)
    t, horizon = cfg.data.observe_steps, cfg.data.imagine_steps
    sizes = {}
    for key, index, split in (("pretrain", pre_index, "train"), ("finetune", ft_index, "train"),
                              ("evaluation", ft_index, "val")):
        if index is None:
            continue
        try:
            ds = ClipDataset(index, T=t, L=horizon, split=split, image_size=cfg.data.image_size,
                             occ_size=cfg.data.occ_size, augment=False)
        except Exception as err:  # a smoke world may have no val split: report it, do not fail the report
            sizes[key] = {"split": split, "error": str(err)}
            continue
        scene_of = ds.index.arrays["scene"]
        sizes[key] = {"world": index.parent.name, "split": split, "clips": len(ds),
                      "scenes": len({int(scene_of[c]) for c in ds.clips})}
    return sizes
