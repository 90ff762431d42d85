"""The experiment harness behind the example scripts: a method setting's loss, a resumable training
run, the seeds x methods grid, checkpointed experiments that resume and merge, what every script
writes (its configuration, its metrics, mean and spread over seeds), where it runs (``--device``,
``--dtype``) and logs (``--logger``), and for the sweeps: child processes, the hyperparameter
selection rule and the benchmark's goals.

Library code (one optimization step, checkpoint files) lives in :mod:`torchrl_tmpo.trainers`; this
package is how the examples compare methods, kept in the library so that no example copies it.
"""

from torchrl_tmpo.experiments.benchmark_goals import frontier_goal, ratio_goal
from torchrl_tmpo.experiments.checkpointed_training import train_with_checkpoints
from torchrl_tmpo.experiments.child_process import run_child_script
from torchrl_tmpo.experiments.device import add_device_arguments
from torchrl_tmpo.experiments.experiment_checkpoint import CHECKPOINT_ARGUMENTS, ExperimentCheckpoint
from torchrl_tmpo.experiments.experiment_logger import LOGGER_KINDS, add_logger_argument, make_logger
from torchrl_tmpo.experiments.method_grid import run_method_grid
from torchrl_tmpo.experiments.method_loss import method_loss, method_replay_buffer
from torchrl_tmpo.experiments.script import add_script_arguments, new_figure, save_figure, script_config, seed_statistics
from torchrl_tmpo.experiments.script import write_json
from torchrl_tmpo.experiments.selection_rule import SELECTION_RULE, reward_floor, select_setting

__all__ = [
    "CHECKPOINT_ARGUMENTS",
    "ExperimentCheckpoint",
    "LOGGER_KINDS",
    "SELECTION_RULE",
    "add_device_arguments",
    "add_logger_argument",
    "add_script_arguments",
    "frontier_goal",
    "make_logger",
    "method_loss",
    "method_replay_buffer",
    "new_figure",
    "ratio_goal",
    "reward_floor",
    "run_child_script",
    "run_method_grid",
    "save_figure",
    "script_config",
    "seed_statistics",
    "select_setting",
    "train_with_checkpoints",
    "write_json",
]
