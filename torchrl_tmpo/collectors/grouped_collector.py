"""GroupedCollector: G groups x K slots of action-chunk rollouts from shared resets."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.batched_envs import BatchedEnvBase

from torchrl_tmpo.data.trajectory_groups import independent_groups

__all__ = ["GroupedCollector"]

_EPISODE_REWARDS = ("sum", "terminal")
PARTIAL_STEP_KEY = "_step"  # TorchRL's partial-step mask
STEP_REWARD_KEY = "reward"  # the compacted per-step rewards inside the recorded steps
DONE_NAME = "done"  # the last element of the env's done key that is the union of terminated/truncated
WORKER_SEED_STRIDE = 10_000_019  # a prime: worker w's reset seeds start w strides away


def _group_seed_source(env: EnvBase) -> tuple[str, NestedKey | None] | None:
    """How the env under any transforms shares resets.

    ``("list_of_kwargs", None)`` for a SerialEnv/ParallelEnv, ``("group_seed", key)`` for an env
    with a ``group_seed_key``, None when it cannot.
    """
    while True:
        if isinstance(env, BatchedEnvBase):
            return "list_of_kwargs", None
        if getattr(env, "group_seed_key", None) is not None:
            return "group_seed", env.group_seed_key
        if not hasattr(env, "base_env"):
            return None
        env = env.base_env


class GroupedCollector(Collector):
    """Rollouts of G groups x K slots: each group shares one reset, each slot its own action noise.

    The env has batch ``[G * K]`` (slot ``g * K + k``). Every iteration, the K slots of
    group g are reset with the same seed: through ``list_of_kwargs`` on a ``SerialEnv`` /
    ``ParallelEnv``, or through the reset entry named by the env's ``group_seed_key``
    (natively batched envs such as :class:`~torchrl_tmpo.envs.WallDetourEnv` and the adapters
    of :mod:`torchrl_tmpo.envs`, which may clone a simulator state instead of re-seeding). The policy (an
    :class:`~torchrl_tmpo.modules.ActionChunkPolicy`) is queried, the first ``H'`` actions
    of its chunk are executed one env step at a time (fewer when the episode ends inside the
    chunk or the step budget ``max_steps`` runs out), then it re-observes. A finished slot
    waits (partial steps) until its group is done.

    Yields one trajectory-group TensorDict (batch ``[G]``, :mod:`torchrl_tmpo.data`) per
    iteration, padded to ``T = ceil(max_steps / H')`` queries so that every batch has the same
    shape: each trajectory's transitions are its T_i queries' sampler transitions, with
    ``path_weight = 1 / T_i`` (the paper's length-normalized chunk score), plus
    ``("trajectories", "num_queries" | "env_steps" | "ended_inside_chunk")`` ``[G, K]`` and the
    per-query data ``("queries", "valid" | "executed")`` ``[G, K, T]``.

    Args:
        create_env_fn: a ``SerialEnv`` / ``ParallelEnv`` of ``G * K`` envs, or an env with a
            ``group_seed_key`` and batch ``[G * K]`` (possibly transformed), or a factory of one.
        policy: an ActionChunkPolicy.

    Keyword Args:
        num_groups, group_size: G and K (K >= 2).
        max_steps: L, the env-step budget of a trajectory.
        episode_reward: ``"sum"`` of step rewards, ``"terminal"`` (last executed step), or a
            callable ``(rewards [N, L], mask [N, L]) -> [N]``, or, when ``record_keys`` are set,
            ``(rewards, mask, steps) -> [N]`` where ``steps`` is the TensorDict ``[N, L]`` of the
            recorded entries (e.g. :class:`~torchrl_tmpo.collectors.SuccessEfficiencyReward`).
            Step ``l`` of a row is that slot's l-th executed step; ``mask`` marks executed steps.
        record_keys: entries of the env's ``"next"`` data to keep per executed step, written to
            ``("steps", key)`` ``[G, K, L]`` (with ``("steps", "valid")``) and their value at
            the last executed step to ``("trajectories", key)`` ``[G, K, ...]`` (e.g.
            ``"success"``, a route label for evaluation, positions for plots).
        total_groups: groups to collect in all (-1: endless); each iteration yields G.
        seed: base seed of the shared resets: group g of iteration i uses ``seed + i * G + g``,
            plus ``worker_idx * WORKER_SEED_STRIDE`` when a multi-process runner (TorchRL's
            ``MultiSyncCollector`` or ``RayCollector``) passes its ``worker_idx``, so that
            workers never collect the same groups. ``set_seed`` changes it.
        **kwargs: passed to TorchRL's ``Collector``.

    Examples:
        >>> from torchrl.envs import GymEnv, SerialEnv
        >>> from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
        >>> sampler = FlowSampler(ChunkVelocity(4, 1, observation_dim=3), FlowSDE(0.5), event_shape=(4, 1),
        ...                       num_steps=2)
        >>> policy = ActionChunkPolicy(sampler, execute_horizon=2)
        >>> collector = GroupedCollector(SerialEnv(4, lambda: GymEnv("Pendulum-v1")), policy, num_groups=2,
        ...                              group_size=2, max_steps=5, total_groups=2)
        >>> td = next(iter(collector))
        >>> td["trajectories", "env_steps"].tolist(), td["trajectories", "num_queries"].tolist()
        ([[5, 5], [5, 5]], [[3, 3], [3, 3]])
        >>> collector.shutdown()
    """

    def __init__(
        self,
        create_env_fn: EnvBase,
        policy,
        *,
        num_groups: int,
        group_size: int,
        max_steps: int,
        episode_reward: str | Callable = "sum",
        total_groups: int = -1,
        seed: int = 0,
        record_keys: Sequence[NestedKey] = (),
        **kwargs,
    ) -> None:
        if group_size < 2:
            raise ValueError(f"group_size must be >= 2 (a group compares K trajectories), got {group_size}.")
        if not isinstance(create_env_fn, EnvBase):  # a factory, e.g. from MultiSyncCollector's workers
            create_env_fn = create_env_fn(**(kwargs.pop("create_env_kwargs", None) or {}))
        # Set by MultiCollector for every collector_class; the grouped batch size is fixed by G x K.
        for name in ("frames_per_batch", "total_frames", "use_buffers"):
            kwargs.pop(name, None)
        if not callable(episode_reward) and episode_reward not in _EPISODE_REWARDS:
            raise ValueError(f"episode_reward must be one of {_EPISODE_REWARDS} or a callable, got {episode_reward!r}.")
        source = _group_seed_source(create_env_fn)
        if source is None:
            raise ValueError(
                f"{type(create_env_fn).__name__} cannot share resets: GroupedCollector needs a SerialEnv or "
                "ParallelEnv (reset with one seed per group through list_of_kwargs) or an env with a "
                "`group_seed_key` (see torchrl_tmpo.envs.shared_reset)."
            )
        self._reset_mode, self._group_seed_key = source
        slots = num_groups * group_size
        if tuple(create_env_fn.batch_size) != (slots,):
            raise ValueError(
                f"the env batch is {tuple(create_env_fn.batch_size)} but G x K = {num_groups} x {group_size} "
                f"needs ({slots},)."
            )
        kwargs.setdefault("auto_register_policy_transforms", False)  # the chunk policy needs no env transform
        total_frames = total_groups * group_size if total_groups > 0 else -1  # frames count env slots
        super().__init__(create_env_fn, policy, frames_per_batch=slots, total_frames=total_frames,
                         use_buffers=False, **kwargs)
        self.num_groups, self.group_size, self.max_steps = num_groups, group_size, max_steps
        self.episode_reward = episode_reward
        self.seed = seed + (self.worker_idx or 0) * WORKER_SEED_STRIDE
        self.record_keys = list(record_keys)
        # MultiCollector workers may get the policy through policy_factory: use the built one.
        self.chunk_policy = policy if policy is not None else self.policy
        self.max_queries = -(-max_steps // getattr(self.chunk_policy, "execute_horizon", 1))
        if self.return_same_td:
            # Multi-process runners share the first batch's memory and then only signal: every
            # batch is written in place into it (fixed shapes, see max_queries).
            self._use_buffers, self._final_rollout = True, TensorDict()
        if not hasattr(self.chunk_policy, "execute_horizon"):
            raise TypeError(
                f"GroupedCollector needs an ActionChunkPolicy, got {type(self.chunk_policy).__name__}."
            )
        self._iteration = 0
        # The env's "done" (it also lists "terminated" / "truncated"; "done" is their union).
        dones = [key for key in self.env.done_keys if (key if isinstance(key, str) else key[-1]) == DONE_NAME]
        self._done_key = dones[0] if dones else self.env.done_keys[0]

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Sets the base seed of the shared resets (and the env's); returns the next free seed."""
        self.seed = seed + (self.worker_idx or 0) * WORKER_SEED_STRIDE
        super().set_seed(seed, static_seed=static_seed)
        return seed + WORKER_SEED_STRIDE

    def _increment_frames(self, numel: int) -> None:
        # A batch has G rows (groups); count its G x K trajectories.
        super()._increment_frames(numel * self.group_size)

    def _shared_reset(self) -> TensorDictBase:
        seeds = [self.seed + self._iteration * self.num_groups + g for g in range(self.num_groups)]
        slot_seeds = [seed for seed in seeds for _ in range(self.group_size)]
        if self._reset_mode == "group_seed":
            request = TensorDict({self._group_seed_key: torch.tensor(slot_seeds)}, batch_size=self.env.batch_size)
            return self.env.reset(request)
        return self.env.reset(list_of_kwargs=[{"seed": seed} for seed in slot_seeds])

    def _episode_reward(self, rewards: torch.Tensor, mask: torch.Tensor, steps: TensorDictBase) -> torch.Tensor:
        if callable(self.episode_reward):
            if self.record_keys:
                return self.episode_reward(rewards, mask, steps)
            return self.episode_reward(rewards, mask)
        if self.episode_reward == "sum":
            return (rewards * mask).sum(-1)
        last = (mask.long().cumsum(-1) == mask.sum(-1, keepdim=True)) & mask
        return (rewards * last).sum(-1)

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        policy = self.chunk_policy
        slots, horizon = self.num_groups * self.group_size, policy.execute_horizon
        td = self._shared_reset()
        active = torch.ones(slots, dtype=torch.bool)
        env_steps = torch.zeros(slots, dtype=torch.long)
        ended_inside = torch.zeros(slots, dtype=torch.bool)
        queries, executed, rewards, reward_mask, records = [], [], [], [], []
        while active.any():
            td = policy(td)
            queries.append((td.get(policy.transitions_key).clone(), active.clone()))
            chunk = td.get(policy.action_key)
            if chunk.shape[1] < horizon:
                raise ValueError(
                    f"the policy wrote a chunk of {chunk.shape[1]} actions at {policy.action_key!r} (shape "
                    f"{tuple(chunk.shape)}) but execute_horizon H'={horizon}: the chunk must hold >= H' actions."
                )
            prefix = torch.where(active, (self.max_steps - env_steps).clamp(max=horizon), 0)
            taken = torch.zeros(slots, dtype=torch.long)
            for j in range(horizon):
                step_mask = active & (j < prefix)
                if not step_mask.any():
                    break
                td.set(self.env.action_key, chunk[:, j])
                td.set(PARTIAL_STEP_KEY, step_mask)
                try:
                    out = self.env.step(td)
                except Exception:
                    # Leave no worker process behind (a ParallelEnv's other workers are alive);
                    # closing complains about the failed worker: the step's error is the one to report.
                    try:
                        self.env.close(raise_if_closed=False)
                    except Exception:
                        pass
                    self.shutdown(raise_on_error=False)
                    raise
                next_td = out.get("next")
                done = next_td.get(self._done_key).reshape(slots)
                rewards.append(next_td.get(self.env.reward_key).reshape(slots))
                reward_mask.append(step_mask)
                if self.record_keys:
                    if not records:  # the env's outputs do not change during a rollout: check once
                        self._check_record_keys(next_td)
                    records.append(next_td.select(*self.record_keys).reshape(slots).clone())
                taken += step_mask
                env_steps += step_mask
                ended = step_mask & done
                ended_inside |= ended & (j < prefix - 1)
                active &= ~ended
                # The next root is the step's "next" (fresh every step, so safe to write into): it
                # holds the observations the policy reads; ~15% cheaper per step than step_mdp.
                td = next_td
            executed.append(taken)
            active &= env_steps < self.max_steps
        # Pad to the most queries a budget allows, so every batch has the same shape.
        for _ in range(len(queries), self.max_queries):
            # A copy of a real query (valid times for the kernels), masked out by weight 0.
            queries.append((queries[0][0].clone(), torch.zeros(slots, dtype=torch.bool)))
            executed.append(torch.zeros(slots, dtype=torch.long))
        self._iteration += 1
        steps = self._compact_steps(torch.stack(reward_mask, -1), torch.stack(rewards, -1), records)
        out = self._layout(queries, executed, steps, env_steps, ended_inside)
        if not self.return_same_td:
            return out
        # Multi-process runners read every batch from the first one's (shared) memory.
        if getattr(self, "_shared_out", None) is None:
            self._shared_out = out
        else:
            self._shared_out.update_(out)
        return self._shared_out

    def _check_record_keys(self, next_td: TensorDictBase) -> None:
        missing = [key for key in self.record_keys if key not in next_td.keys(True)]
        if missing:
            raise KeyError(
                f"record_keys {missing} are not in the env's step output; it has {sorted(map(str, next_td.keys(True, True)))}."
            )

    def _compact_steps(self, mask: torch.Tensor, rewards: torch.Tensor, records: list) -> TensorDict:
        """Per-slot executed steps [N, L]: env calls where a slot waited are squeezed out."""
        slots = mask.shape[0]
        position = torch.where(mask, mask.long().cumsum(-1) - 1, self.max_steps)  # waits go to a dropped column
        steps = TensorDict({STEP_REWARD_KEY: rewards}, batch_size=mask.shape)
        if records:
            steps.update(torch.stack(records, 1))
        compact = steps.new_zeros(slots, self.max_steps + 1)
        rows = torch.arange(slots).unsqueeze(-1).expand_as(position)
        compact[rows.reshape(-1), position.reshape(-1)] = steps.reshape(-1)
        compact = compact[:, : self.max_steps]
        compact.set("valid", torch.arange(self.max_steps) < mask.sum(-1, keepdim=True))
        return compact

    def _layout(self, queries, executed, steps, env_steps, ended_inside) -> TensorDict:
        groups, size = self.num_groups, self.group_size
        valid = torch.stack([mask for _, mask in queries], -1)  # [N, T]
        transitions = torch.stack([record for record, _ in queries], 1)  # [N, T, n]
        num_queries = valid.sum(-1)
        steps_per_query = transitions.batch_size[-1]
        weight = (valid.float() / num_queries.clamp_min(1).unsqueeze(-1)).unsqueeze(-1).expand(*valid.shape, steps_per_query)
        valid_steps = steps.get("valid")
        episode_reward = self._episode_reward(steps.get(STEP_REWARD_KEY), valid_steps, steps.select(*self.record_keys))
        episode_reward = episode_reward.reshape(groups, size)
        td = independent_groups(
            transitions.reshape(groups, size, -1), episode_reward, weight.reshape(groups, size, -1)
        )
        td.set(("trajectories", "num_queries"), num_queries.reshape(groups, size))
        td.set(("trajectories", "env_steps"), env_steps.reshape(groups, size))
        td.set(("trajectories", "ended_inside_chunk"), ended_inside.reshape(groups, size))
        td.set(("queries", "valid"), valid.reshape(groups, size, -1))
        td.set(("queries", "executed"), torch.stack(executed, -1).reshape(groups, size, -1))
        if self.record_keys:
            last = (env_steps - 1).clamp_min(0)
            recorded = steps.select(*self.record_keys, "valid")
            td.set("steps", recorded.reshape(groups, size, -1))
            final = recorded.exclude("valid")[torch.arange(len(last)), last]
            for key, value in final.items(True, True):
                td.set(("trajectories",) + ((key,) if isinstance(key, str) else key), value.reshape(groups, size, *value.shape[1:]))
        # One trajectory id per group, the bookkeeping TorchRL's multi-process collectors read.
        first = (self._iteration - 1) * groups
        td.set(("collector", "traj_ids"), torch.arange(first, first + groups))
        return td
