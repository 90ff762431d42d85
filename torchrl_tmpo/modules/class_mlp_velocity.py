"""A class-conditional MLP velocity over small images: the fast stand-in for a diffusers transformer."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.checks import check_integer
from torchrl_tmpo.modules.velocity_nets import sinusoidal_time_embedding

__all__ = ["ClassConditionalMLPVelocity"]


class ClassConditionalMLPVelocity(nn.Module):
    """``velocity = net(x [B, *event], t [B], labels [B])``: an MLP on the flattened image, the time
    embedding and a learned class embedding.

    The same call as :class:`~torchrl_tmpo.modules.DiffusersVelocity` with a
    :class:`~torchrl_tmpo.modules.ClassPromptEmbedding` (the condition is the class labels), so a
    class-conditional example can swap a transformer for this network.

    Args:
        event_shape: shape of one sample, e.g. ``(1, 8, 8)``.
        num_classes: number of classes (labels ``0 ... num_classes - 1``).
        hidden: width of the two hidden layers.
        time_dim: size of the sinusoidal time embedding.
        class_dim: size of the learned class embedding.
        label_key: where the labels are when the condition is a TensorDict.

    Raises:
        TypeError: if a size is not an integer.
        ValueError: on a size < 1; in ``forward``, on a batch or label of the wrong shape
            or range (the message names it).

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> net = ClassConditionalMLPVelocity((1, 8, 8), num_classes=10, hidden=32)
        >>> net(torch.randn(3, 1, 8, 8), torch.rand(3), torch.tensor([0, 4, 9])).shape
        torch.Size([3, 1, 8, 8])
    """

    def __init__(self, event_shape: Sequence[int], num_classes: int, *, hidden: int = 256, time_dim: int = 32,
                 class_dim: int = 16, label_key: NestedKey = "label") -> None:
        super().__init__()
        self.event_shape = tuple(
            check_integer(f"event_shape[{i}]", size, minimum=1) for i, size in enumerate(event_shape)
        )
        num_classes, hidden, time_dim, class_dim = (
            check_integer(name, value, minimum=1)
            for name, value in (("num_classes", num_classes), ("hidden", hidden), ("time_dim", time_dim),
                                ("class_dim", class_dim))
        )
        self.num_classes, self.time_dim, self.label_key = num_classes, time_dim, label_key
        event_dim = math.prod(self.event_shape)
        self.class_embedding = nn.Embedding(num_classes, class_dim)
        self.net = nn.Sequential(
            nn.Linear(event_dim + time_dim + class_dim, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, event_dim),
        )

    def _labels(self, cond: Tensor | TensorDictBase, batch: int) -> Tensor:
        labels = cond.get(self.label_key, None) if isinstance(cond, TensorDictBase) else cond
        if not isinstance(labels, Tensor):
            raise TypeError(
                f"ClassConditionalMLPVelocity needs class labels [B] (a tensor, or a TensorDict holding "
                f"{self.label_key!r}); got {type(cond).__name__}."
            )
        if labels.ndim == 2 and labels.shape[-1] == 1:
            labels = labels.squeeze(-1)
        if labels.shape != (batch,) or labels.is_floating_point() or labels.dtype == torch.bool:
            raise ValueError(f"class labels must be integers of shape [{batch}]; got {labels.dtype} of shape "
                             f"{tuple(labels.shape)}.")
        if labels.numel() and (labels.min() < 0 or labels.max() >= self.num_classes):
            bad = labels[(labels < 0) | (labels >= self.num_classes)][0].item()
            raise ValueError(f"class label {bad} is outside 0 ... {self.num_classes - 1}.")
        return labels.long()

    def forward(self, x: Tensor, t: Tensor, cond: Tensor | TensorDictBase) -> Tensor:
        """The velocity, shaped like ``x`` (``[B, *event_shape]``)."""
        if tuple(x.shape[1:]) != self.event_shape:
            raise ValueError(f"expected x of shape [B, {', '.join(map(str, self.event_shape))}]; got {tuple(x.shape)}.")
        batch = x.shape[0]
        if t.ndim == 0:
            t = t.expand(batch)
        inputs = [x.flatten(1), sinusoidal_time_embedding(t, self.time_dim).to(x.dtype),
                  self.class_embedding(self._labels(cond, batch)).to(x.dtype)]
        return self.net(torch.cat(inputs, -1)).reshape(x.shape)
