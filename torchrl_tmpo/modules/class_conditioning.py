"""Class labels as a diffusers transformer's "prompt": learned token and pooled embeddings per class.

A class-conditional image model (the digits task: the prompt is the digit) needs what a text
encoder gives a Flux / SD3 transformer, ``prompt_embeds [B, S, joint_attention_dim]`` and
``pooled_prompt_embeds [B, pooled_projection_dim]``. :class:`ClassPromptEmbedding` learns one of
each per class; passed as ``DiffusersVelocity(transformer, cond_encoder=...)`` it turns the
sampler's condition (the labels, ``[B]`` int64) into those embeddings inside the velocity call,
so transitions record only the labels and the embedding trains with the transformer.
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import nn

from torchrl_tmpo.checks import check_integer

__all__ = ["ClassPromptEmbedding"]


class ClassPromptEmbedding(nn.Module):
    """Maps class labels ``[B]`` to a TensorDict of prompt embeddings for :class:`DiffusersVelocity`.

    Each class has ``sequence_length`` learned token embeddings (``prompt_embeds``) and one
    pooled embedding (``pooled_prompt_embeds``), initialized ``N(0, init_std^2)``.

    Args:
        num_classes: number of classes (labels ``0 ... num_classes - 1``).
        joint_attention_dim: the transformer's ``config.joint_attention_dim``.
        pooled_projection_dim: the transformer's ``config.pooled_projection_dim``.
        sequence_length: tokens per class (S).
        label_key: where the labels are when the condition is a TensorDict (a plain tensor
            condition is the labels themselves).
        prompt_embeds_key: key of the token embeddings in the output (match
            ``DiffusersVelocity(prompt_embeds_key=...)``).
        pooled_prompt_embeds_key: key of the pooled embedding in the output.
        init_std: standard deviation of the initial embeddings.

    Examples:
        >>> import pytest
        >>> diffusers = pytest.importorskip("diffusers")
        >>> from torchrl_tmpo.modules import DiffusersVelocity
        >>> _ = torch.manual_seed(0)
        >>> transformer = diffusers.SD3Transformer2DModel(
        ...     sample_size=8, patch_size=2, in_channels=1, num_layers=1, attention_head_dim=8,
        ...     num_attention_heads=2, joint_attention_dim=32, caption_projection_dim=16,
        ...     pooled_projection_dim=16, out_channels=1, pos_embed_max_size=8)
        >>> embedding = ClassPromptEmbedding.for_transformer(transformer, num_classes=10)
        >>> embedding(torch.tensor([3, 7]))["prompt_embeds"].shape
        torch.Size([2, 1, 32])
        >>> net = DiffusersVelocity(transformer, cond_encoder=embedding)
        >>> net(torch.randn(2, 1, 8, 8), torch.tensor([0.9, 0.4]), torch.tensor([3, 7])).shape
        torch.Size([2, 1, 8, 8])
    """

    def __init__(self, num_classes: int, joint_attention_dim: int, pooled_projection_dim: int, *,
                 sequence_length: int = 1, label_key: NestedKey = "label",
                 prompt_embeds_key: NestedKey = "prompt_embeds",
                 pooled_prompt_embeds_key: NestedKey = "pooled_prompt_embeds", init_std: float = 1.0) -> None:
        super().__init__()
        num_classes, joint_attention_dim, pooled_projection_dim, sequence_length = (
            check_integer(name, value, minimum=1)
            for name, value in (("num_classes", num_classes), ("joint_attention_dim", joint_attention_dim),
                                ("pooled_projection_dim", pooled_projection_dim), ("sequence_length", sequence_length))
        )
        self.num_classes, self.sequence_length = num_classes, sequence_length
        self.label_key = label_key
        self.prompt_embeds_key, self.pooled_prompt_embeds_key = prompt_embeds_key, pooled_prompt_embeds_key
        self.prompt_embeds = nn.Parameter(init_std * torch.randn(num_classes, sequence_length, joint_attention_dim))
        self.pooled_prompt_embeds = nn.Parameter(init_std * torch.randn(num_classes, pooled_projection_dim))

    @classmethod
    def for_transformer(cls, transformer: nn.Module, num_classes: int, **kwargs) -> ClassPromptEmbedding:
        """An embedding sized for a diffusers Flux / SD3 transformer (its ``config`` dims)."""
        config = transformer.config
        return cls(num_classes, config.joint_attention_dim, config.pooled_projection_dim, **kwargs)

    def labels(self, cond: torch.Tensor | TensorDictBase) -> torch.Tensor:
        """The validated labels ``[B]`` of a condition (a label tensor, or a TensorDict holding ``label_key``)."""
        if isinstance(cond, TensorDictBase):
            labels = cond.get(self.label_key, None)
            if labels is None:
                present = sorted(map(str, cond.keys(include_nested=True, leaves_only=True)))
                raise KeyError(f"ClassPromptEmbedding reads the class from {self.label_key!r}; the condition's keys are {present}.")
        elif isinstance(cond, torch.Tensor):
            labels = cond
        else:
            raise TypeError(f"ClassPromptEmbedding needs the labels as a tensor or TensorDict; got {type(cond).__name__}.")
        if labels.is_floating_point() or labels.is_complex() or labels.dtype == torch.bool:
            raise TypeError(f"class labels must be integers; got dtype {labels.dtype}.")
        if labels.ndim == 2 and labels.shape[-1] == 1:
            labels = labels.squeeze(-1)
        if labels.ndim != 1:
            raise ValueError(f"class labels must have shape [B] (or [B, 1]); got shape {tuple(labels.shape)}.")
        if labels.numel() and (labels.min() < 0 or labels.max() >= self.num_classes):
            bad = labels[(labels < 0) | (labels >= self.num_classes)][0].item()
            raise ValueError(f"class label {bad} is outside 0 ... {self.num_classes - 1}.")
        return labels.long()

    def forward(self, cond: torch.Tensor | TensorDictBase) -> TensorDict:
        """``{prompt_embeds_key: [B, S, joint_attention_dim], pooled_prompt_embeds_key: [B, pooled_projection_dim]}``."""
        labels = self.labels(cond)
        return TensorDict({self.prompt_embeds_key: self.prompt_embeds[labels],
                           self.pooled_prompt_embeds_key: self.pooled_prompt_embeds[labels]},
                          batch_size=labels.shape)
