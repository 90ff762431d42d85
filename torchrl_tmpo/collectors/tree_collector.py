"""TreeCollector: one denoising tree per context; its leaves are the group's K trajectories."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from torchrl_tmpo.collectors.schedulers import BranchScheduler
from torchrl_tmpo.data.trajectory_groups import TrajectoryGroupKeys
from torchrl_tmpo.modules.flow_sampler import FlowSampler, condition_batch_size
from torchrl_tmpo.modules.transition_kernels import gaussian_log_prob

__all__ = ["TreeCollector", "tree_nfe"]


def tree_nfe(num_steps: int, branch_levels: Sequence[int], branch_factor: int) -> int:
    """Model evaluations of one tree: at step k every node of the frontier is evaluated once,
    and the frontier holds ``b^(number of branch levels before k)`` nodes.

    Examples:
        >>> tree_nfe(10, [0, 1, 2], 3)  # 1 + 3 + 9 + 27 * 7
        202
        >>> tree_nfe(10, [7, 8, 9], 3)  # 8 + 3 + 9
        20
    """
    levels = sorted(set(branch_levels))
    return sum(branch_factor ** sum(level < k for level in levels) for k in range(num_steps))


def _reward(reward_fn, samples: Tensor) -> Tensor:
    if isinstance(reward_fn, TensorDictModuleBase):
        td = TensorDict({reward_fn.in_keys[0]: samples}, batch_size=samples.shape[:2])
        return reward_fn(td).get(reward_fn.out_keys[0]).reshape(samples.shape[:2])
    return reward_fn(samples)


class TreeCollector:
    """Tree sampling over contexts, with branch levels chosen by a scheduler.

    Each context gets one root noise. At a branch level every frontier node spawns
    ``branch_factor`` children through the sampler's stochastic kernel (one model
    evaluation per parent, independent noise per child); at the other steps it takes
    the deterministic solver step. All frontier nodes of all groups go through the
    model together, in chunks of at most ``max_batch`` rows. The leaves
    (``K = b^levels``) are the group's trajectories; each shared transition is stored
    once (``U = b + b^2 + ... + b^L``) and paths index into them.

    Iterating yields one trajectory-group TensorDict per iteration (see
    :mod:`torchrl_tmpo.data`), with extra entries ``("trajectories", "sample")`` (leaves),
    ``"root_noise"``, ``"branch_levels"`` ``[G, L]``, ``"nfe"`` ``[G]`` (model evaluations
    per tree) and ``"context"`` when there are contexts.

    Args:
        policy: a :class:`~torchrl_tmpo.modules.FlowSampler` (its kernel, solver and grid).
        contexts: ``[N, ...]`` tensor or TensorDict of contexts, or None (unconditional).

    Keyword Args:
        reward_fn: leaves ``[G, K, *event]`` -> ``[G, K]``, or a TensorDictModule reading
            its first in_key and writing its first out_key.
        branch_factor: b.
        scheduler: picks the branch levels each iteration (gets ``progress`` and ``iteration``).
        contexts_per_batch: G per iteration (default: all contexts; required without contexts).
        total_iterations: length of the iteration; progress = iteration / (total - 1).
        max_batch: most rows per model call (default: unbounded).
        generator: for reproducible noise and context order.

    Examples:
        >>> from torchrl_tmpo.collectors import FixedScheduler
        >>> from torchrl_tmpo.modules import FlowSDE, MLPVelocity
        >>> sampler = FlowSampler(MLPVelocity(2, hidden=8), FlowSDE(0.7), event_shape=(2,), num_steps=6)
        >>> collector = TreeCollector(sampler, None, reward_fn=lambda x: x[..., 0], branch_factor=3,
        ...                           scheduler=FixedScheduler([1, 3, 4], 6), contexts_per_batch=2,
        ...                           total_iterations=1)
        >>> td = next(iter(collector))
        >>> td["transitions"].batch_size, td["trajectories", "path_index"].shape, td["nfe"].tolist()
        (torch.Size([2, 39]), torch.Size([2, 27, 3]), [44, 44])
    """

    def __init__(
        self,
        policy: FlowSampler,
        contexts=None,
        *,
        reward_fn: Callable[[Tensor], Tensor] | TensorDictModuleBase,
        branch_factor: int = 3,
        scheduler: BranchScheduler,
        contexts_per_batch: int | None = None,
        total_iterations: int = 1,
        max_batch: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if branch_factor < 2:
            raise ValueError(f"branch_factor must be >= 2 (K = b^levels), got {branch_factor}.")
        if scheduler.num_steps != policy.num_steps:
            raise ValueError(
                f"the scheduler plans {scheduler.num_steps} steps but the policy has {policy.num_steps}."
            )
        if contexts is None and contexts_per_batch is None:
            raise ValueError("without contexts, contexts_per_batch sets the number of trees per iteration.")
        if max_batch is not None and max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}.")
        self.policy, self.contexts, self.reward_fn = policy, contexts, reward_fn
        self.branch_factor, self.scheduler = branch_factor, scheduler
        self.contexts_per_batch = contexts_per_batch
        self.total_iterations, self.max_batch = total_iterations, max_batch
        self.generator = generator
        self.keys = TrajectoryGroupKeys()

    def __len__(self) -> int:
        return self.total_iterations

    def __iter__(self) -> Iterator[TensorDict]:
        for iteration in range(self.total_iterations):
            progress = iteration / max(self.total_iterations - 1, 1)
            levels = self.scheduler(progress=progress, iteration=iteration)
            yield self.expand(self._context_batch(), levels)

    def _context_batch(self):
        if self.contexts is None:
            return None
        size = condition_batch_size(self.contexts, None)
        if self.contexts_per_batch is None or self.contexts_per_batch >= size:
            return self.contexts
        index = torch.randperm(size, generator=self.generator)[: self.contexts_per_batch]
        return self.contexts[index]

    def _moments(self, x: Tensor, t: Tensor, t_next: Tensor, cond, stochastic: bool):
        """Step moments of ``[N, *event]`` rows, at most ``max_batch`` rows per model call."""
        chunk = self.max_batch or x.shape[0]
        means, stds = [], []
        for start in range(0, x.shape[0], chunk):
            rows = slice(start, start + chunk)
            mean, std = self.policy.step_moments(
                x[rows], t[rows], t_next[rows], None if cond is None else cond[rows], stochastic=stochastic
            )
            means.append(mean)
            stds.append(std.expand_as(mean))
        return torch.cat(means), torch.cat(stds)

    @torch.no_grad()
    def expand(self, cond=None, branch_levels: Sequence[int] = (), *, num_groups: int | None = None) -> TensorDict:
        """Grows one tree per context with the given branch levels; returns the group layout."""
        policy, b = self.policy, self.branch_factor
        levels = sorted(set(branch_levels))
        if not levels or levels[0] < 0 or levels[-1] >= policy.num_steps:
            raise ValueError(f"branch levels must be non-empty and lie in [0, {policy.num_steps}), got {levels}.")
        if cond is None and num_groups is None:
            num_groups = self.contexts_per_batch
        num_groups = condition_batch_size(cond, num_groups)
        event_shape, device = policy.event_shape, policy.times.device
        root = torch.randn((num_groups, *event_shape), generator=self.generator, device=device)
        frontier = root.unsqueeze(1)  # [G, n, *event]
        records, nfe = [], 0
        for k in range(policy.num_steps):
            nodes = frontier.shape[1]
            flat = frontier.reshape(num_groups * nodes, *event_shape)
            t = policy.times[k].expand(flat.shape[0])
            t_next = policy.times[k + 1].expand(flat.shape[0])
            flat_cond = None if cond is None else _repeat_rows(cond, nodes)
            branching = k in levels
            mean, std = self._moments(flat, t, t_next, flat_cond, stochastic=branching)
            nfe += flat.shape[0]
            if not branching:
                frontier = mean.reshape(num_groups, nodes, *event_shape)
                continue
            # b children per parent: one model evaluation, b independent noises.
            children = b * flat.shape[0]
            mean, std = (_repeat_rows(value, b) for value in (mean, std))
            noise = torch.randn(mean.shape, generator=self.generator, device=device)
            x_next = mean + std * noise
            step = {
                "x": _repeat_rows(flat, b), "x_next": x_next,
                "t": policy.times[k].expand(children), "t_next": policy.times[k + 1].expand(children),
                "step": torch.full((children,), k, dtype=torch.long, device=device),
                "log_prob": gaussian_log_prob(x_next, mean, std, len(event_shape), policy.reduction),
            }
            if cond is not None:
                step["cond"] = _repeat_rows(flat_cond, b)
            records.append(TensorDict(step, batch_size=[children]).reshape(num_groups, nodes * b))
            frontier = x_next.reshape(num_groups, nodes * b, *event_shape)
        return self._layout(records, frontier, root, cond, levels, nfe // num_groups)

    def _layout(self, records, leaves, root, cond, levels, nfe_per_tree) -> TensorDict:
        b, depth = self.branch_factor, len(levels)
        num_groups, group_size = leaves.shape[:2]
        transitions = torch.cat(records, dim=1)  # level by level: b, b^2, ..., b^L entries
        leaf = torch.arange(group_size, device=leaves.device)
        offsets = [sum(b**j for j in range(1, level + 1)) for level in range(depth)]
        path_index = torch.stack(
            [offsets[level] + leaf // b ** (depth - level - 1) for level in range(depth)], dim=-1
        ).expand(num_groups, group_size, depth)
        keys = self.keys
        td = TensorDict(batch_size=[num_groups], device=leaves.device)
        td.set(keys.transitions, transitions)
        td.set(keys.episode_reward, _reward(self.reward_fn, leaves))
        td.set(keys.path_index, path_index.clone())
        td.set(keys.path_weight, torch.ones(num_groups, group_size, depth, device=leaves.device))
        td.set(("trajectories", "sample"), leaves)
        td.set("root_noise", root)
        td.set("branch_levels", torch.tensor(levels, device=leaves.device).expand(num_groups, depth).clone())
        td.set("nfe", torch.full((num_groups,), nfe_per_tree, device=leaves.device))
        if cond is not None:
            td.set("context", cond)
        return td


def _repeat_rows(value, repeats: int):
    """Repeats each row ``repeats`` times in place (``[a, b] -> [a, a, b, b]``); tensors or TensorDicts."""
    if isinstance(value, TensorDictBase):
        index = torch.arange(value.batch_size[0]).repeat_interleave(repeats)
        return value[index]
    return value.repeat_interleave(repeats, dim=0)
