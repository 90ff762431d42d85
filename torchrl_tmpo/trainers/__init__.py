"""Training utilities: one optimization step, checkpoints that resume exactly, script outputs, and the
pieces of a method comparison (a method setting's loss, a resumable training run, the seeds x methods grid)."""

from torchrl_tmpo.trainers.checkpoint import (
    CHECKPOINT_ARGUMENTS,
    CheckpointError,
    ExperimentCheckpoint,
    atomic_file,
    load_checkpoint,
    random_state,
    save_checkpoint,
    set_random_state,
)
from torchrl_tmpo.trainers.checkpointed_training import train_with_checkpoints
from torchrl_tmpo.trainers.loop import total_loss, train_step
from torchrl_tmpo.trainers.method_grid import run_method_grid
from torchrl_tmpo.trainers.method_loss import method_loss
from torchrl_tmpo.trainers.script import script_config, seed_statistics, write_json

__all__ = [
    "CHECKPOINT_ARGUMENTS",
    "CheckpointError",
    "ExperimentCheckpoint",
    "atomic_file",
    "load_checkpoint",
    "method_loss",
    "random_state",
    "run_method_grid",
    "save_checkpoint",
    "script_config",
    "seed_statistics",
    "set_random_state",
    "total_loss",
    "train_step",
    "train_with_checkpoints",
    "write_json",
]
