"""Training primitives: one optimization step, checkpoint files that resume exactly
(atomic writes, weights-only loads, the global random states), and trained policies saved as
safetensors weights beside their constructor (:func:`save_policy`, :func:`load_policy`).

The experiment harness of the examples (named runs, method grids, script outputs) lives in
:mod:`torchrl_tmpo.experiments`.
"""

from torchrl_tmpo._deprecation import moved_names
from torchrl_tmpo.checks import atomic_file
from torchrl_tmpo.trainers.checkpoint import (
    CheckpointError,
    load_checkpoint,
    random_state,
    save_checkpoint,
    set_random_state,
)
from torchrl_tmpo.trainers.loop import total_loss, train_step
from torchrl_tmpo.trainers.replay import group_replay_buffer, replay_train_step
from torchrl_tmpo.trainers.saved_policy import load_policy, save_policy

__all__ = [
    "CheckpointError",
    "atomic_file",
    "group_replay_buffer",
    "load_checkpoint",
    "load_policy",
    "random_state",
    "replay_train_step",
    "save_checkpoint",
    "save_policy",
    "set_random_state",
    "total_loss",
    "train_step",
]

# Moved in 0.8 (CHANGELOG "Changed"): still importable from here, with a DeprecationWarning.
__getattr__ = moved_names(__name__, {
    name: "torchrl_tmpo.experiments"
    for name in ("CHECKPOINT_ARGUMENTS", "ExperimentCheckpoint", "method_loss", "run_method_grid", "script_config",
                 "seed_statistics", "train_with_checkpoints", "write_json")
})
