"""Batched envs whose groups of slots can share a reset (for the GroupedCollector).

Shared resets per env type (what the GroupedCollector relies on):

* gymnasium envs (classic control, gymnasium-robotics PointMaze and Fetch): the same reset
  seed gives a bitwise-identical reset, so ``SerialEnv`` / ``ParallelEnv`` of ``GymEnv``
  reset with ``list_of_kwargs=[{"seed": s_g}, ...]`` share the group's state;
* natively batched envs (:class:`~torchrl_tmpo.envs.WallDetourEnv`,
  :class:`~torchrl_tmpo.envs.GymnasiumGroupEnv`) take a ``group_seed`` reset entry instead;
* MetaWorld: :func:`~torchrl_tmpo.envs.metaworld_group_env` clones the group's first slot;
* robosuite: :func:`~torchrl_tmpo.envs.robosuite_group_env` (exact seeded resets, every slot
  built with the same construction seed, ``hard_reset=False``).

The table in ``docs/architecture.md`` lists them side by side.
"""

from __future__ import annotations

from collections.abc import Callable

from torchrl.envs import EnvBase, GymEnv, ParallelEnv, SerialEnv

try:  # gymnasium-robotics registers its envs on import (module top level, so workers see them too)
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    HAS_GYMNASIUM_ROBOTICS = True
except ImportError:  # the robotics extra is optional
    HAS_GYMNASIUM_ROBOTICS = False

__all__ = ["SlotEnvFactory", "grouped_env", "pointmaze_env", "HAS_GYMNASIUM_ROBOTICS"]


class SlotEnvFactory:
    """Builds the env of one slot and makes its step errors name the slot (picklable)."""

    def __init__(self, make_env: Callable[[], EnvBase], slot: int) -> None:
        self.make_env, self.slot = make_env, slot

    def __call__(self) -> EnvBase:
        env = self.make_env()
        step, slot = env._step, self.slot

        def tagged_step(tensordict):
            try:
                return step(tensordict)
            except Exception as error:
                raise RuntimeError(f"the env of slot {slot} raised during a step: {error!r}") from error

        env._step = tagged_step
        return env


def grouped_env(
    make_env: Callable[[], EnvBase], num_groups: int, group_size: int, *, backend: str = "serial"
) -> SerialEnv | ParallelEnv:
    """A batched env of ``num_groups * group_size`` slots (slot ``g * K + k``).

    An error raised by a slot's env during a step is re-raised naming the slot.

    Args:
        make_env: builds one env (a picklable callable for ``backend="parallel"``).
        num_groups, group_size: G and K.
        backend: ``"serial"`` (one process) or ``"parallel"`` (one worker per slot).

    Examples:
        >>> env = grouped_env(lambda: GymEnv("Pendulum-v1"), num_groups=2, group_size=2)
        >>> td = env.reset(list_of_kwargs=[{"seed": s} for s in (0, 0, 1, 1)])
        >>> bool((td["observation"][0] == td["observation"][1]).all()), tuple(env.batch_size)
        (True, (4,))
    """
    if group_size < 2:
        raise ValueError(f"group_size must be >= 2, got {group_size}.")
    if backend not in ("serial", "parallel"):
        raise ValueError(f"backend must be 'serial' or 'parallel', got {backend!r}.")
    batched = SerialEnv if backend == "serial" else ParallelEnv
    slots = num_groups * group_size
    return batched(slots, [SlotEnvFactory(make_env, slot) for slot in range(slots)])


def pointmaze_env(env_id: str = "PointMaze_UMaze-v3", **kwargs) -> GymEnv:
    """A gymnasium-robotics PointMaze as a TorchRL ``GymEnv`` (observation: position and velocity).

    ``kwargs`` go to ``gymnasium.make`` (e.g. ``maze_map=...``, ``continuing_task=False``).
    """
    if not HAS_GYMNASIUM_ROBOTICS:
        raise ImportError("pointmaze_env needs gymnasium-robotics: pip install 'torchrl-tmpo[robotics]'.")
    return GymEnv(env_id, **kwargs)
