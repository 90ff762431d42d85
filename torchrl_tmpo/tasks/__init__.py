"""The reproduction tasks: each one module or folder behind one protocol.

* :class:`StrategyTask` (``protocol.py``): a task with two rewarded strategies and a Block-Left
  shift, what the strategy-coverage experiment (:mod:`torchrl_tmpo.experiments.strategy_coverage`)
  runs on;
* ``wall_detour/``: WallDetour, two routes around a wall (pure torch, or gymnasium-robotics PointMaze);
* ``dual_target/``: dual-target placement, two table goals (gymnasium-robotics Fetch, robosuite Panda);
* ``metaworld_ood.py``: held-out MetaWorld task types (ML10), for the held-out-task experiment
  (:mod:`torchrl_tmpo.experiments.held_out_tasks`).

Tasks are built on the adapters of :mod:`torchrl_tmpo.envs` and the rewards of
:mod:`torchrl_tmpo.rewards`; their simulators are imported on first use.
"""

from torchrl_tmpo.tasks import dual_target, metaworld_ood, protocol, wall_detour
from torchrl_tmpo.tasks.dual_target import *  # noqa: F403
from torchrl_tmpo.tasks.metaworld_ood import *  # noqa: F403
from torchrl_tmpo.tasks.protocol import *  # noqa: F403
from torchrl_tmpo.tasks.wall_detour import *  # noqa: F403

__all__ = sorted([*dual_target.__all__, *metaworld_ood.__all__, *protocol.__all__, *wall_detour.__all__])
