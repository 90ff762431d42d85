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
from torchrl_tmpo.trainers.distributed import (
    DistributedRun,
    close_distributed,
    distributed_loss,
    gather_objects,
    init_distributed,
    rank_seed,
    shard_contexts,
    unwrap_loss,
)
from torchrl_tmpo.trainers.loop import total_loss, train_step
from torchrl_tmpo.trainers.replay import group_replay_buffer, replay_train_step
from torchrl_tmpo.trainers.saved_policy import load_policy, save_policy

__all__ = [
    "CheckpointError",
    "DistributedRun",
    "atomic_file",
    "close_distributed",
    "distributed_loss",
    "gather_objects",
    "group_replay_buffer",
    "init_distributed",
    "load_checkpoint",
    "load_policy",
    "random_state",
    "rank_seed",
    "replay_train_step",
    "save_checkpoint",
    "save_policy",
    "set_random_state",
    "shard_contexts",
    "total_loss",
    "train_step",
    "unwrap_loss",
]

# Moved in 0.8 (CHANGELOG "Changed"): still importable from here, with a DeprecationWarning.
__getattr__ = moved_names(__name__, {
    name: "torchrl_tmpo.experiments"
    for name in ("CHECKPOINT_ARGUMENTS", "ExperimentCheckpoint", "method_loss", "run_method_grid", "script_config",
                 "seed_statistics", "train_with_checkpoints", "write_json")
})
