"""Training utilities: checkpoints that resume exactly."""

from torchrl_tmpo.trainers.checkpoint import (
    CHECKPOINT_ARGUMENTS,
    CheckpointError,
    ExperimentCheckpoint,
    load_checkpoint,
    random_state,
    save_checkpoint,
    set_random_state,
)

__all__ = [
    "CHECKPOINT_ARGUMENTS",
    "CheckpointError",
    "ExperimentCheckpoint",
    "load_checkpoint",
    "random_state",
    "save_checkpoint",
    "set_random_state",
]
