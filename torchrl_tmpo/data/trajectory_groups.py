"""The trajectory-group TensorDict: builders and validation (its keys: :mod:`torchrl_tmpo.data.keys`).

Both collectors emit, and both losses consume, one layout (``docs/architecture.md``)::

    td                                 batch [G]       one entry per group (context)
    td["transitions"]                  batch [G, U]    every stochastic transition, once
        "log_prob"                     [G, U]          log-density at sampling time
        "log_prob_reduction"           [G, U]          int8 code of its event-dim reduction (optional)
        (state before/after, times, condition: whatever the policy's log_prob reads)
    td["trajectories", "episode_reward"]   [G, K]      R_i, detached
    td["trajectories", "path_index"]       [G, K, L]   long, transitions of trajectory i
    td["trajectories", "path_weight"]      [G, K, L]   w_{i,u}; 0 marks padding

A *flat* layout, one row per trajectory with a ``group_id``, is accepted too
and regrouped by :func:`group_by_id`.
"""

from __future__ import annotations


import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_tmpo.checks import DeferredCheck, non_finite_check, raise_first_failure
from torchrl_tmpo.data.keys import LOG_PROB_REDUCTION_CODES, CollectorKeys, TrajectoryGroupKeys

__all__ = [
    "LOG_PROB_REDUCTION_CODES",  # defined in torchrl_tmpo.data.keys, re-exported here
    "MissingEntryError",
    "TrajectoryGroupKeys",  # defined in torchrl_tmpo.data.keys, re-exported here
    "independent_groups",
    "group_by_id",
    "check_layout",
    "read_layout",  # for the losses; not in torchrl_tmpo.data.__all__
]


class MissingEntryError(KeyError):
    """A required TensorDict entry is absent. A ``KeyError`` with a readable message."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _first_index(mask: torch.Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in mask.nonzero()[0].tolist())


def independent_groups(
    transitions: TensorDictBase,
    episode_reward: torch.Tensor,
    path_weight: torch.Tensor | None = None,
    *,
    keys: TrajectoryGroupKeys | CollectorKeys | None = None,
) -> TensorDict:
    """Builds the group layout for trajectories that share no transition.

    Args:
        transitions: batch ``[G, K, L]``: the L stochastic transitions of each trajectory.
        episode_reward: ``[G, K]``.
        path_weight: ``[G, K, L]`` weights (default: ones, the exact path density).
        keys: where to write each entry: its ``transitions``, ``episode_reward``, ``path_index``
            and ``path_weight`` (default :class:`TrajectoryGroupKeys`; a collector passes its
            :class:`~torchrl_tmpo.data.CollectorKeys`).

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
        ValueError: if there are no rows, the groups have different sizes, or a group
            has one member.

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
    if flat.batch_size[0] == 0:
        raise ValueError(
            "The flat layout has no rows (N = 0), so the batch holds no groups (G = 0): "
            "skip empty batches before calling the loss."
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

    ``episode_reward`` may carry TorchRL's trailing singleton (``[*groups, K, 1]``): it is
    squeezed to ``[*groups, K]``. Integer and boolean rewards are cast to the default
    float dtype. Every trajectory needs at least one transition with a positive
    ``path_weight`` (padding, e.g. a whole padded query, has weight 0; a whole
    trajectory cannot), and weights must be finite and ``>= 0``.

    Returns:
        ``(transitions, episode_reward, path_index, path_weight)``. ``path_weight``
        defaults to ones when absent.

    Raises:
        KeyError: if a required entry is missing (the message names the key).
        ValueError: if the batch holds no groups, shapes disagree, a path is empty,
            indices fall outside ``[0, U)``, or a path weight is negative, NaN or
            infinite, or all zero for a trajectory. The message names the key and the
            first offending index.

    Examples:
        >>> td = independent_groups(TensorDict({}, [2, 3, 1]), torch.rand(2, 3))
        >>> [tuple(x.shape) for x in check_layout(td)[1:]]
        [(2, 3), (2, 3, 1), (2, 3, 1)]
        >>> td["trajectories", "path_weight"][1, 2, 0] = -0.5
        >>> check_layout(td)
        Traceback (most recent call last):
        ...
        ValueError: ('trajectories', 'path_weight') has 1 negative value(s) (first at index (1, 2, 0): -0.5); ...
    """
    *entries, checks = read_layout(td, keys or TrajectoryGroupKeys())
    raise_first_failure(checks)
    return tuple(entries)


def read_layout(
    td: TensorDictBase, keys: TrajectoryGroupKeys, *, value_checks: bool = True
) -> tuple[TensorDictBase, torch.Tensor, torch.Tensor, torch.Tensor, list[DeferredCheck]]:
    """:func:`check_layout` without running its value checks: they are returned.

    The structural checks (missing entries, shapes, dtypes) raise here; the value checks
    (index range, finite and non-negative weights, a positive weight on every path) are
    returned as :data:`~torchrl_tmpo.checks.DeferredCheck` pairs, to be run together with
    the caller's own in one host sync (:func:`~torchrl_tmpo.checks.raise_first_failure`).
    The losses read their batches with it.

    Args:
        td: the trajectory-group TensorDict.
        keys: where its entries are.
        value_checks: build the value checks; without it ``checks`` is empty and no tensor
            operation runs (a loss's unvalidated fast path reads its batches so).

    Returns:
        ``(transitions, episode_reward, path_index, path_weight, checks)``, as
        :func:`check_layout` plus the deferred checks.

    Examples:
        >>> td = independent_groups(TensorDict({}, [2, 3, 1]), torch.rand(2, 3))
        >>> *entries, checks = read_layout(td, TrajectoryGroupKeys())
        >>> raise_first_failure(checks)
        []
    """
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
    if not isinstance(transitions, TensorDictBase):
        raise ValueError(f"{keys.transitions!r} must be a TensorDict of batch [G, U].")
    if not isinstance(reward, torch.Tensor):
        raise ValueError(f"{keys.episode_reward!r} must be a tensor [*groups, K], got {type(reward).__name__}.")
    # TorchRL stores per-trajectory scalars with a trailing singleton ([*groups, K, 1]).
    if reward.ndim == transitions.batch_dims + 1 and reward.shape[-1] == 1:
        reward = reward.squeeze(-1)
    if not reward.is_floating_point():
        reward = reward.to(torch.get_default_dtype())
    if reward.ndim == transitions.batch_dims and reward.ndim >= 1 and reward.shape[:-1].numel() == 0:
        raise ValueError(
            f"The batch holds no groups (G = 0): {keys.episode_reward!r} has shape {tuple(reward.shape)}. "
            "Skip empty batches before calling the loss."
        )
    group_shape = tuple(transitions.batch_size[:-1])
    if reward.ndim != transitions.batch_dims or tuple(reward.shape[:-1]) != group_shape:
        raise ValueError(
            f"{keys.episode_reward!r} has shape {tuple(reward.shape)}, but {keys.transitions!r} has batch "
            f"{tuple(transitions.batch_size)}: expected one reward per trajectory, [*groups, K] with "
            f"*groups = {group_shape} (a trailing singleton [*groups, K, 1] is accepted)."
        )
    if path_index.shape[:-1] != reward.shape:
        raise ValueError(
            f"{keys.episode_reward!r} has shape {tuple(reward.shape)} but {keys.path_index!r} has shape "
            f"{tuple(path_index.shape)}: expected [*groups, K] and [*groups, K, L] with the same "
            "[*groups, K] (one reward per trajectory)."
        )
    if path_index.shape[-1] == 0:
        raise ValueError(
            f"{keys.path_index!r} has shape {tuple(path_index.shape)}: the paths are empty (L = 0), "
            "but every trajectory needs at least one scored transition."
        )
    path_weight = td.get(keys.path_weight, None)
    if path_weight is None:
        path_weight = torch.ones(path_index.shape, dtype=reward.dtype, device=reward.device)
    elif path_weight.shape != path_index.shape:
        raise ValueError(
            f"{keys.path_weight!r} has shape {tuple(path_weight.shape)} but {keys.path_index!r} "
            f"has shape {tuple(path_index.shape)}; they must match."
        )
    if path_index.dtype != torch.long:
        raise ValueError(f"{keys.path_index!r} must be torch.long, got {path_index.dtype}.")
    if not value_checks:
        return transitions, reward, path_index, path_weight, []
    num_transitions = transitions.batch_size[-1]
    checks = [
        (
            (path_index < 0) | (path_index >= num_transitions),
            lambda: (
                f"{keys.path_index!r} holds indices in [{int(path_index.min())}, {int(path_index.max())}] "
                f"but {keys.transitions!r} has U={num_transitions} transitions per group."
            ),
        ),
        non_finite_check(path_weight, repr(keys.path_weight), "path weights must be finite and >= 0"),
        (path_weight < 0, lambda: _negative_weight_message(path_weight, keys)),
        # Padding may zero whole queries, never a whole trajectory: it would have no score.
        (~(path_weight > 0).any(-1), lambda: _unscored_trajectory_message(path_weight, keys)),
    ]
    return transitions, reward, path_index, path_weight, checks


def _negative_weight_message(path_weight: torch.Tensor, keys: TrajectoryGroupKeys) -> str:
    negative = path_weight < 0
    first = _first_index(negative)
    return (
        f"{keys.path_weight!r} has {int(negative.sum())} negative value(s) (first at index {first}: "
        f"{path_weight[first].item()}); path weights must be >= 0 (0 marks padding)."
    )


def _unscored_trajectory_message(path_weight: torch.Tensor, keys: TrajectoryGroupKeys) -> str:
    unscored = ~(path_weight > 0).any(-1)
    first = _first_index(unscored)
    return (
        f"{keys.path_weight!r} is 0 on every transition of {int(unscored.sum())} trajectory(ies) "
        f"(first: [*groups, K] index {first}): every trajectory needs at least one transition with "
        "path_weight > 0 (only padding may have weight 0), or it has no score."
    )
