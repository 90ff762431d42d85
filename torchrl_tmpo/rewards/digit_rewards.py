"""Rewards of generated 8x8 digits, as TensorDictModules: correctness (GenEval role) and stroke preference (PickScore role).

* :class:`DigitCorrectnessReward`: the probability a trained :class:`DigitClassifier` gives the
  prompted digit; near-binary, since the classifier is confident on most images.
* :class:`StrokeReward`: a smooth, continuous statistic of the ink (stroke thickness or
  contrast), in ``[0, 1]``, that knows nothing of the prompt.

Both read a sample entry ``[*B, 1, 8, 8]`` (the final latent: the latents are the pixels
here) and write ``[*B]`` under their ``out_key``; :class:`ScheduledRewardMix` combines them.
They are deterministic and computed without a graph (rewards are detached by the losses).
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_tmpo.rewards.digit_classifier import DigitClassifier
from torchrl_tmpo.rewards.digits import DIGIT_IMAGE_SHAPE

__all__ = ["DigitCorrectnessReward", "StrokeReward"]

_STROKE_STATISTICS = ("thickness", "contrast")


def _read_images(tensordict: TensorDictBase, key: NestedKey, owner: str) -> torch.Tensor:
    images = tensordict.get(key, None)
    if images is None:
        present = sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))
        raise KeyError(f"{owner} reads images from {key!r}, which the tensordict does not hold; its keys are {present}.")
    if images.ndim < 3 or tuple(images.shape[-3:]) != DIGIT_IMAGE_SHAPE or not images.is_floating_point():
        raise ValueError(
            f"{owner} reads floating-point images of shape [*B, {', '.join(map(str, DIGIT_IMAGE_SHAPE))}] from "
            f"{key!r}; got shape {tuple(images.shape)}, dtype {images.dtype}."
        )
    return images


class DigitCorrectnessReward(TensorDictModuleBase):
    """``softmax(classifier(image))[label]``: the probability of the prompted digit (GenEval's role).

    Args:
        classifier: a trained :class:`~torchrl_tmpo.rewards.DigitClassifier` (e.g. from
            :func:`~torchrl_tmpo.rewards.load_or_train_digit_classifier`); it is put in eval mode
            and frozen.
        sample_key: the images ``[*B, 1, 8, 8]`` (pixels clipped to ``[-1, 1]`` by the classifier).
        label_key: the prompted digits ``[*B]``, integers in ``0 ... num_classes - 1``.
        out_key: where the reward ``[*B]`` in ``[0, 1]`` is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_tmpo.envs import DigitClassifier
        >>> reward = DigitCorrectnessReward(DigitClassifier())  # untrained here, for shapes only
        >>> td = TensorDict(sample=torch.zeros(2, 3, 1, 8, 8), label=torch.zeros(2, 3, dtype=torch.long), batch_size=[2, 3])
        >>> reward(td)["reward"].shape
        torch.Size([2, 3])
    """

    def __init__(self, classifier: DigitClassifier, *, sample_key: NestedKey = "sample", label_key: NestedKey = "label",
                 out_key: NestedKey = "reward") -> None:
        super().__init__()
        if not isinstance(classifier, DigitClassifier):
            raise TypeError(f"DigitCorrectnessReward needs a DigitClassifier; got {type(classifier).__name__}.")
        self.classifier = classifier.eval().requires_grad_(False)
        self.sample_key, self.label_key, self.out_key = sample_key, label_key, out_key
        self.in_keys = [sample_key, label_key]
        self.out_keys = [out_key]

    def score(self, images: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """The reward of images ``[*B, 1, 8, 8]`` prompted with ``labels [*B]``, as ``[*B]``."""
        if labels.is_floating_point() or labels.is_complex() or labels.dtype == torch.bool:
            raise TypeError(f"{self.label_key!r} must hold integer digit labels; got dtype {labels.dtype}.")
        if labels.shape != images.shape[:-3]:
            raise ValueError(
                f"{self.label_key!r} has shape {tuple(labels.shape)} but the images {self.sample_key!r} have batch "
                f"shape {tuple(images.shape[:-3])}: one label per image."
            )
        num_classes = self.classifier.num_classes
        if labels.numel() and (labels.min() < 0 or labels.max() >= num_classes):
            bad = labels[(labels < 0) | (labels >= num_classes)][0].item()
            raise ValueError(f"{self.label_key!r} holds the label {bad}, outside 0 ... {num_classes - 1}.")
        with torch.no_grad():
            probabilities = self.classifier(images).softmax(-1)
        return probabilities.gather(-1, labels.unsqueeze(-1)).squeeze(-1)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """The classifier's penultimate features ``[*B, feature_dim]`` (for the feature diversity metric)."""
        with torch.no_grad():
            return self.classifier.features(images)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        images = _read_images(tensordict, self.sample_key, type(self).__name__)
        labels = tensordict.get(self.label_key, None)
        if labels is None:
            raise KeyError(f"DigitCorrectnessReward reads the prompted digit from {self.label_key!r}, which is missing.")
        tensordict.set(self.out_key, self.score(images, labels))
        return tensordict


class StrokeReward(TensorDictModuleBase):
    """A smooth statistic of an image's ink, in ``[0, 1]``: the continuous preference reward (PickScore's role).

    Each pixel's ink is ``sigmoid(x / temperature)`` (background -1 -> ~0, full ink +1 -> ~1):

    * ``"thickness"``: the mean ink over the 64 pixels (bolder strokes score higher);
    * ``"contrast"``: the mean of ``(2 ink - 1)^2 = tanh(x / (2 temperature))^2`` (crisp
      black-or-white pixels score higher, grey ones lower).

    Args:
        statistic: ``"thickness"`` or ``"contrast"``.
        temperature: softness of the ink in pixel units (``> 0``).
        sample_key: the images ``[*B, 1, 8, 8]``.
        out_key: where the reward ``[*B]`` is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> images = torch.stack([torch.full((1, 8, 8), -1.0), torch.full((1, 8, 8), 1.0)])
        >>> td = StrokeReward("thickness")(TensorDict(sample=images, batch_size=[2]))
        >>> [round(value, 3) for value in td["reward"].tolist()]
        [0.018, 0.982]
    """

    def __init__(self, statistic: Literal["thickness", "contrast"] = "thickness", *, temperature: float = 0.25,
                 sample_key: NestedKey = "sample", out_key: NestedKey = "reward") -> None:
        super().__init__()
        if statistic not in _STROKE_STATISTICS:
            raise ValueError(f"statistic must be one of {_STROKE_STATISTICS}; got {statistic!r}.")
        if not temperature > 0:
            raise ValueError(f"temperature must be positive; got {temperature!r}.")
        self.statistic, self.temperature = statistic, temperature
        self.sample_key, self.out_key = sample_key, out_key
        self.in_keys = [sample_key]
        self.out_keys = [out_key]

    def score(self, images: torch.Tensor) -> torch.Tensor:
        """The reward of images ``[*B, 1, 8, 8]``, as ``[*B]``."""
        ink = torch.sigmoid(images / self.temperature)
        value = ink if self.statistic == "thickness" else (2 * ink - 1).square()
        return value.flatten(-3).mean(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        images = _read_images(tensordict, self.sample_key, type(self).__name__)
        with torch.no_grad():
            tensordict.set(self.out_key, self.score(images))
        return tensordict
