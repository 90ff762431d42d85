"""The experiment harness behind the example scripts: a method setting's loss, a resumable training
run, the seeds x methods grid, checkpointed experiments that resume and merge, and what every script
writes (its configuration, its metrics, mean and spread over seeds).

Library code (one optimization step, checkpoint files) lives in :mod:`torchrl_tmpo.trainers`; this
package is how the examples compare methods, kept in the library so that no example copies it.
"""

from torchrl_tmpo.experiments.checkpointed_training import train_with_checkpoints
from torchrl_tmpo.experiments.experiment_checkpoint import CHECKPOINT_ARGUMENTS, ExperimentCheckpoint
from torchrl_tmpo.experiments.method_grid import run_method_grid
from torchrl_tmpo.experiments.method_loss import method_loss, method_replay_buffer
from torchrl_tmpo.experiments.script import add_script_arguments, save_figure, script_config, seed_statistics, write_json

__all__ = [
    "CHECKPOINT_ARGUMENTS",
    "ExperimentCheckpoint",
    "add_script_arguments",
    "method_loss",
    "method_replay_buffer",
    "run_method_grid",
    "save_figure",
    "script_config",
    "seed_statistics",
    "train_with_checkpoints",
    "write_json",
]
