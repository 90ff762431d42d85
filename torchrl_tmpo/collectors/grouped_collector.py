"""GroupedCollector: G groups x K slots of action-chunk rollouts from shared resets.

Work in progress (issue 5): shared resets by per-group seed on TorchRL batched envs
(``SerialEnv`` / ``ParallelEnv``), chunk execution with partial steps, the trajectory-group
output. Env adapters, MultiSync/Ray scale-out and the benchmarks are not built yet.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.utils import step_mdp

from torchrl_tmpo.data.trajectory_groups import independent_groups

__all__ = ["GroupedCollector"]

_EPISODE_REWARDS = ("sum", "terminal")


def _batched_base(env: EnvBase):
    """The SerialEnv/ParallelEnv under any transforms, or None."""
    while not isinstance(env, BatchedEnvBase) and hasattr(env, "base_env"):
        env = env.base_env
    return env if isinstance(env, BatchedEnvBase) else None


class GroupedCollector(Collector):
    """Rollouts of G groups x K slots: each group shares one reset, each slot its own action noise.

    The env is a batched env of ``G * K`` sub-envs (slot ``g * K + k``). Every iteration,
    the K slots of group g are reset with the same seed. The policy (an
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
        create_env_fn: a ``SerialEnv`` / ``ParallelEnv`` (possibly transformed) of ``G * K`` envs.
        policy: an ActionChunkPolicy.

    Keyword Args:
        num_groups, group_size: G and K (K >= 2).
        max_steps: L, the env-step budget of a trajectory.
        episode_reward: ``"sum"`` of step rewards, ``"terminal"`` (last executed step), or a
            callable ``(rewards [N, T_env], mask [N, T_env]) -> [N]``.
        total_groups: groups to collect in all (-1: endless); each iteration yields G.
        seed: base seed of the shared resets (group g of iteration i uses ``seed + i * G + g``).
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
        if _batched_base(create_env_fn) is None:
            raise ValueError(
                f"{type(create_env_fn).__name__} cannot share resets: GroupedCollector needs a SerialEnv or "
                "ParallelEnv (reset with one seed per group through list_of_kwargs)."
            )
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
        self.episode_reward, self.seed = episode_reward, seed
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

    def _increment_frames(self, numel: int) -> None:
        # A batch has G rows (groups); count its G x K trajectories.
        super()._increment_frames(numel * self.group_size)

    def _shared_reset(self) -> TensorDictBase:
        seeds = [self.seed + self._iteration * self.num_groups + g for g in range(self.num_groups)]
        kwargs = [{"seed": seed} for seed in seeds for _ in range(self.group_size)]
        return self.env.reset(list_of_kwargs=kwargs)

    def _episode_reward(self, rewards: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if callable(self.episode_reward):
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
        queries, executed, rewards, reward_mask = [], [], [], []
        while active.any():
            td = policy(td)
            queries.append((td.get(policy.transitions_key).clone(), active.clone()))
            chunk = td.get(policy.action_key)
            prefix = torch.where(active, (self.max_steps - env_steps).clamp(max=horizon), 0)
            taken = torch.zeros(slots, dtype=torch.long)
            for j in range(horizon):
                step_mask = active & (j < prefix)
                if not step_mask.any():
                    break
                td.set("action", chunk[:, j])
                td.set("_step", step_mask)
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
                done = next_td.get("done").reshape(slots)
                rewards.append(next_td.get("reward").reshape(slots))
                reward_mask.append(step_mask)
                taken += step_mask
                env_steps += step_mask
                ended = step_mask & done
                ended_inside |= ended & (j < prefix - 1)
                active &= ~ended
                td = step_mdp(out.exclude("_step"), keep_other=True)
            executed.append(taken)
            active &= env_steps < self.max_steps
        # Pad to the most queries a budget allows, so every batch has the same shape.
        for _ in range(len(queries), self.max_queries):
            queries.append((torch.zeros_like(queries[0][0]), torch.zeros(slots, dtype=torch.bool)))
            executed.append(torch.zeros(slots, dtype=torch.long))
        self._iteration += 1
        out = self._layout(queries, executed, torch.stack(rewards, -1), torch.stack(reward_mask, -1),
                           env_steps, ended_inside)
        if not self.return_same_td:
            return out
        # Multi-process runners read every batch from the first one's (shared) memory.
        if getattr(self, "_shared_out", None) is None:
            self._shared_out = out
        else:
            self._shared_out.update_(out)
        return self._shared_out

    def _layout(self, queries, executed, rewards, reward_mask, env_steps, ended_inside) -> TensorDict:
        groups, size = self.num_groups, self.group_size
        valid = torch.stack([mask for _, mask in queries], -1)  # [N, T]
        transitions = torch.stack([record for record, _ in queries], 1)  # [N, T, n]
        num_queries = valid.sum(-1)
        steps_per_query = transitions.batch_size[-1]
        weight = (valid.float() / num_queries.clamp_min(1).unsqueeze(-1)).unsqueeze(-1).expand(*valid.shape, steps_per_query)
        episode_reward = self._episode_reward(rewards, reward_mask).reshape(groups, size)
        td = independent_groups(
            transitions.reshape(groups, size, -1), episode_reward, weight.reshape(groups, size, -1)
        )
        td.set(("trajectories", "num_queries"), num_queries.reshape(groups, size))
        td.set(("trajectories", "env_steps"), env_steps.reshape(groups, size))
        td.set(("trajectories", "ended_inside_chunk"), ended_inside.reshape(groups, size))
        td.set(("queries", "valid"), valid.reshape(groups, size, -1))
        td.set(("queries", "executed"), torch.stack(executed, -1).reshape(groups, size, -1))
        # One trajectory id per group, the bookkeeping TorchRL's multi-process collectors read.
        first = (self._iteration - 1) * groups
        td.set(("collector", "traj_ids"), torch.arange(first, first + groups))
        return td
