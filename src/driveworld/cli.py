"""The ``driveworld`` command line.

    driveworld sim --preset tiny --scenes 4 --seed 0 --out data/tiny          # nuScenes + Occ3D root
    driveworld sim --preset tiny --scenes 2 --format openscene --out data/os   # OpenScene-style root
    driveworld sim --preset tiny --scenes 1 --preview docs/images/preview.png  # a quick look, no export
    driveworld prepare --dataroot data/tiny --version v1.0-trainval --occ occ3d --out data/tiny/index.npz
    driveworld bench-data --index data/tiny/index.npz                         # loader clips/s
    driveworld bench-sim --sizes 128x352 256x704                              # frames/s of the world
    driveworld demo --out runs/demo

Exit code 0 on success; a user error prints a one-line reason on stderr and exits with 2, an unexpected error
one line and 1 (``driveworld --debug ...`` shows its traceback), Ctrl-C 130, SIGTERM 143; temporaries a killed
command left beside its output are removed by the next one, which says so in one line (``driveworld.files``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import torch
from tqdm import tqdm

from driveworld.commands import UserError, fail, one_line, parse_size
from driveworld.config import SEED_LIMIT
from driveworld.data import DataError
from driveworld.files import report_sweep
from driveworld.sim.world import VAL_LOCATIONS, WORLD_PRESETS, generate_world, val_scenes, write_world_file


def _set_threads(n: int | None) -> None:
    # Rendering and labelling are torch/numpy vectorised: one pool sized to the cores, never two competing.
    if n:
        torch.set_num_threads(n)


def _world_config(args: argparse.Namespace):
    if args.preset not in WORLD_PRESETS:
        raise UserError(f"--preset {args.preset!r} is not one of {sorted(WORLD_PRESETS)}")
    cfg = WORLD_PRESETS[args.preset]
    overrides = {}
    if args.keyframes is not None:
        overrides["keyframes"] = args.keyframes
    if args.size is not None:
        overrides["image_size"] = parse_size(args.size)
    if getattr(args, "val_locations", None) is not None:
        overrides["val_locations"] = args.val_locations
    return dataclasses.replace(cfg, **overrides)


# Bounds of `sim`'s sizes, checked before anything is simulated. A nuScenes scene is 20 s (40 keyframes) and its
# cameras 900 x 1600 (1.44 M pixels); a scene's frames are held in memory while it is exported, so a camera is
# capped at 2 M pixels and a scene at 1,000 keyframes rather than ending in a MemoryError mid-run.
MAX_SIM_SCENES = 10_000
MAX_SIM_KEYFRAMES = 1_000
MAX_SIM_PIXELS = 2_000_000
MAX_SIM_SIDE = 4096


def sim_workers(n: int) -> int:
    """The process count of ``sim --workers n``: n itself, or for 0 the CPUs this process may run on."""
    if n < 0:
        raise UserError(f"--workers {n}: expected a number of simulation processes >= 0 (0: one per CPU core, "
                        "1: simulate in this process)")
    if n == 0:  # the cores this process may use (a container or taskset may allow fewer than the machine has)
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return n


def _check_sim_args(args: argparse.Namespace) -> None:
    if not 1 <= args.scenes <= MAX_SIM_SCENES:
        raise UserError(f"--scenes {args.scenes}: expected 1 to {MAX_SIM_SCENES:,} scenes")
    if args.keyframes is not None and not 1 <= args.keyframes <= MAX_SIM_KEYFRAMES:
        raise UserError(f"--keyframes {args.keyframes}: expected 1 to {MAX_SIM_KEYFRAMES:,} keyframes per scene "
                        "(nuScenes scenes hold about 40)")
    if args.size is not None:
        h, w = parse_size(args.size)
        if h > MAX_SIM_SIDE or w > MAX_SIM_SIDE or h * w > MAX_SIM_PIXELS:
            raise UserError(f"--size {args.size}: {h * w:,} pixels per camera; expected at most {MAX_SIM_PIXELS:,} "
                            f"pixels and {MAX_SIM_SIDE} per side (nuScenes' 900x1600 is 1,440,000)")


def _check_sim_out(out: Path) -> None:
    """Refuse an --out that is a file, or the working directory or one above it (replacing the root by
    rename would remove the directory the command runs in)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory; --out names the dataset root folder to write")
    resolved, cwd = out.resolve(), Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise UserError(f"--out {out}: is the working directory or one above it ({resolved}); sim replaces its "
                        f"--out as a whole, so name a new folder, e.g. {out / 'world'}")


def cmd_sim(args: argparse.Namespace) -> int:
    from driveworld.sim.export import NuScenesStream
    from driveworld.sim.export_openscene import OpenSceneStream
    from driveworld.sim.preview import save_preview

    _check_sim_args(args)
    workers = sim_workers(args.sim_workers)
    cfg = _world_config(args)
    try:
        val_scenes(cfg, args.scenes)  # a split that cannot be made is refused before anything is simulated
    except ValueError as err:
        raise UserError(f"--val-locations {cfg.val_locations}: {err}") from None
    if args.out is None and args.preview is None:
        raise UserError("give --out DIR (to export a dataset) and/or --preview PNG")
    out = Path(args.out) if args.out else None
    if out is not None:
        _check_sim_out(out)
    if out is not None and out.exists() and any(out.iterdir()) and not args.overwrite:
        raise UserError(f"{out} exists and is not empty; pass --overwrite to replace it")
    for folder in {p.parent for p in (out, Path(args.preview) if args.preview else None) if p is not None}:
        report_sweep(folder, "sim")  # what a killed sim (or another writer) left behind
    export: NuScenesStream | OpenSceneStream | None = None
    if out is not None and args.format == "nuscenes":
        try:
            export = NuScenesStream(out, version=args.version, overwrite=args.overwrite)
        except ValueError as err:  # a bad --version, reported before anything is simulated
            raise UserError(str(err)) from None
    elif out is not None:
        export = OpenSceneStream(out, overwrite=args.overwrite)
    t0 = time.perf_counter()
    n_scenes = n_frames = 0
    # Each scene is exported (its heavy files written, its arrays dropped) as soon as it is simulated, so memory
    # holds one scene plus the exporter's light records. The bar is updated by hand: iterating tqdm(generator)
    # would keep the previous scene referenced in tqdm's own loop while the next one is simulated.
    # The scenes are closed first on an error, so that --workers processes stop before the export is cleaned up.
    with (export if export is not None else contextlib.nullcontext(),
          tqdm(total=args.scenes, desc="simulating scenes", unit="scene", disable=args.quiet) as bar,
          contextlib.closing(generate_world(cfg, args.scenes, args.seed, workers=workers)) as scenes):
        for scene in scenes:
            if args.preview and n_scenes == 0:
                path = save_preview(scene.frames[len(scene.frames) // 2], Path(args.preview))
                bar.write(f"preview written to {path}")
            if export is not None:
                export.add(scene)
            n_scenes += 1
            n_frames += len(scene.frames)
            del scene  # before generate_world simulates the next one
            bar.update(1)
        if export is not None:  # how the scenes were generated (`driveworld drive` rebuilds them from it),
            assert export.root is not None  # written into the root before it is renamed into place
            write_world_file(export.root, cfg, args.scenes, args.seed)
    if out is not None and args.format == "nuscenes":
        print(f"nuScenes-format root written to {out} (version folder: {args.version})")
    elif out is not None:
        print(f"OpenScene-format root written to {out}")
    print(f"{n_scenes} scenes, {n_frames} keyframes in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The README demo: world -> index -> pre-training -> fine-tuning (scratch and DriveWorld init, each scored on
    the val scenes at its end) -> gallery (occupancy, cameras and BEV with the DriveWorld-init run's detections,
    prompt features, curves), at a size that finishes in minutes on 2 cores. Every step is an ordinary command."""
    out = Path(args.out)
    gallery = Path(args.gallery) if args.gallery else out / "gallery"
    world, index = out / "world", out / "world" / "index.npz"
    steps = [
        ["sim", "--preset", "tiny", "--scenes", str(args.scenes), "--seed", str(args.seed), "--out", str(world),
         "--overwrite", "--preview", str(gallery / "sim_preview.png")],
        ["prepare", "--dataroot", str(world), "--version", "v1.0-trainval", "--occ", "occ3d", "--out", str(index)],
        ["pretrain", "--preset", "cpu", "--data", str(index), "--out", str(out / "pretrain"), "--steps",
         str(args.steps), "--seed", str(args.seed), "--set", "train.eval_every=0", "train.ckpt_every=1000000"],
        ["finetune", "--preset", "cpu", "--data", str(index), "--init", "scratch", "--out", str(out / "ft_scratch"),
         "--steps", str(args.finetune_steps), "--seed", str(args.seed), "--set", "train.eval_every=0"],
        ["finetune", "--preset", "cpu", "--data", str(index), "--init", str(out / "pretrain"), "--out",
         str(out / "ft_driveworld"), "--steps", str(args.finetune_steps), "--seed", str(args.seed), "--set",
         "train.eval_every=0"],
        # A detector fine-tuned this briefly scores below visualize's default 0.3: show its 10 best boxes instead.
        ["visualize", str(out / "pretrain"), "--detections", str(out / "ft_driveworld"), "--score-threshold", "0.1",
         "--top-k", "10", "--out", str(gallery)],
    ]
    t0 = time.perf_counter()
    for k, argv in enumerate(steps, 1):
        print(f"[demo {k}/{len(steps)}] driveworld {' '.join(argv)}", flush=True)
        if argv[0] in ("pretrain", "finetune"):  # the demo owns its run directories: start them afresh
            shutil.rmtree(argv[argv.index("--out") + 1], ignore_errors=True)
        code = main(argv)
        if code != 0:
            return code
    print(f"demo finished in {(time.perf_counter() - t0) / 60:.1f} min\n"
          f"  world:        {world} (index {index})\n"
          f"  pre-training: {out / 'pretrain'} (eval.json, metrics.jsonl, checkpoints/)\n"
          f"  fine-tuning:  {out / 'ft_scratch'} and {out / 'ft_driveworld'}; metrics in their eval.md\n"
          f"  gallery:      {gallery}: {', '.join(sorted(p.name for p in gallery.iterdir()))}")
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from driveworld.tools import diagnose

    return diagnose.main(args.argv)


def cmd_config_show(args: argparse.Namespace) -> int:
    """Print the resolved configuration (every option, with its value) as YAML: what ``config.yaml`` of a run
    started with the same --preset / --config and --set would hold before the data fills in what it decides."""
    from driveworld.config import ConfigError, apply_overrides, load_config, run_preset, to_yaml

    try:
        cfg = load_config(args.config) if args.config else run_preset(args.preset)
        print(to_yaml(apply_overrides(cfg, args.overrides)), end="")
    except (ConfigError, FileNotFoundError) as err:
        raise UserError(str(err)) from None
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="driveworld", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    p.add_argument("--debug", action="store_true", help="let an error end in its full traceback (for bug reports)")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="generate the embedded 4D driving world and export it",
                       description="Generate scenes and write a nuScenes (+ Occ3D) or OpenScene root.\n\n"
                                   "example: driveworld sim --preset tiny --scenes 4 --out data/tiny",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--preset", default="tiny", help=f"world size: {', '.join(WORLD_PRESETS)}")
    s.add_argument("--scenes", type=int, default=4)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default=None, help="output root (must be empty or absent unless --overwrite)")
    s.add_argument("--format", choices=["nuscenes", "openscene"], default="nuscenes")
    s.add_argument("--version", default="v1.0-trainval", help="nuScenes version folder name")
    s.add_argument("--keyframes", type=int, default=None, help="keyframes per scene (overrides the preset)")
    s.add_argument("--size", default=None, help="camera HEIGHTxWIDTH (overrides the preset), e.g. 128x352")
    s.add_argument("--preview", default=None, help="write a PNG of the six cameras + BEV occupancy here")
    s.add_argument("--val-locations", choices=VAL_LOCATIONS, default=None,
                   help="held_out (default): the last scenes are val, in towns no train scene visits; shared: as "
                        "nuScenes, val scenes are other drives through the train towns (the last scene of a town)")
    # Its own dest: the data-loader --workers of other commands is checked by _check_numbers with another meaning.
    s.add_argument("--workers", dest="sim_workers", type=int, default=1,
                   help="simulate scenes in this many processes (0: one per CPU core); the output is the same")
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_sim)

    d = sub.add_parser("demo", help="the README demo: world, pre-training, fine-tuning, evaluation, gallery",
                       description="Generate a small world, pre-train briefly, fine-tune from scratch and from the "
                                   "pre-trained encoder, evaluate both and write the gallery images "
                                   "(OUT/gallery).\n\nexample: driveworld demo --out runs/demo",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--gallery", default=None, help="where the images go (default OUT/gallery; `make gallery` "
                   "refreshes the committed docs/images/gallery)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--scenes", type=int, default=4)
    # Sized so that `make demo` on a fresh clone (install included) ends within 20 minutes on 2 cores that
    # another job shares; README "Demo and gallery" has the measured time.
    d.add_argument("--steps", type=int, default=40, help="pre-training steps")
    d.add_argument("--finetune-steps", type=int, default=30, help="steps of each fine-tuning run")
    d.set_defaults(func=cmd_demo)

    g = sub.add_parser("diagnose", add_help=False, help="research diagnostics of pre-training: fit, score with the "
                       "state BEV zeroed, per-term gradients (driveworld diagnose --help)")
    g.add_argument("argv", nargs=argparse.REMAINDER)
    g.set_defaults(func=cmd_diagnose)

    c = sub.add_parser("config", help="print the resolved configuration (every option) as YAML",
                       description="example: driveworld config show --preset cpu --set train.lr=1e-4")
    c_sub = c.add_subparsers(dest="config_command", required=True)
    show = c_sub.add_parser("show", help="the resolved YAML of --preset (or --config) with --set applied")
    show.add_argument("--preset", default="cpu")
    show.add_argument("--config", default=None, help="a config.yaml instead of --preset")
    show.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE")
    show.set_defaults(func=cmd_config_show)

    from driveworld import drive, experiment, finetune, pretrain
    from driveworld.bench import cli as bench_cli
    from driveworld.bench import data as data_bench
    from driveworld.bench import sim as sim_bench
    from driveworld.data import prepare
    from driveworld.viz import visualize

    for module in (prepare, data_bench, sim_bench, pretrain, finetune, visualize, bench_cli, experiment, drive):
        module.register(sub)
    return p


# OSErrors that are the machine's, not a bug, beyond the path errors of _user_errors: a full disk or quota, a
# read-only file system.
_ENVIRONMENT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}


def _check_numbers(args: argparse.Namespace) -> None:
    """UserError for a count or seed out of range, whichever command took it (argparse checks only the type)."""
    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        raise UserError(f"--seed {seed}: expected an integer from 0 to 2**64 - 1")
    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads {args.threads}: expected at least 1 (leave it out for torch's choice)")
    workers = getattr(args, "workers", None)
    for n in workers if isinstance(workers, list) else [] if workers is None else [workers]:
        if n < 0:
            raise UserError(f"--workers {n}: expected data-loader worker counts >= 0 (0 loads in the main process)")


def _user_errors() -> tuple[type[BaseException], ...]:
    """The error types that are the input's fault: one line and exit 2, never a traceback."""
    from driveworld.config import ConfigError
    from driveworld.train.checkpoint import CheckpointError

    return (UserError, DataError, ConfigError, CheckpointError, FileExistsError, FileNotFoundError,
            NotADirectoryError, IsADirectoryError, PermissionError)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is so that the writers' cleanup (temporaries removed, the old file kept)
    runs as for Ctrl-C. A KeyboardInterrupt, so that every handler of Ctrl-C treats it alike."""


def _terminate(signum: int, frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM during the cleanup ends the process at once
    raise Terminated()


@contextlib.contextmanager
def _sigterm_raises():
    """While a command runs in the main thread, SIGTERM raises :class:`Terminated` (exit 143) instead of ending
    the process where it stands, which left temporaries behind."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit 0 on success; 2 with one line for bad input (our error types, a missing or
    unwritable path, a full disk); 1 with one line for a diverged run or an unexpected error (``--debug`` shows
    its traceback); 130 on Ctrl-C."""
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if args.command == "diagnose":  # its own parser reads all its arguments, --help included
        args.argv = unknown + args.argv
    elif unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    from driveworld.train.loop import TrainingDiverged

    try:
        _check_numbers(args)
        _set_threads(args.threads)
        with _sigterm_raises():
            return args.func(args)
    except KeyboardInterrupt as err:
        if args.debug:
            raise
        terminated = isinstance(err, Terminated)
        print(f"driveworld {args.command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return 143 if terminated else 130
    except Exception as err:
        if args.debug:
            raise
        if isinstance(err, _user_errors()) or (isinstance(err, OSError) and err.errno in _ENVIRONMENT_ERRNOS):
            return fail(err, 2)
        if isinstance(err, TrainingDiverged):
            return fail(err, 1)
        return fail(f"{args.command} failed unexpectedly: {type(err).__name__}: {one_line(err)} (rerun as "
                    f"`driveworld --debug {args.command} ...` for the traceback)", 1)


if __name__ == "__main__":
    sys.exit(main())
