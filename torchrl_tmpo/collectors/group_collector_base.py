"""What the sampling collectors share: a resumable iteration over batches of trajectory groups.

:class:`~torchrl_tmpo.collectors.TreeCollector` and
:class:`~torchrl_tmpo.collectors.IndependentGroupCollector` subclass
:class:`GroupCollectorBase`, which owns the noise generator, the ``iteration`` counter, the
context draw, the reward call (with the group's context for a reward module that reads it,
:func:`call_reward`) and the checkpoint state. A subclass implements
:meth:`GroupCollectorBase._collect` (one batch) and may add entries to the state.

**One collector API.** These two and :class:`~torchrl_tmpo.collectors.GroupedCollector` count
the same way, in TorchRL's terms with a frame being a trajectory group (TorchRL's
``frames_per_batch`` / ``total_frames``): ``groups_per_batch`` (G) groups per batch,
``total_groups`` in all (a multiple of G), ``len(collector) == total_groups // groups_per_batch``
batches, ``iteration`` the batches yielded so far, ``frames`` the groups yielded so far.
``set_seed(seed)`` returns the next free seed (TorchRL's convention), and ``state_dict()`` holds
``"iteration"`` and the noise generator's state ``"generator"`` at its top level (plus a
collector's own entries); ``load_state_dict`` resumes bitwise.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from torchrl_tmpo.data.keys import CollectorKeys, replace_keys
from torchrl_tmpo.checks import check_integer
from torchrl_tmpo.modules.flow_sampler import condition_batch_size

__all__ = ["GroupCollectorBase", "RewardFn", "call_reward", "checked_total_groups", "module_device",
           "renamed_argument"]

RewardFn = Callable[[Tensor], Tensor] | TensorDictModuleBase
"""Final samples ``[G, K, *event]`` -> rewards ``[G, K]``, or a TensorDictModule reading the samples at
its first in_key (and, when another in_key is the collector's ``CollectorKeys.reward_context``, the
group's context expanded to ``[G, K, ...]``) and writing the rewards at its first out_key."""


def call_reward(reward_fn: RewardFn, samples: Tensor, context=None, *,
                context_key: NestedKey = CollectorKeys.reward_context) -> Tensor:
    """Rewards ``[G, K]`` of final samples ``[G, K, *event]`` (a callable or a TensorDictModule).

    A plain callable gets the samples alone. A TensorDictModule gets a TensorDict of batch
    ``[G, K]`` holding the samples at its first in_key and, when ``context_key`` is among its
    other in_keys, the groups' contexts ``[G, ...]`` expanded to ``[G, K, ...]`` at ``context_key``
    (the prompt-dependent rewards of text-to-image post-training read the prompt there); the
    rewards are read back from its first out_key.

    Args:
        reward_fn: see :data:`RewardFn`.
        samples: ``[G, K, *event]`` final samples.
        context: the groups' contexts, a ``[G, ...]`` tensor or a TensorDict of batch ``[G]``, or
            None (unconditional); passed only to a module that reads ``context_key``.
        context_key: where a module reads the context (the collectors pass their
            ``keys.reward_context``, default ``"context"``).

    Raises:
        ValueError: if the module reads ``context_key`` but there is no context, the context's
            leading size is not G, or ``context_key`` is the module's first in_key (where the
            samples go).

    Examples:
        >>> call_reward(lambda x: x.sum(-1), torch.ones(2, 3, 4)).shape
        torch.Size([2, 3])
        >>> from tensordict.nn import TensorDictModule
        >>> prompted = TensorDictModule(lambda x, c: x.sum(-1) * c, in_keys=["sample", "context"], out_keys=["reward"])
        >>> call_reward(prompted, torch.ones(2, 3, 4), torch.tensor([1.0, -1.0])).tolist()
        [[4.0, 4.0, 4.0], [-4.0, -4.0, -4.0]]
    """
    if isinstance(reward_fn, TensorDictModuleBase):
        batch_size = samples.shape[:2]
        td = TensorDict({reward_fn.in_keys[0]: samples}, batch_size=batch_size)
        if context_key in reward_fn.in_keys[1:]:
            td.set(context_key, _expanded_context(context, context_key, batch_size, type(reward_fn).__name__))
        elif reward_fn.in_keys[0] == context_key:
            raise ValueError(
                f"{type(reward_fn).__name__} reads the samples at its first in_key {context_key!r}, which is also "
                "the reward-context key: rename one (collector.set_keys(reward_context=...)) so both can be passed."
            )
        return reward_fn(td).get(reward_fn.out_keys[0]).reshape(batch_size)
    return reward_fn(samples)


def _expanded_context(context, context_key: NestedKey, batch_size: torch.Size, owner: str):
    """The ``[G, ...]`` contexts repeated along a new dim 1: ``[G, K, ...]`` (a view, no copy)."""
    if context is None:
        raise ValueError(
            f"{owner} reads the prompt / context at {context_key!r} (one of its in_keys), but the collector has "
            "no contexts: pass contexts=..., or drop that in_key."
        )
    num_groups, group_size = batch_size
    leading = context.batch_size[0] if isinstance(context, TensorDictBase) else context.shape[0]
    if context.ndim == 0 or leading != num_groups:
        raise ValueError(
            f"the context passed to {owner} at {context_key!r} must have leading size G={num_groups} (one per group "
            f"of samples {tuple(batch_size)}); got shape {tuple(context.shape)}."
        )
    if isinstance(context, TensorDictBase):
        return context.unsqueeze(1).expand(num_groups, group_size)
    return context.unsqueeze(1).expand(num_groups, group_size, *context.shape[1:])


def module_device(module) -> torch.device:
    """The device of a module's first parameter or buffer (CPU for anything else).

    Examples:
        >>> module_device(nn.Linear(2, 2)), module_device(lambda x: x)
        (device(type='cpu'), device(type='cpu'))
    """
    if isinstance(module, nn.Module):
        for tensor in module.parameters():
            return tensor.device
        for tensor in module.buffers():
            return tensor.device
    return torch.device("cpu")


def renamed_argument(owner: str, new_name: str, new_value: Any, old_name: str, old_value: Any, *,
                     hint: str = "", stacklevel: int = 3) -> tuple[Any, str]:
    """The value of a renamed argument and the name it was passed by (``None`` means not passed).

    The old name still works for one release, with a ``DeprecationWarning`` naming the new one.

    Raises:
        TypeError: if both names are passed.

    Examples:
        >>> renamed_argument("TreeCollector", "groups_per_batch", 4, "contexts_per_batch", None)
        (4, 'groups_per_batch')
    """
    if old_value is None:
        return new_value, new_name
    if new_value is not None:
        raise TypeError(f"{owner} got both {new_name}= and {old_name}=, its deprecated name: pass {new_name}= only.")
    warnings.warn(f"{owner}({old_name}=...) is deprecated: pass {new_name}= instead{hint}; the old name will be "
                  "removed in the next release.", DeprecationWarning, stacklevel=stacklevel)
    return old_value, old_name


def checked_total_groups(total_groups: Any, groups_per_batch: int, *, endless: bool = False) -> int:
    """``total_groups`` checked: an integer multiple of ``groups_per_batch`` >= 1 (or -1 with ``endless``).

    Raises:
        TypeError: if it is not an integer.
        ValueError: if it is not a positive multiple of ``groups_per_batch`` (nor -1 with ``endless``).

    Examples:
        >>> checked_total_groups(12, 4)
        12
        >>> checked_total_groups(6, 4)
        Traceback (most recent call last):
        ...
        ValueError: total_groups must be a positive multiple of groups_per_batch=4 (each batch holds 4 groups), got 6.
    """
    total_groups = check_integer("total_groups", total_groups)
    if endless and total_groups == -1:
        return total_groups
    if total_groups < 1 or total_groups % groups_per_batch:
        endless_words = "-1 (endless) or " if endless else ""
        raise ValueError(
            f"total_groups must be {endless_words}a positive multiple of groups_per_batch={groups_per_batch} (each "
            f"batch holds {groups_per_batch} groups), got {total_groups!r}."
        )
    return total_groups


class GroupCollectorBase:
    """A resumable iterator over batches of trajectory groups, with checkpointable randomness.

    Iteration resumes where it stopped: ``iteration`` counts the batches produced so far, a
    new ``iter(collector)`` continues from it, and the collector is exhausted once
    ``iteration == len(collector) == total_groups // groups_per_batch``.
    ``state_dict()`` / ``load_state_dict()`` save and restore the counter and the noise
    generator (plus a subclass's entries), as tensors and plain data only, so a restored
    collector produces bitwise the batches an uninterrupted run would (on CPU).

    Args:
        policy: the sampling policy (its weights are not part of the collector's state).
        reward_fn: see :data:`RewardFn`.

    Keyword Args:
        contexts: ``[N, ...]`` tensor or TensorDict of contexts, or None (unconditional).
        groups_per_batch: G, an integer in ``[1, N]`` (default: all N contexts; required
            without contexts). With contexts, a random subset of G contexts is drawn per batch
            when G < N (all N, in order, otherwise).
        total_groups: groups to produce in all, a positive multiple of G (default: one batch,
            G): ``total_groups // G`` batches.
        generator: a ``torch.Generator`` that the collector uses (and advances) itself.
        seed: seeds the collector's own generator instead. With neither, the own generator is
            seeded from torch's global RNG (so ``torch.manual_seed`` still makes a run reproducible).
        generator_device: device of the own generator (default CPU).
        keys: where the batches are written (default :class:`~torchrl_tmpo.data.CollectorKeys`).
        total_iterations: deprecated, batches to produce: use ``total_groups = total_iterations * G``.

    Raises:
        TypeError: if a size or ``seed`` is not an integer, ``generator`` is not a
            ``torch.Generator``, or an argument is passed by both its name and its deprecated name.
        ValueError: if both ``generator`` and ``seed`` are given, ``groups_per_batch`` is missing
            without contexts or out of range, or ``total_groups`` is not a positive multiple of it.
    """

    def __init__(
        self,
        policy,
        reward_fn: RewardFn,
        *,
        contexts=None,
        groups_per_batch: int | None = None,
        total_groups: int | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        generator_device: torch.device | str | None = None,
        keys: CollectorKeys | None = None,
        total_iterations: int | None = None,
    ) -> None:
        owner = type(self).__name__
        groups_per_batch = check_integer("groups_per_batch", groups_per_batch, minimum=1, allow_none=True)
        if contexts is None:
            if groups_per_batch is None:
                raise ValueError(f"{owner} without contexts needs groups_per_batch (the groups per batch).")
        else:
            num_contexts = condition_batch_size(contexts, None)
            if groups_per_batch is None:
                groups_per_batch = num_contexts
            elif groups_per_batch > num_contexts:
                raise ValueError(f"groups_per_batch={groups_per_batch} exceeds the {num_contexts} contexts.")
        if total_iterations is not None:
            renamed_argument(owner, "total_groups", total_groups, "total_iterations", total_iterations,
                             hint=" (total_groups = total_iterations * groups_per_batch)", stacklevel=4)
            total_groups = check_integer("total_iterations", total_iterations, minimum=1) * groups_per_batch
        total_groups = checked_total_groups(groups_per_batch if total_groups is None else total_groups,
                                            groups_per_batch)
        if generator is not None and seed is not None:
            raise ValueError("give either generator= or seed=, not both (seed= seeds the collector's own generator).")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}.")
        self.policy, self.contexts, self.reward_fn = policy, contexts, reward_fn
        self.groups_per_batch, self.total_groups = groups_per_batch, total_groups
        # Always own a generator (unless one is given) so that state_dict captures every random
        # draw; torch's global RNG would be shared with, and advanced by, everything else.
        self.generator = generator if generator is not None else torch.Generator(device=generator_device or "cpu")
        if generator is None:
            if seed is None:
                seed = int(torch.randint(0, 2**62, (), dtype=torch.long))  # reproducible under torch.manual_seed
            self.set_seed(seed)
        self.iteration = 0
        self.keys = keys if keys is not None else CollectorKeys()

    def set_keys(self, **renamed: NestedKey):
        """Renames entries of the produced batches; returns ``self``.

        Args:
            **renamed: fields of :class:`~torchrl_tmpo.data.CollectorKeys` and their new keys.

        Raises:
            ValueError: on a name that is not a field of ``CollectorKeys``.
        """
        self.keys = replace_keys(self.keys, **renamed)
        return self

    @property
    def frames(self) -> int:
        """Trajectory groups yielded so far (``iteration * groups_per_batch``; TorchRL's frames)."""
        return self.iteration * self.groups_per_batch

    @property
    def total_iterations(self) -> int:
        """Deprecated: ``len(collector)``, the batches to produce (``total_groups // groups_per_batch``)."""
        warnings.warn(f"{type(self).__name__}.total_iterations is deprecated: use len(collector) (the batches, "
                      "total_groups // groups_per_batch); the old name will be removed in the next release.",
                      DeprecationWarning, stacklevel=2)
        return len(self)

    def set_seed(self, seed: int) -> int:
        """Reseeds the noise / context-order generator (``generator.manual_seed(seed)``).

        ``iteration`` is unchanged.

        Returns:
            ``seed + 1``, the next free seed (TorchRL's convention: seed another object with it;
            the collector draws everything from this one seed).

        Raises:
            TypeError: if ``seed`` is not an integer.
        """
        seed = check_integer("seed", seed)
        self.generator.manual_seed(seed)
        return seed + 1

    _EXTRA_STATE_KEYS: tuple[str, ...] = ()
    """The entries :meth:`_extra_state` adds to :meth:`state_dict` (required by :meth:`load_state_dict`)."""

    def _extra_state(self) -> dict:
        """A subclass's own checkpoint entries (tensors and plain data), keyed by ``_EXTRA_STATE_KEYS``."""
        return {}

    def _load_extra_state(self, state: dict) -> None:
        """Restores :meth:`_extra_state` (``state`` holds its keys, checked present)."""

    def state_dict(self) -> dict:
        """Everything a restart needs to continue the same random stream, as plain data and tensors.

        Returns:
            ``{"iteration": int, "generator": ByteTensor, ...}``: the number of batches produced
            so far, ``generator.get_state()`` and a subclass's entries. ``torch.save`` it and load
            it back with ``torch.load(path, weights_only=True)``. The policy's weights are not
            included.
        """
        return {"iteration": self.iteration, "generator": self.generator.get_state(), **self._extra_state()}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`: the next batch is the one the saved collector would have produced.

        Raises:
            KeyError: if ``state`` lacks an entry of :meth:`state_dict`.
            TypeError: if ``state["iteration"]`` is not an integer or ``state["generator"]``
                not a uint8 tensor.
            ValueError: if ``state["iteration"]`` is outside ``[0, len(collector)]``.
        """
        expected = ["iteration", "generator", *self._EXTRA_STATE_KEYS]
        missing = [key for key in expected if key not in state]
        if missing:
            raise KeyError(f"{type(self).__name__} state is missing {missing}; it has {sorted(state)}.")
        iteration = check_integer('state["iteration"]', state["iteration"], minimum=0)
        if iteration > len(self):
            raise ValueError(
                f'state["iteration"]={iteration} exceeds the {len(self)} batches of this collector '
                f"(total_groups={self.total_groups} // groups_per_batch={self.groups_per_batch})."
            )
        generator_state = state["generator"]
        if not isinstance(generator_state, Tensor) or generator_state.dtype != torch.uint8:
            raise TypeError(
                f'state["generator"] must be a uint8 tensor (generator.get_state()), got {generator_state!r}.'
            )
        self.generator.set_state(generator_state)
        self._load_extra_state(state)
        self.iteration = iteration

    def shutdown(self) -> None:
        """Releases nothing (no workers, no env): here for the interface of TorchRL's collectors."""

    def __len__(self) -> int:
        """The batches to produce: ``total_groups // groups_per_batch``."""
        return self.total_groups // self.groups_per_batch

    def __iter__(self) -> Iterator[TensorDict]:
        total = len(self)
        while self.iteration < total:
            iteration = self.iteration
            progress = iteration / max(total - 1, 1)
            batch = self._collect(iteration, progress)
            # Counted after the batch is complete (a failed batch is not counted) and before the
            # yield: a state_dict taken while the caller holds this batch resumes with the next one.
            self.iteration = iteration + 1
            yield batch

    def _collect(self, iteration: int, progress: float) -> TensorDict:
        """One batch (batch ``[G]``) for the given iteration; ``progress = iteration / (len(self) - 1)``."""
        raise NotImplementedError

    def _context_batch(self):
        """This batch's contexts: all of them, or a random subset of ``groups_per_batch`` (None without contexts)."""
        if self.contexts is None:
            return None
        size = condition_batch_size(self.contexts, None)
        if self.groups_per_batch >= size:
            return self.contexts
        index = torch.randperm(size, generator=self.generator, device=self.generator.device)[: self.groups_per_batch]
        if self.contexts.device is not None:  # a TensorDict may have no device
            index = index.to(self.contexts.device)
        return self.contexts[index]
