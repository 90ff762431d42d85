"""Training utilities: one optimization step, checkpoints that resume exactly, script outputs."""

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
from torchrl_tmpo.trainers.loop import total_loss, train_step
from torchrl_tmpo.trainers.script import script_config, seed_statistics, write_json

__all__ = [
    "CHECKPOINT_ARGUMENTS",
    "CheckpointError",
    "ExperimentCheckpoint",
    "atomic_file",
    "load_checkpoint",
    "random_state",
    "save_checkpoint",
    "script_config",
    "seed_statistics",
    "set_random_state",
    "total_loss",
    "train_step",
    "write_json",
]
