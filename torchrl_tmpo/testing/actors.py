"""Compatibility home of the toy policies (now :mod:`torchrl_tmpo.toys`) and the deprecated
:func:`random_groups` (groups now come from :class:`~torchrl_tmpo.collectors.IndependentGroupCollector`)."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from tensordict import TensorDict

from torchrl_tmpo.toys import GaussianStepActor, HistogramPolicy

__all__ = ["GaussianStepActor", "HistogramPolicy", "random_groups"]


def random_groups(
    actor: GaussianStepActor,
    num_groups: int,
    group_size: int,
    steps: int,
    *,
    generator: torch.Generator | None = None,
    reward_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
    reduction: str = "sum",
) -> TensorDict:
    """Deprecated: ``steps`` chained Gaussian steps per trajectory from one random start state per
    group, in the group layout (one batch of an
    :class:`~torchrl_tmpo.collectors.IndependentGroupCollector`).

    Replace with::

        starts = torch.randn(num_groups, actor.event_dim, generator=generator)
        collector = IndependentGroupCollector(actor, reward_fn, num_groups, group_size, contexts=starts,
                                              generator=generator,
                                              sample_kwargs={"num_steps": steps, "reduction": reduction})
        td = next(iter(collector))

    The reward defaults to the first coordinate of the final state; the transitions record
    ``"log_prob"`` with ``reduction`` and its code ``"log_prob_reduction"``.

    Examples:
        >>> import warnings
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore", DeprecationWarning)
        ...     td = random_groups(GaussianStepActor(), num_groups=2, group_size=4, steps=3, reduction="mean")
        >>> td["transitions"].batch_size, td["trajectories", "path_index"].shape
        (torch.Size([2, 12]), torch.Size([2, 4, 3]))
        >>> td["transitions", "log_prob_reduction"].unique().tolist()  # LOG_PROB_REDUCTION_CODES["mean"]
        [1]
    """
    warnings.warn(
        "random_groups is deprecated: build groups with torchrl_tmpo.collectors.IndependentGroupCollector "
        "(contexts = one start state per group, sample_kwargs={'num_steps': steps}).",
        DeprecationWarning,
        stacklevel=2,
    )
    # Imported here: the collectors import modules, which a bare `import torchrl_tmpo.testing` should not need.
    from torchrl_tmpo.collectors.independent_group_collector import IndependentGroupCollector

    starts = torch.randn(num_groups, actor.event_dim, generator=generator)  # one shared start per group
    collector = IndependentGroupCollector(
        actor, reward_fn or (lambda final: final[..., 0]), num_groups, group_size, contexts=starts,
        generator=generator, sample_kwargs={"num_steps": steps, "reduction": reduction},
    )
    return next(iter(collector))
