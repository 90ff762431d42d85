"""The trajectory-group TensorDict: default keys, builders and validation.

Both collectors emit, and both losses consume, one layout (``docs/architecture.md``)::

    td                                 batch [G]       one entry per group (context)
    td["transitions"]                  batch [G, U]    every stochastic transition, once
        "log_prob"                     [G, U]          log-density at sampling time
        (state before/after, times, condition: whatever the policy's log_prob reads)
    td["trajectories", "episode_reward"]   [G, K]      R_i, detached
    td["trajectories", "path_index"]       [G, K, L]   long, transitions of trajectory i
    td["trajectories", "path_weight"]      [G, K, L]   w_{i,u}; 0 marks padding

A *flat* layout, one row per trajectory with a ``group_id``, is accepted too
and regrouped by :func:`group_by_id`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase

__all__ = [
    "LOG_PROB_REDUCTION_CODES",
    "MissingEntryError",
    "TrajectoryGroupKeys",
    "independent_groups",
    "group_by_id",
    "check_layout",
]


class MissingEntryError(KeyError):
    """A required TensorDict entry is absent. A ``KeyError`` with a readable message."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


LOG_PROB_REDUCTION_CODES = {"sum": 0, "mean": 1}
"""How a recorded log-density reduced its event dims, as stored at
``TrajectoryGroupKeys.sample_log_prob_reduction`` (an int8 tensor shaped like the
recorded log-density): producers write it so that a loss scoring with another
reduction refuses the batch instead of forming meaningless ratios."""


@dataclass
class TrajectoryGroupKeys:
    """Default keys of the trajectory-group layout.

    Attributes:
        transitions: sub-TensorDict of the unique stochastic transitions, batch ``[G, U]``.
        sample_log_prob: key *inside* ``transitions`` of the log-density recorded at
            sampling time, ``[G, U]``.
        sample_log_prob_reduction: key *inside* ``transitions`` of the int8 code
            (:data:`LOG_PROB_REDUCTION_CODES`) of the reduction the recorded
            log-density used, ``[G, U]`` (optional: checked when present).
        episode_reward: ``[G, K]`` rewards R_i.
        path_index: ``[G, K, L]`` long indices into the U transitions.
        path_weight: ``[G, K, L]`` weights w_{i,u} (0 = padding).
        group_id: ``[N]`` group label of each row in the flat layout.
    """

    transitions: NestedKey = "transitions"
    sample_log_prob: NestedKey = "log_prob"
    sample_log_prob_reduction: NestedKey = "log_prob_reduction"
    episode_reward: NestedKey = ("trajectories", "episode_reward")
    path_index: NestedKey = ("trajectories", "path_index")
    path_weight: NestedKey = ("trajectories", "path_weight")
    group_id: NestedKey = "group_id"


def independent_groups(
    transitions: TensorDictBase,
    episode_reward: torch.Tensor,
    path_weight: torch.Tensor | None = None,
    *,
    keys: TrajectoryGroupKeys | None = None,
) -> TensorDict:
    """Builds the group layout for trajectories that share no transition.

    Args:
        transitions: batch ``[G, K, L]``: the L stochastic transitions of each trajectory.
        episode_reward: ``[G, K]``.
        path_weight: ``[G, K, L]`` weights (default: ones, the exact path density).
        keys: where to write each entry (default :class:`TrajectoryGroupKeys`).

    Returns:
        TensorDict of batch ``[G]`` with transitions ``[G, K * L]`` and identity paths.

    Examples:
        >>> transitions = TensorDict({"log_prob": torch.zeros(2, 3, 4)}, [2, 3, 4])
        >>> td = independent_groups(transitions, torch.rand(2, 3))
        >>> td["transitions"].batch_size, td["trajectories", "path_index"][0, 1].tolist()
        (torch.Size([2, 12]), [4, 5, 6, 7])
    """
    keys = keys or TrajectoryGroupKeys()
    if transitions.batch_dims != 3:
        raise ValueError(
            f"transitions must have batch [G, K, L], got batch {tuple(transitions.batch_size)}."
        )
    num_groups, group_size, length = transitions.batch_size
    if tuple(episode_reward.shape) != (num_groups, group_size):
        raise ValueError(
            f"episode_reward has shape {tuple(episode_reward.shape)}, expected "
            f"[G, K] = {(num_groups, group_size)} to match the transitions."
        )
    device = episode_reward.device
    path_index = torch.arange(group_size * length, device=device).reshape(1, group_size, length)
    if path_weight is None:
        path_weight = torch.ones(num_groups, group_size, length, device=device)
    out = TensorDict(batch_size=[num_groups], device=transitions.device)
    out.set(keys.transitions, transitions.reshape(num_groups, group_size * length))
    out.set(keys.episode_reward, episode_reward)
    out.set(keys.path_index, path_index.expand(num_groups, group_size, length).clone())
    out.set(keys.path_weight, path_weight)
    return out


def group_by_id(flat: TensorDictBase, *, keys: TrajectoryGroupKeys | None = None) -> TensorDict:
    """Regroups a flat layout (one row per trajectory) by its ``group_id``.

    The flat layout has batch ``[N]``: ``transitions`` of batch ``[N, L]`` (each
    trajectory's own transitions), ``episode_reward`` ``[N]``, ``group_id`` ``[N]``
    and optionally ``path_weight`` ``[N, L]`` and ``path_index`` ``[N, L]``
    (indices into the row's own L transitions; default ``arange(L)``). Rows are
    stably sorted by group id, so members keep their relative order.

    Raises:
        ValueError: if the groups have different sizes, or a group has one member.

    Examples:
        >>> flat = TensorDict({
        ...     "group_id": torch.tensor([1, 0, 1, 0]),
        ...     "transitions": TensorDict({"log_prob": torch.zeros(4, 2)}, [4, 2]),
        ...     "trajectories": {"episode_reward": torch.tensor([1.0, 2.0, 3.0, 4.0])},
        ... }, [4])
        >>> group_by_id(flat)["trajectories", "episode_reward"]
        tensor([[2., 4.],
                [1., 3.]])
    """
    keys = keys or TrajectoryGroupKeys()
    if flat.batch_dims != 1:
        raise ValueError(
            f"A flat layout with '{keys.group_id}' must have batch [N], got {tuple(flat.batch_size)}."
        )
    group_id = flat.get(keys.group_id)
    if group_id.shape[:1] != flat.batch_size:
        raise ValueError(f"{keys.group_id!r} has shape {tuple(group_id.shape)}, expected [N].")
    group_id = group_id.reshape(flat.batch_size[0], -1)[:, 0]
    unique_ids, counts = torch.unique(group_id, return_counts=True)
    if (counts != counts[0]).any():
        sizes = dict(zip(unique_ids.tolist(), counts.tolist()))
        raise ValueError(
            f"Groups given by {keys.group_id!r} have unequal sizes {sizes}; "
            "every group needs the same number K of trajectories."
        )
    num_groups, group_size = len(unique_ids), int(counts[0])
    if group_size < 2:
        raise ValueError(f"Groups given by {keys.group_id!r} have K={group_size}; K >= 2 is needed.")
    order = torch.argsort(group_id, stable=True)
    flat = flat[order]
    transitions = flat.get(keys.transitions)
    length = transitions.batch_size[1]
    reward = flat.get(keys.episode_reward)
    path_weight = flat.get(keys.path_weight, None)
    if path_weight is None:
        path_weight = torch.ones(flat.batch_size[0], length, device=reward.device)
    path_index = flat.get(keys.path_index, None)
    if path_index is None:
        path_index = torch.arange(length, device=reward.device).expand(flat.batch_size[0], length)
    member = torch.arange(group_size, device=reward.device).repeat(num_groups)
    path_index = path_index + (member * length).unsqueeze(-1)
    out = TensorDict(batch_size=[num_groups], device=flat.device)
    out.set(keys.transitions, transitions.reshape(num_groups, group_size * length))
    out.set(keys.episode_reward, reward.reshape(num_groups, group_size))
    out.set(keys.path_index, path_index.reshape(num_groups, group_size, -1))
    out.set(keys.path_weight, path_weight.reshape(num_groups, group_size, -1))
    out.set(keys.group_id, unique_ids)
    return out


def check_layout(
    td: TensorDictBase, *, keys: TrajectoryGroupKeys | None = None
) -> tuple[TensorDictBase, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reads and validates the group layout; returns its four core entries.

    Returns:
        ``(transitions, episode_reward, path_index, path_weight)``. ``path_weight``
        defaults to ones when absent.

    Raises:
        KeyError: if a required entry is missing (the message names the key).
        ValueError: if shapes disagree or indices fall outside ``[0, U)``.

    Examples:
        >>> td = independent_groups(TensorDict({}, [2, 3, 1]), torch.rand(2, 3))
        >>> [tuple(x.shape) for x in check_layout(td)[1:]]
        [(2, 3), (2, 3, 1), (2, 3, 1)]
    """
    keys = keys or TrajectoryGroupKeys()
    entries = {}
    for name in ("transitions", "episode_reward", "path_index"):
        key = getattr(keys, name)
        value = td.get(key, None)
        if value is None:
            present = ", ".join(sorted(map(str, td.keys(True, True))))
            raise MissingEntryError(
                f"The trajectory-group TensorDict has no entry {key!r} ({name}); "
                f"its entries are: {present}. Rename with set_keys({name}=...)."
            )
        entries[name] = value
    transitions, reward, path_index = (entries[n] for n in ("transitions", "episode_reward", "path_index"))
    path_weight = td.get(keys.path_weight, None)
    if path_weight is None:
        path_weight = torch.ones(path_index.shape, dtype=reward.dtype, device=reward.device)
    if not isinstance(transitions, TensorDictBase):
        raise ValueError(f"{keys.transitions!r} must be a TensorDict of batch [G, U].")
    group_shape = reward.shape[:-1]
    if transitions.batch_size[:-1] != group_shape or transitions.batch_dims != reward.ndim:
        raise ValueError(
            f"{keys.transitions!r} has batch {tuple(transitions.batch_size)} and {keys.episode_reward!r} "
            f"has shape {tuple(reward.shape)}: expected batch [*groups, U] and [*groups, K]."
        )
    if path_index.shape[:-1] != reward.shape:
        raise ValueError(
            f"{keys.path_index!r} has shape {tuple(path_index.shape)}, expected "
            f"[*groups, K, L] with [*groups, K] = {tuple(reward.shape)} from {keys.episode_reward!r}."
        )
    if path_weight.shape != path_index.shape:
        raise ValueError(
            f"{keys.path_weight!r} has shape {tuple(path_weight.shape)} but {keys.path_index!r} "
            f"has shape {tuple(path_index.shape)}; they must match."
        )
    if path_index.dtype != torch.long:
        raise ValueError(f"{keys.path_index!r} must be torch.long, got {path_index.dtype}.")
    num_transitions = transitions.batch_size[-1]
    if path_index.numel() and (path_index.min() < 0 or path_index.max() >= num_transitions):
        raise ValueError(
            f"{keys.path_index!r} holds indices in [{int(path_index.min())}, {int(path_index.max())}] "
            f"but {keys.transitions!r} has U={num_transitions} transitions per group."
        )
    return transitions, reward, path_index, path_weight
