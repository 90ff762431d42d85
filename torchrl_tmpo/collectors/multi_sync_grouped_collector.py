"""MultiSyncGroupedCollector: TorchRL's MultiSyncCollector over GroupedCollector workers, set up right."""

from __future__ import annotations

import functools
from collections.abc import Callable

from torchrl.collectors import MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_tmpo.checks import check_integer
from torchrl_tmpo.collectors.group_collector_base import checked_total_groups, renamed_argument
from torchrl_tmpo.collectors.grouped_collector import GroupedCollector
from torchrl_tmpo.torchrl_internals import frames_collected

__all__ = ["MultiSyncGroupedCollector"]


class MultiSyncGroupedCollector(MultiSyncCollector):
    """Trajectory groups collected by ``num_workers`` processes, each a :class:`GroupedCollector`.

    TorchRL's ``MultiSyncCollector`` with the settings a grouped collector needs, which are
    easy to get wrong by hand: its "frames" are trajectory groups (``frames_per_batch =
    groups_per_batch`` in all, ``total_frames = total_groups``), each worker collects
    ``groups_per_batch // num_workers`` whole groups (a group never spans workers), the workers'
    batches are concatenated along the group dimension (``cat_results=0``), the policy's
    weights are synced to the workers before every batch (``update_at_each_batch``: the
    batches stay on-policy for the losses' importance ratios), and the weight-sync scheme is
    shut down with the collector (left to interpreter exit it can keep the process alive).

    Worker ``w`` resets its groups from ``seed + w * WORKER_SEED_STRIDE`` and reseeds its copy
    of the policy's noise generator, so the workers never collect the same groups or draw the
    same noise; a run with workers therefore differs from a single-process run with the same
    seed (both are reproducible). ``state_dict`` / ``load_state_dict`` hold every worker's
    state (TorchRL's ``{"worker0": ..., ...}``, each a :class:`GroupedCollector` state), so a run
    resumes exactly. It counts as every group collector does: ``groups_per_batch``,
    ``total_groups``, ``len()``, ``iteration`` (batches yielded), ``frames`` (groups yielded).

    Args:
        create_env_fn: builds one worker's batched env of ``(groups_per_batch // num_workers) *
            group_size`` slots; it must be picklable (the workers are separate processes),
            e.g. a ``functools.partial`` of an importable function.
        policy: the chunk policy (an ``ActionChunkPolicy``) or a single-step TorchRL policy.

    Keyword Args:
        num_workers: worker processes (>= 1).
        groups_per_batch: G, groups per batch over all workers (a multiple of ``num_workers``).
        group_size: K.
        max_steps: the step budget of an episode.
        total_groups: groups to collect in all (a multiple of ``groups_per_batch``), -1 for endless.
        seed: the base seed of the shared resets.
        num_threads: torch threads of this (the training) process; each worker uses one.
        **grouped_kwargs: passed to every worker's :class:`GroupedCollector` (``record_keys``,
            ``episode_reward``, ``trajectory_score``, ...).
        num_groups: deprecated name of ``groups_per_batch``.

    Examples:
        >>> import functools
        >>> import torch
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_tmpo.envs import grouped_env
        >>> from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
        >>> sampler = FlowSampler(ChunkVelocity(4, 1, observation_dim=3), FlowSDE(0.5), event_shape=(4, 1),
        ...                       num_steps=2)
        >>> policy = ActionChunkPolicy(sampler, execute_horizon=2, generator=torch.Generator().manual_seed(0))
        >>> make_env = functools.partial(grouped_env, functools.partial(GymEnv, "Pendulum-v1"), num_groups=1,
        ...                              group_size=2)
        >>> collector = MultiSyncGroupedCollector(make_env, policy, num_workers=2, groups_per_batch=2, group_size=2,
        ...                                       max_steps=4, total_groups=4)
        >>> [batch.batch_size for batch in collector]
        [torch.Size([2]), torch.Size([2])]
        >>> collector.shutdown()
    """

    def __init__(
        self,
        create_env_fn: Callable[[], EnvBase],
        policy,
        *,
        num_workers: int,
        groups_per_batch: int | None = None,
        group_size: int,
        max_steps: int,
        total_groups: int = -1,
        seed: int = 0,
        num_threads: int = 1,
        num_groups: int | None = None,
        **grouped_kwargs,
    ) -> None:
        num_workers = check_integer("num_workers", num_workers, minimum=1)
        groups_per_batch, name = renamed_argument("MultiSyncGroupedCollector", "groups_per_batch", groups_per_batch,
                                                  "num_groups", num_groups)
        if groups_per_batch is None:
            raise TypeError("MultiSyncGroupedCollector needs groups_per_batch (G, the groups per batch, all workers).")
        groups_per_batch = check_integer(name, groups_per_batch, minimum=1)
        if groups_per_batch % num_workers:
            raise ValueError(
                f"{name} ({groups_per_batch!r}) must be a positive multiple of num_workers ({num_workers}): "
                f"each worker collects whole groups, {name} // num_workers of them."
            )
        total_groups = checked_total_groups(total_groups, groups_per_batch, endless=True)
        # Held here to shut it down with the collector (torchrl 0.15 starts a queue thread in
        # its __del__ at interpreter exit, and the process then never exits).
        self._policy_weight_sync = SharedMemWeightSyncScheme(atomic=False)
        worker_collector = functools.partial(
            GroupedCollector, groups_per_batch=groups_per_batch // num_workers, group_size=group_size,
            max_steps=max_steps, seed=seed, **grouped_kwargs,
        )
        super().__init__(
            [create_env_fn] * num_workers, policy, collector_class=worker_collector,
            frames_per_batch=groups_per_batch, total_frames=total_groups, cat_results=0, use_buffers=True,
            update_at_each_batch=True, num_threads=num_threads, num_sub_threads=1,
            weight_sync_schemes={"policy": self._policy_weight_sync},
        )
        self.groups_per_batch, self.total_groups = groups_per_batch, total_groups

    @property
    def frames(self) -> int:
        """Trajectory groups yielded so far, over all workers (TorchRL's frame counter)."""
        return frames_collected(self)

    @property
    def iteration(self) -> int:
        """Batches yielded so far (``frames // groups_per_batch``)."""
        return self.frames // self.groups_per_batch

    def shutdown(self, *args, **kwargs) -> None:
        """Stops the workers and the weight sync (idempotent)."""
        try:
            super().shutdown(*args, **kwargs)
        finally:
            self._policy_weight_sync.shutdown()
