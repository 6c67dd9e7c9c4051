"""Pre-training: the loop (``loop.train``), one documented step (``step.train_step``), checkpoints, the
optimiser and schedule, logging, data order and torchrun support. ``driveworld.pretrain`` is the command."""

from driveworld.train.checkpoint import Checkpoint, CheckpointError, find_latest, load_checkpoint, load_weights
from driveworld.train.distributed import DistEnv, init_distributed, shutdown
from driveworld.train.loop import TrainingDiverged, TrainResult, train
from driveworld.train.step import StepOutput, train_step

__all__ = ["Checkpoint", "CheckpointError", "DistEnv", "StepOutput", "TrainResult", "TrainingDiverged",
           "find_latest", "init_distributed", "load_checkpoint", "load_weights", "shutdown", "train", "train_step"]
