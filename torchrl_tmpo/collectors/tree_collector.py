"""TreeCollector: one denoising tree per context; its leaves are the group's K trajectories."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torch import Tensor

from torchrl_tmpo.checks import check_integer
from torchrl_tmpo.collectors.group_collector_base import GroupCollectorBase, RewardFn, call_reward, renamed_argument
from torchrl_tmpo.collectors.schedulers import BranchScheduler, validated_branch_levels
from torchrl_tmpo.data.keys import CollectorKeys
from torchrl_tmpo.modules.flow_sampler import (
    FlowSampler,
    MomentGuard,
    condition_batch_size,
    repeat_rows,
)

__all__ = ["TreeCollector", "tree_nfe"]


def _checked_branch_factor(branch_factor) -> int:
    branch_factor = check_integer("branch_factor", branch_factor)
    if branch_factor < 2:
        raise ValueError(f"branch_factor must be an integer >= 2 (K = b^levels), got {branch_factor}.")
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
    num_steps = check_integer("num_steps", num_steps, minimum=1)
    branch_factor = _checked_branch_factor(branch_factor)
    levels = validated_branch_levels(branch_levels, num_steps, name="branch_levels")
    return sum(branch_factor ** sum(level < k for level in levels) for k in range(num_steps))


class TreeCollector(GroupCollectorBase):
    """Tree sampling over contexts, with branch levels chosen by a scheduler.

    Each context gets one root noise. At a branch level every frontier node spawns
    ``branch_factor`` children through the sampler's stochastic kernel (one model
    evaluation per parent, independent noise per child); at the other steps it takes
    the deterministic solver step. All frontier nodes of all groups go through the
    model together, in chunks of at most ``max_batch`` rows. The leaves
    (``K = b^levels``) are the group's trajectories; each shared transition is stored
    once (``U = b + b^2 + ... + b^L``) and paths index into them.

    The tree only manages the frontier: every step of every node is one
    :meth:`FlowSampler.step <torchrl_tmpo.modules.FlowSampler.step>` (the sampler's own step,
    with ``num_children = b`` at a branch level), so a leaf is exactly what the sampler
    produces with the same noises, and the records are the sampler's (under its ``keys``).
    The moment checks of a tree are read back once, after its last step.

    Iterating yields one trajectory-group TensorDict per iteration (see
    :mod:`torchrl_tmpo.data`), under ``keys`` (:class:`~torchrl_tmpo.data.CollectorKeys`), with
    extra entries ``sample`` (``("trajectories", "sample")``, the leaves), ``root_noise``,
    ``branch_levels`` ``[G, L]``, ``nfe`` ``[G]`` (model evaluations per tree) and ``context``
    when there are contexts. Each transition record (batch ``[G, U]``) holds (the policy's
    :class:`~torchrl_tmpo.data.TransitionKeys`, defaults shown)::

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
    once ``iteration == len(collector) == total_groups // groups_per_batch``.
    ``state_dict()`` / ``load_state_dict()`` save and restore the counter, the noise
    generator and the scheduler, so a restored collector produces bitwise the batches an
    uninterrupted run would (on CPU). Counting, ``set_seed`` and the state's layout are the API
    all group collectors share (:class:`~torchrl_tmpo.collectors.group_collector_base.GroupCollectorBase`).

    Args:
        policy: a :class:`~torchrl_tmpo.modules.FlowSampler` (its kernel, solver and grid).
        contexts: ``[N, ...]`` tensor or TensorDict of contexts, or None (unconditional).

    Keyword Args:
        reward_fn: leaves ``[G, K, *event]`` -> ``[G, K]``, or a TensorDictModule reading
            the leaves at its first in_key and writing its first out_key; a module that also
            lists ``keys.reward_context`` (default ``"context"``) among its in_keys reads there
            the tree's context expanded to ``[G, K, ...]`` (a prompt-dependent reward; see
            :func:`~torchrl_tmpo.collectors.group_collector_base.call_reward`).
        branch_factor: b, an integer >= 2.
        scheduler: picks the branch levels each iteration (gets ``progress`` and ``iteration``);
            every answer must be distinct integers in ``[0, num_steps)``.
        groups_per_batch: G, the trees per batch (default: all contexts; required without contexts).
        total_groups: trees to grow in all, a positive multiple of G (default: one batch):
            ``len(collector) == total_groups // groups_per_batch`` batches, and the scheduler's
            ``progress = iteration / (len(collector) - 1)``.
        max_batch: most rows per model call, an integer >= 1 (default: unbounded).
        generator: a ``torch.Generator`` for the noise and the context order; the collector
            uses (and advances) this very object. Give either ``generator`` or ``seed``.
        seed: seeds the collector's own CPU generator. With neither ``generator`` nor
            ``seed``, the own generator is seeded from torch's global RNG (so
            ``torch.manual_seed`` still makes a run reproducible).
        keys: where the batches are written (default :class:`~torchrl_tmpo.data.CollectorKeys`);
            :meth:`set_keys` renames some.
        contexts_per_batch: deprecated name of ``groups_per_batch``.
        total_iterations: deprecated: batches to produce; use ``total_groups = total_iterations * G``.

    Raises:
        TypeError: if ``branch_factor``, ``max_batch``, ``groups_per_batch``, ``total_groups``
            or ``seed`` is not an integer, ``generator`` is not a ``torch.Generator``, or an
            argument is passed by both its name and its deprecated name.
        ValueError: if one of them is out of range (``groups_per_batch`` above the number of
            contexts, ``total_groups`` not a multiple of it), or the scheduler plans another
            number of steps than the policy.

    Examples:
        >>> from torchrl_tmpo.collectors import FixedScheduler
        >>> from torchrl_tmpo.modules import FlowSDE, MLPVelocity
        >>> sampler = FlowSampler(MLPVelocity(2, hidden=8), FlowSDE(0.7), event_shape=(2,), num_steps=6)
        >>> collector = TreeCollector(sampler, None, reward_fn=lambda x: x[..., 0], branch_factor=3,
        ...                           scheduler=FixedScheduler([1, 3, 4], 6), groups_per_batch=2,
        ...                           total_groups=4, seed=0)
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
        reward_fn: RewardFn,
        branch_factor: int = 3,
        scheduler: BranchScheduler,
        groups_per_batch: int | None = None,
        total_groups: int | None = None,
        max_batch: int | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        keys: CollectorKeys | None = None,
        contexts_per_batch: int | None = None,
        total_iterations: int | None = None,
    ) -> None:
        branch_factor = _checked_branch_factor(branch_factor)
        if scheduler.num_steps != policy.num_steps:
            raise ValueError(
                f"the scheduler plans {scheduler.num_steps} steps but the policy has {policy.num_steps}."
            )
        groups_per_batch, name = renamed_argument(type(self).__name__, "groups_per_batch", groups_per_batch,
                                                  "contexts_per_batch", contexts_per_batch)
        check_integer(name, groups_per_batch, minimum=1, allow_none=True)
        if max_batch is not None:
            max_batch = check_integer("max_batch", max_batch, minimum=1)
        super().__init__(policy, reward_fn, contexts=contexts, groups_per_batch=groups_per_batch,
                         total_groups=total_groups, generator=generator, seed=seed, keys=keys,
                         total_iterations=total_iterations)
        self.branch_factor, self.scheduler = branch_factor, scheduler
        self.max_batch = max_batch

    @property
    def contexts_per_batch(self) -> int:
        """Deprecated name of ``groups_per_batch``."""
        warnings.warn("TreeCollector.contexts_per_batch is deprecated: use groups_per_batch; the old name will be "
                      "removed in the next release.", DeprecationWarning, stacklevel=2)
        return self.groups_per_batch

    def set_seed(self, seed: int) -> int:
        """Reseeds the noise / context-order generator (``generator.manual_seed(seed)``).

        The scheduler keeps its own seed, and ``iteration`` is unchanged.

        Returns:
            ``seed + 1``, the next free seed (TorchRL's convention).

        Raises:
            TypeError: if ``seed`` is not an integer.
        """
        return super().set_seed(seed)

    _EXTRA_STATE_KEYS = ("scheduler",)

    def _extra_state(self) -> dict:
        """``{"scheduler": scheduler.state_dict()}`` (``{}`` for a scheduler without one)."""
        return {"scheduler": self.scheduler.state_dict() if hasattr(self.scheduler, "state_dict") else {}}

    def _load_extra_state(self, state: dict) -> None:
        if state["scheduler"] and hasattr(self.scheduler, "load_state_dict"):
            self.scheduler.load_state_dict(state["scheduler"])

    def state_dict(self) -> dict:
        """Everything a restart needs to continue the same random stream, as plain data and tensors.

        Returns:
            ``{"iteration": int, "generator": ByteTensor, "scheduler": dict}``: the number of
            batches produced so far, ``generator.get_state()`` and ``scheduler.state_dict()``
            (``{}`` for a scheduler without one). ``torch.save`` it and load it back with
            ``torch.load(path, weights_only=True)``. The policy's weights are not included.
        """
        return super().state_dict()

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`: the next batch is the one the saved collector would have produced.

        Raises:
            KeyError: if ``state`` lacks ``"iteration"``, ``"generator"`` or ``"scheduler"``.
            TypeError: if ``state["iteration"]`` is not an integer or ``state["generator"]``
                not a uint8 tensor.
            ValueError: if ``state["iteration"]`` is outside ``[0, len(collector)]``.
        """
        super().load_state_dict(state)

    def _collect(self, iteration: int, progress: float) -> TensorDict:
        levels = self._scheduled_levels(progress=progress, iteration=iteration)
        return self.expand(self._context_batch(), levels)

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

    def _step(self, x: Tensor, k: int, cond, branching: bool, guard: MomentGuard):
        """The policy's step for ``[N, *event]`` frontier rows, at most ``max_batch`` rows per model call.

        The children's noise is drawn for the whole frontier at once (the generator's stream
        does not depend on ``max_batch``) and sliced per chunk.
        """
        children = self.branch_factor if branching else 1
        noise = self._randn((x.shape[0] * children, *self.policy.event_shape)) if branching else None
        chunk = self.max_batch or x.shape[0]
        outputs, records = [], []
        for start in range(0, x.shape[0], chunk):
            rows = slice(start, start + chunk)
            x_next, record = self.policy.step(
                x[rows], k, None if cond is None else cond[rows], num_children=children, stochastic=branching,
                noise=None if noise is None else noise[start * children : (start + chunk) * children], guard=guard,
            )
            outputs.append(x_next)
            records.append(record)
        if len(outputs) == 1:
            return outputs[0], records[0]
        return torch.cat(outputs), None if records[0] is None else torch.cat(records)

    @torch.no_grad()
    def expand(self, cond=None, branch_levels: Sequence[int] = (), *, num_groups: int | None = None) -> TensorDict:
        """Grows one tree per context with the given branch levels; returns the group layout.

        Args:
            cond: ``[G, ...]`` contexts (or None).
            branch_levels: distinct integer steps in ``[0, num_steps)``, in any order
                (repeated levels are refused: they would silently shrink K).
            num_groups: G of this call without contexts (default: ``groups_per_batch``).

        Raises:
            TypeError / ValueError: on bad ``branch_levels`` or ``num_groups``; ValueError if
                a step has a non-finite mean, or a branching step a non-finite or zero std
                (the message gives the first such step and its times; checked once per tree).
        """
        policy = self.policy
        levels = validated_branch_levels(branch_levels, policy.num_steps, name="branch_levels")
        if cond is None and num_groups is None:
            num_groups = self.groups_per_batch
        if num_groups is not None:
            num_groups = check_integer("num_groups", num_groups, minimum=1)
        num_groups = condition_batch_size(cond, num_groups)
        event_shape = policy.event_shape
        root = self._randn((num_groups, *event_shape))
        frontier = root.unsqueeze(1)  # [G, n, *event]
        records, nfe = [], 0
        guard = MomentGuard()
        for k in range(policy.num_steps):
            nodes = frontier.shape[1]
            flat = frontier.reshape(num_groups * nodes, *event_shape)
            flat_cond = None if cond is None else repeat_rows(cond, nodes)
            x_next, record = self._step(flat, k, flat_cond, k in levels, guard)
            nfe += flat.shape[0]
            children = x_next.shape[0] // num_groups  # b * nodes at a branch level, nodes elsewhere
            if record is not None:
                records.append(record.reshape(num_groups, children))
            frontier = x_next.reshape(num_groups, children, *event_shape)
        guard.check()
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
        td.set(keys.episode_reward, call_reward(self.reward_fn, leaves, cond, context_key=keys.reward_context))
        td.set(keys.path_index, path_index.clone())
        td.set(keys.path_weight, torch.ones(num_groups, group_size, depth, dtype=leaves.dtype, device=leaves.device))
        td.set(keys.sample, leaves)
        td.set(keys.root_noise, root)
        td.set(keys.branch_levels, torch.tensor(levels, device=leaves.device).expand(num_groups, depth).clone())
        td.set(keys.nfe, torch.full((num_groups,), nfe_per_tree, device=leaves.device))
        if cond is not None:
            td.set(keys.context, cond)
        return td
