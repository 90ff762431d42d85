"""TreeCollector: one denoising tree per context; its leaves are the group's K trajectories."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from torchrl_tmpo.collectors.schedulers import BranchScheduler, validated_branch_levels
from torchrl_tmpo.data.trajectory_groups import LOG_PROB_REDUCTION_CODES, TrajectoryGroupKeys
from torchrl_tmpo.modules.flow_sampler import (
    FlowSampler,
    check_step_moments,
    checked_integer,
    condition_batch_size,
)
from torchrl_tmpo.modules.transition_kernels import gaussian_log_prob

__all__ = ["TreeCollector", "tree_nfe"]


def _checked_branch_factor(branch_factor) -> int:
    branch_factor = checked_integer("branch_factor", branch_factor)
    if branch_factor < 2:
        raise ValueError(f"branch_factor must be >= 2 (K = b^levels), got {branch_factor}.")
    return branch_factor


def tree_nfe(num_steps: int, branch_levels: Sequence[int], branch_factor: int) -> int:
    """Model evaluations of one tree: at step k every node of the frontier is evaluated once,
    and the frontier holds ``b^(number of branch levels before k)`` nodes.

    ``branch_levels`` must be distinct integers in ``[0, num_steps)`` (as in
    :meth:`TreeCollector.expand`: repeated levels are refused, not merged).

    Examples:
        >>> tree_nfe(10, [0, 1, 2], 3)  # 1 + 3 + 9 + 27 * 7
        202
        >>> tree_nfe(10, [7, 8, 9], 3)  # 8 + 3 + 9
        20
    """
    num_steps = checked_integer("num_steps", num_steps, minimum=1)
    branch_factor = _checked_branch_factor(branch_factor)
    levels = validated_branch_levels(branch_levels, num_steps, name="branch_levels")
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
    per tree) and ``"context"`` when there are contexts. Each transition record
    (batch ``[G, U]``) holds::

        "x", "x_next"          [G, U, *event]   parent state / child state
        "t", "t_next"          [G, U]           times of the branching step
        "step"                 [G, U] long      index of the step in the grid
        "cond"                 [G, U, ...]      the context (if any)
        "log_prob"             [G, U]           log-density at sampling time (policy.reduction)
        "log_prob_reduction"   [G, U] int8      its code (LOG_PROB_REDUCTION_CODES)

    Noise (root and children) comes from ``generator`` and is drawn on the generator's
    device in the policy's dtype (the dtype of ``policy.times``), then moved to the
    policy's device: the same seed gives the same noise on every device.

    Iteration resumes where it stopped: ``iteration`` counts the batches produced so
    far, a new ``iter(collector)`` continues from it, and the collector is exhausted
    once ``iteration == total_iterations``. ``state_dict()`` / ``load_state_dict()``
    save and restore the counter, the noise generator and the scheduler, so a
    restored collector produces bitwise the batches an uninterrupted run would (on CPU).

    Args:
        policy: a :class:`~torchrl_tmpo.modules.FlowSampler` (its kernel, solver and grid).
        contexts: ``[N, ...]`` tensor or TensorDict of contexts, or None (unconditional).

    Keyword Args:
        reward_fn: leaves ``[G, K, *event]`` -> ``[G, K]``, or a TensorDictModule reading
            its first in_key and writing its first out_key.
        branch_factor: b, an integer >= 2.
        scheduler: picks the branch levels each iteration (gets ``progress`` and ``iteration``);
            every answer must be distinct integers in ``[0, num_steps)``.
        contexts_per_batch: G per iteration (default: all contexts; required without contexts).
        total_iterations: length of the iteration; progress = iteration / (total - 1).
        max_batch: most rows per model call, an integer >= 1 (default: unbounded).
        generator: a ``torch.Generator`` for the noise and the context order; the collector
            uses (and advances) this very object. Give either ``generator`` or ``seed``.
        seed: seeds the collector's own CPU generator. With neither ``generator`` nor
            ``seed``, the own generator is seeded from torch's global RNG (so
            ``torch.manual_seed`` still makes a run reproducible).

    Raises:
        TypeError: if ``branch_factor``, ``max_batch``, ``contexts_per_batch``,
            ``total_iterations`` or ``seed`` is not an integer, or ``generator`` is not a
            ``torch.Generator``.
        ValueError: if one of them is out of range, or the scheduler plans another number
            of steps than the policy.

    Examples:
        >>> from torchrl_tmpo.collectors import FixedScheduler
        >>> from torchrl_tmpo.modules import FlowSDE, MLPVelocity
        >>> sampler = FlowSampler(MLPVelocity(2, hidden=8), FlowSDE(0.7), event_shape=(2,), num_steps=6)
        >>> collector = TreeCollector(sampler, None, reward_fn=lambda x: x[..., 0], branch_factor=3,
        ...                           scheduler=FixedScheduler([1, 3, 4], 6), contexts_per_batch=2,
        ...                           total_iterations=2, seed=0)
        >>> td = next(iter(collector))
        >>> td["transitions"].batch_size, td["trajectories", "path_index"].shape, td["nfe"].tolist()
        (torch.Size([2, 39]), torch.Size([2, 27, 3]), [44, 44])
        >>> state = collector.state_dict()  # after one batch: resume from iteration 1
        >>> state["iteration"], len(list(collector)), collector.iteration
        (1, 1, 2)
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
        seed: int | None = None,
    ) -> None:
        branch_factor = _checked_branch_factor(branch_factor)
        if scheduler.num_steps != policy.num_steps:
            raise ValueError(
                f"the scheduler plans {scheduler.num_steps} steps but the policy has {policy.num_steps}."
            )
        if contexts is None and contexts_per_batch is None:
            raise ValueError("without contexts, contexts_per_batch sets the number of trees per iteration.")
        if contexts_per_batch is not None:
            contexts_per_batch = checked_integer("contexts_per_batch", contexts_per_batch, minimum=1)
        if max_batch is not None:
            max_batch = checked_integer("max_batch", max_batch, minimum=1)
        total_iterations = checked_integer("total_iterations", total_iterations, minimum=1)
        if generator is not None and seed is not None:
            raise ValueError("give either generator= or seed=, not both (seed= seeds the collector's own generator).")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}.")
        self.policy, self.contexts, self.reward_fn = policy, contexts, reward_fn
        self.branch_factor, self.scheduler = branch_factor, scheduler
        self.contexts_per_batch = contexts_per_batch
        self.total_iterations, self.max_batch = total_iterations, max_batch
        # Always own a generator (unless one is given) so that state_dict captures every random
        # draw; torch's global RNG would be shared with, and advanced by, everything else.
        self.generator = generator if generator is not None else torch.Generator()
        if generator is None:
            if seed is None:
                seed = int(torch.randint(0, 2**62, (), dtype=torch.long))  # reproducible under torch.manual_seed
            self.set_seed(seed)
        self.iteration = 0
        self.keys = TrajectoryGroupKeys()

    def set_seed(self, seed: int) -> None:
        """Reseeds the noise / context-order generator (``generator.manual_seed(seed)``).

        The scheduler keeps its own seed, and ``iteration`` is unchanged.

        Raises:
            TypeError: if ``seed`` is not an integer.
        """
        self.generator.manual_seed(checked_integer("seed", seed))

    def state_dict(self) -> dict:
        """Everything a restart needs to continue the same random stream, as plain data and tensors.

        Returns:
            ``{"iteration": int, "generator": ByteTensor, "scheduler": dict}``: the number of
            batches produced so far, ``generator.get_state()`` and ``scheduler.state_dict()``
            (``{}`` for a scheduler without one). ``torch.save`` it and load it back with
            ``torch.load(path, weights_only=True)``. The policy's weights are not included.
        """
        scheduler_state = self.scheduler.state_dict() if hasattr(self.scheduler, "state_dict") else {}
        return {"iteration": self.iteration, "generator": self.generator.get_state(), "scheduler": scheduler_state}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`: the next batch is the one the saved collector would have produced.

        Raises:
            KeyError: if ``state`` lacks ``"iteration"``, ``"generator"`` or ``"scheduler"``.
            TypeError: if ``state["iteration"]`` is not an integer or ``state["generator"]``
                not a uint8 tensor.
            ValueError: if ``state["iteration"]`` is outside ``[0, total_iterations]``.
        """
        missing = [key for key in ("iteration", "generator", "scheduler") if key not in state]
        if missing:
            raise KeyError(f"TreeCollector state is missing {missing}; it has {sorted(state)}.")
        iteration = checked_integer('state["iteration"]', state["iteration"], minimum=0)
        if iteration > self.total_iterations:
            raise ValueError(
                f'state["iteration"]={iteration} exceeds total_iterations={self.total_iterations}.'
            )
        generator_state = state["generator"]
        if not isinstance(generator_state, Tensor) or generator_state.dtype != torch.uint8:
            raise TypeError(
                f'state["generator"] must be a uint8 tensor (generator.get_state()), got {generator_state!r}.'
            )
        self.generator.set_state(generator_state)
        if state["scheduler"] and hasattr(self.scheduler, "load_state_dict"):
            self.scheduler.load_state_dict(state["scheduler"])
        self.iteration = iteration

    def __len__(self) -> int:
        return self.total_iterations

    def __iter__(self) -> Iterator[TensorDict]:
        while self.iteration < self.total_iterations:
            iteration = self.iteration
            progress = iteration / max(self.total_iterations - 1, 1)
            levels = self._scheduled_levels(progress=progress, iteration=iteration)
            batch = self.expand(self._context_batch(), levels)
            # Counted before the yield: a state_dict taken while the caller holds this batch
            # must resume with the next one.
            self.iteration = iteration + 1
            yield batch

    def _scheduled_levels(self, progress: float, iteration: int) -> list[int]:
        """The scheduler's branch levels for an iteration, checked (sorted, distinct, in range).

        Raises:
            TypeError / ValueError: naming the scheduler class and the levels it returned.
        """
        levels = self.scheduler(progress=progress, iteration=iteration)
        name = f"branch levels returned by {type(self.scheduler).__name__} at iteration {iteration}"
        return validated_branch_levels(levels, self.policy.num_steps, name=name)

    def _randn(self, shape: tuple[int, ...]) -> Tensor:
        """Standard-normal noise from ``generator`` in the policy's dtype, on the policy's device."""
        times = self.policy.times
        noise = torch.randn(shape, generator=self.generator, dtype=times.dtype, device=self.generator.device)
        return noise.to(times.device)

    def _context_batch(self):
        if self.contexts is None:
            return None
        size = condition_batch_size(self.contexts, None)
        if self.contexts_per_batch is None or self.contexts_per_batch >= size:
            return self.contexts
        index = torch.randperm(size, generator=self.generator, device=self.generator.device)[: self.contexts_per_batch]
        if self.contexts.device is not None:  # a TensorDict may have no device
            index = index.to(self.contexts.device)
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
        """Grows one tree per context with the given branch levels; returns the group layout.

        Args:
            cond: ``[G, ...]`` contexts (or None).
            branch_levels: distinct integer steps in ``[0, num_steps)``, in any order
                (repeated levels are refused: they would silently shrink K).
            num_groups: G without contexts (default: ``contexts_per_batch``).

        Raises:
            TypeError / ValueError: on bad ``branch_levels`` or ``num_groups``; ValueError if
                a step has a non-finite mean, or a branching step a non-finite or zero std
                (the message gives the step and its times).
        """
        policy, b = self.policy, self.branch_factor
        levels = validated_branch_levels(branch_levels, policy.num_steps, name="branch_levels")
        if cond is None and num_groups is None:
            num_groups = self.contexts_per_batch
        if num_groups is not None:
            num_groups = checked_integer("num_groups", num_groups, minimum=1)
        num_groups = condition_batch_size(cond, num_groups)
        event_shape, device = policy.event_shape, policy.times.device
        reduction_code = LOG_PROB_REDUCTION_CODES[policy.reduction]
        root = self._randn((num_groups, *event_shape))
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
            kernel_name = type(policy.kernel if branching else policy.solver).__name__
            check_step_moments(k, policy.times[k], policy.times[k + 1], mean, std if branching else None,
                               kernel_name)
            nfe += flat.shape[0]
            if not branching:
                frontier = mean.reshape(num_groups, nodes, *event_shape)
                continue
            # b children per parent: one model evaluation, b independent noises.
            children = b * flat.shape[0]
            mean, std = (_repeat_rows(value, b) for value in (mean, std))
            noise = self._randn(tuple(mean.shape))
            x_next = mean + std * noise
            step = {
                "x": _repeat_rows(flat, b), "x_next": x_next,
                "t": policy.times[k].expand(children), "t_next": policy.times[k + 1].expand(children),
                "step": torch.full((children,), k, dtype=torch.long, device=device),
                "log_prob": gaussian_log_prob(x_next, mean, std, len(event_shape), policy.reduction),
                "log_prob_reduction": torch.full((children,), reduction_code, dtype=torch.int8, device=device),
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
        td.set(keys.path_weight, torch.ones(num_groups, group_size, depth, dtype=leaves.dtype, device=leaves.device))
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
