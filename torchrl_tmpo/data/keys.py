"""Every key of the data contract: transition records, the trajectory-group layout, collector extras.

Producers (the policies' samplers, the collectors) write under these keys and consumers (the
losses, ``log_prob`` rescoring) read under them, so a key renamed on one side is renamed by
passing the same dataclass (or ``set_keys``) to the other. ``docs/architecture.md`` lists every
key with its shape in one table.

* :class:`TransitionKeys`: the entries of one recorded stochastic transition (written by
  :class:`~torchrl_tmpo.modules.FlowSampler` and the toy policies, read back by their ``log_prob``).
* :class:`TrajectoryGroupKeys`: what the losses read (their ``set_keys`` fields).
* :class:`CollectorKeys`: the group layout as the collectors write it, plus every extra entry
  of :class:`~torchrl_tmpo.collectors.TreeCollector`,
  :class:`~torchrl_tmpo.collectors.IndependentGroupCollector` and
  :class:`~torchrl_tmpo.collectors.GroupedCollector`.
* :class:`DemonstrationKeys`: the batches of flow-matching behaviour cloning.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TypeVar

import torch
from tensordict import NestedKey, TensorDictBase

__all__ = [
    "LOG_PROB_REDUCTION_CODES",
    "TORCHRL_SAMPLE_LOG_PROB_KEYS",
    "CollectorKeys",
    "DemonstrationKeys",
    "TrajectoryGroupKeys",
    "TransitionKeys",
    "record_log_prob",
    "replace_keys",
]

LOG_PROB_REDUCTION_CODES = {"sum": 0, "mean": 1}
"""How a recorded log-density reduced its event dims, as stored at
``TransitionKeys.log_prob_reduction`` (= ``TrajectoryGroupKeys.sample_log_prob_reduction``; an
int8 tensor shaped like the recorded log-density): producers write it so that a loss scoring
with another reduction refuses the batch instead of forming meaningless ratios."""

TORCHRL_SAMPLE_LOG_PROB_KEYS = ("action_log_prob", "sample_log_prob")
"""Where TorchRL records a sampling-time log-density inside a transition: ``"action_log_prob"``
(what a ``ProbabilisticActor`` with ``return_log_prob=True`` writes for its ``"action"``) and
``"sample_log_prob"`` (TorchRL's older name). A loss whose configured
``TrajectoryGroupKeys.sample_log_prob`` is absent from a batch reads the first of these that is
present, so TorchRL data needs no ``set_keys``. TorchRL's value is the joint log-density (the
``"sum"`` reduction; a plain ``Normal`` over a multi-dim action leaves it per dimension, which
the loss refuses: use ``IndependentNormal`` or record through
:class:`~torchrl_tmpo.modules.DistributionActor`)."""


@dataclass
class TransitionKeys:
    """Entries of one recorded stochastic transition (batch ``[*B]``, e.g. ``[B, n]`` or ``[G, U]``).

    Attributes:
        x: state before the step, ``[*B, *event]``.
        x_next: state after the step (the sampled value), ``[*B, *event]``.
        t: time of the step, ``[*B]``.
        t_next: time after the step, ``[*B]``.
        step: int64 index of the step in the sampler's grid, ``[*B]``.
        cond: the condition (a tensor ``[*B, ...]`` or a TensorDict of batch ``[*B]``); absent when
            sampling is unconditional.
        log_prob: log-density of ``x_next`` at sampling time, ``[*B]``.
        log_prob_reduction: int8 code (:data:`LOG_PROB_REDUCTION_CODES`) of the event-dim reduction
            ``log_prob`` used, ``[*B]``.

    Examples:
        >>> TransitionKeys(log_prob="sample_log_prob").log_prob
        'sample_log_prob'
    """

    x: NestedKey = "x"
    x_next: NestedKey = "x_next"
    t: NestedKey = "t"
    t_next: NestedKey = "t_next"
    step: NestedKey = "step"
    cond: NestedKey = "cond"
    log_prob: NestedKey = "log_prob"
    log_prob_reduction: NestedKey = "log_prob_reduction"


@dataclass
class TrajectoryGroupKeys:
    """Keys the losses read from the trajectory-group layout (their ``set_keys`` fields).

    Attributes:
        transitions: sub-TensorDict of the unique stochastic transitions, batch ``[G, U]``.
        sample_log_prob: key *inside* ``transitions`` of the log-density recorded at
            sampling time, ``[G, U]`` (the producer's ``TransitionKeys.log_prob``). When it is
            absent, the losses read TorchRL's names instead (:data:`TORCHRL_SAMPLE_LOG_PROB_KEYS`:
            ``"action_log_prob"``, then ``"sample_log_prob"``), taken as ``"sum"``-reduced.
        sample_log_prob_reduction: key *inside* ``transitions`` of the int8 code
            (:data:`LOG_PROB_REDUCTION_CODES`) of the reduction the recorded
            log-density used, ``[G, U]`` (optional: checked when present; the producer's
            ``TransitionKeys.log_prob_reduction``).
        episode_reward: ``[G, K]`` rewards R_i.
        path_index: ``[G, K, L]`` long indices into the U transitions.
        path_weight: ``[G, K, L]`` weights w_{i,u} (0 = padding).
        group_id: ``[N]`` group label of each row in the flat layout.

    Examples:
        >>> keys = TrajectoryGroupKeys.from_producers(TransitionKeys(log_prob="sample_log_prob"))
        >>> keys.sample_log_prob, keys.episode_reward
        ('sample_log_prob', ('trajectories', 'episode_reward'))
    """

    transitions: NestedKey = "transitions"
    sample_log_prob: NestedKey = TransitionKeys.log_prob
    sample_log_prob_reduction: NestedKey = TransitionKeys.log_prob_reduction
    episode_reward: NestedKey = ("trajectories", "episode_reward")
    path_index: NestedKey = ("trajectories", "path_index")
    path_weight: NestedKey = ("trajectories", "path_weight")
    group_id: NestedKey = "group_id"

    @classmethod
    def from_producers(
        cls, transition_keys: TransitionKeys | None = None, collector_keys: CollectorKeys | None = None
    ) -> TrajectoryGroupKeys:
        """The keys a loss must read to consume what a policy (``transition_keys``) and a
        collector (``collector_keys``) wrote; ``loss.set_keys(**dataclasses.asdict(keys))``
        applies them."""
        transition_keys = transition_keys or TransitionKeys()
        collector_keys = collector_keys or CollectorKeys()
        return cls(
            transitions=collector_keys.transitions,
            sample_log_prob=transition_keys.log_prob,
            sample_log_prob_reduction=transition_keys.log_prob_reduction,
            episode_reward=collector_keys.episode_reward,
            path_index=collector_keys.path_index,
            path_weight=collector_keys.path_weight,
        )


@dataclass
class CollectorKeys:
    """What the collectors write: the group layout and every extra entry (batch ``[G]`` first).

    Layout (as in :class:`TrajectoryGroupKeys`):
        transitions, episode_reward, path_index, path_weight.

    Both sampling collectors (``TreeCollector``, ``IndependentGroupCollector``):
        sample: ``("trajectories", "sample")`` final samples ``[G, K, *event]``.
        context: ``"context"`` the group's context ``[G, ...]`` (only with contexts).
        reward_context: ``"context"`` where a TensorDictModule reward that lists it among its
            in_keys reads the group's context, expanded to ``[G, K, ...]`` (the prompt of a
            prompt-dependent reward; see
            :func:`~torchrl_tmpo.collectors.group_collector_base.call_reward`). Not written to
            the batch.

    ``TreeCollector``:
        root_noise: ``"root_noise"`` the tree's root noise ``[G, *event]``.
        branch_levels: ``"branch_levels"`` int64 ``[G, L]``, the steps where the tree branched.
        nfe: ``"nfe"`` int64 ``[G]``, model evaluations per tree.

    ``GroupedCollector`` (T queries per trajectory, step budget L):
        num_queries: ``("trajectories", "num_queries")`` int64 ``[G, K]``, real (unpadded) queries.
        env_steps: ``("trajectories", "env_steps")`` int64 ``[G, K]``, executed env steps.
        ended_inside_chunk: ``("trajectories", "ended_inside_chunk")`` bool ``[G, K]``.
        queries_valid: ``("queries", "valid")`` bool ``[G, K, T]`` (False: padding).
        queries_executed: ``("queries", "executed")`` int64 ``[G, K, T]``, actions executed per query.
        steps: ``"steps"`` sub-TensorDict ``[G, K, L]`` of the recorded per-step entries.
        steps_valid: ``"valid"`` *inside* ``steps``, bool ``[G, K, L]``.
        step_reward: ``"reward"`` *inside* ``steps`` (the compacted step rewards, before the
            episode reward reduces them).
        success: ``"success"`` the env's success flag: a record key, written at
            ``("steps", success)`` ``[G, K, L]`` and ``("trajectories", success)`` ``[G, K, ...]``.
        group_seed: ``"group_seed"`` int64 ``[N]`` reset entry of natively batched envs (one seed
            per slot, equal within a group).
        traj_ids: ``("collector", "traj_ids")`` int64 ``[G]``, TorchRL's trajectory ids.

    Examples:
        >>> CollectorKeys().sample, CollectorKeys(nfe="model_calls").nfe
        (('trajectories', 'sample'), 'model_calls')
    """

    transitions: NestedKey = TrajectoryGroupKeys.transitions
    episode_reward: NestedKey = TrajectoryGroupKeys.episode_reward
    path_index: NestedKey = TrajectoryGroupKeys.path_index
    path_weight: NestedKey = TrajectoryGroupKeys.path_weight
    sample: NestedKey = ("trajectories", "sample")
    context: NestedKey = "context"
    reward_context: NestedKey = "context"
    root_noise: NestedKey = "root_noise"
    branch_levels: NestedKey = "branch_levels"
    nfe: NestedKey = "nfe"
    num_queries: NestedKey = ("trajectories", "num_queries")
    env_steps: NestedKey = ("trajectories", "env_steps")
    ended_inside_chunk: NestedKey = ("trajectories", "ended_inside_chunk")
    queries_valid: NestedKey = ("queries", "valid")
    queries_executed: NestedKey = ("queries", "executed")
    steps: NestedKey = "steps"
    steps_valid: NestedKey = "valid"
    step_reward: NestedKey = "reward"
    success: NestedKey = "success"
    group_seed: NestedKey = "group_seed"
    traj_ids: NestedKey = ("collector", "traj_ids")


@dataclass
class DemonstrationKeys:
    """Entries of a flow-matching behaviour-cloning batch (batch ``[B]``).

    Attributes:
        sample: demonstrations (clean data at ``t = 0``), ``[B, *event]``.
        cond: their condition, ``[B, ...]`` or a TensorDict (absent: unconditional); the same
            default as ``TransitionKeys.cond``, the condition the velocity network reads.
    """

    sample: NestedKey = "x"
    cond: NestedKey = TransitionKeys.cond


_Keys = TypeVar("_Keys")


def replace_keys(keys: _Keys, **renamed: NestedKey) -> _Keys:
    """A copy of a key dataclass with some fields renamed; unknown field names are refused.

    Raises:
        ValueError: naming the unknown fields and listing the valid ones.

    Examples:
        >>> replace_keys(TransitionKeys(), log_prob="sample_log_prob").log_prob
        'sample_log_prob'
        >>> replace_keys(TransitionKeys(), logprob="lp")
        Traceback (most recent call last):
        ...
        ValueError: TransitionKeys has no key ['logprob']; its keys are x, x_next, t, t_next, step, cond, ...
    """
    names = [field.name for field in dataclasses.fields(keys)]
    unknown = sorted(set(renamed) - set(names))
    if unknown:
        raise ValueError(f"{type(keys).__name__} has no key {unknown}; its keys are {', '.join(names)}.")
    return dataclasses.replace(keys, **renamed)


def record_log_prob(
    record: TensorDictBase, log_prob: torch.Tensor, reduction: str, keys: TransitionKeys | None = None
) -> None:
    """Writes a sampling-time log-density and the int8 code of its reduction into a transition record.

    Raises:
        ValueError: if ``reduction`` is not a key of :data:`LOG_PROB_REDUCTION_CODES`.

    Examples:
        >>> from tensordict import TensorDict
        >>> record = TensorDict(batch_size=[2])
        >>> record_log_prob(record, torch.zeros(2), "mean")
        >>> record["log_prob_reduction"].tolist(), record["log_prob_reduction"].dtype
        ([1, 1], torch.int8)
    """
    if reduction not in LOG_PROB_REDUCTION_CODES:
        raise ValueError(f"reduction must be one of {tuple(LOG_PROB_REDUCTION_CODES)}, got {reduction!r}.")
    keys = keys or TransitionKeys()
    record.set(keys.log_prob, log_prob)
    record.set(
        keys.log_prob_reduction,
        torch.full(log_prob.shape, LOG_PROB_REDUCTION_CODES[reduction], dtype=torch.int8, device=log_prob.device),
    )
