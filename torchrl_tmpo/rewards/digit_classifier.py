"""A small CNN classifier of 8x8 digits: the judge behind the correctness reward and the feature metric.

:class:`DigitClassifier` maps images ``[*B, 1, 8, 8]`` in ``[-1, 1]`` to class logits and exposes
its penultimate features (:meth:`DigitClassifier.features`, the DINOv2 role of the feature
diversity metric). :func:`train_digit_classifier` fits it on scikit-learn's digits in seconds;
:func:`load_or_train_digit_classifier` does so at first use and caches the weights in a file.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from torchrl_tmpo.checks import atomic_file
from torchrl_tmpo.rewards.digits import (
    DIGIT_IMAGE_SHAPE,
    DIGIT_NUM_CLASSES,
    load_digits_images,
)

__all__ = ["DigitClassifier", "DigitClassifierTraining", "load_or_train_digit_classifier", "train_digit_classifier"]

_CACHE_FORMAT = 1


class DigitClassifier(nn.Module):
    """CNN over ``[*B, 1, 8, 8]`` images: two 3x3 convolutions, a 2x2 max-pool, two linear layers.

    Pixels are first clipped to the data range ``[-1, 1]`` (as a decoded image would be), so
    generated samples that overshoot are judged like saturated images.

    Args:
        channels: channels of the two convolutions.
        feature_dim: width of the penultimate layer (:meth:`features`).
        num_classes: number of classes.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> classifier = DigitClassifier()
        >>> images = torch.rand(2, 3, 1, 8, 8) * 2 - 1
        >>> classifier(images).shape, classifier.features(images).shape
        (torch.Size([2, 3, 10]), torch.Size([2, 3, 64]))
    """

    def __init__(self, channels: tuple[int, int] = (16, 32), feature_dim: int = 64,
                 num_classes: int = DIGIT_NUM_CLASSES) -> None:
        super().__init__()
        first, second = channels
        self.channels, self.feature_dim, self.num_classes = (first, second), feature_dim, num_classes
        self.body = nn.Sequential(
            nn.Conv2d(DIGIT_IMAGE_SHAPE[0], first, 3, padding=1), nn.ReLU(),
            nn.Conv2d(first, second, 3, padding=1), nn.ReLU(),
            nn.MaxPool2d(2), nn.Flatten(),
            nn.Linear(second * (DIGIT_IMAGE_SHAPE[1] // 2) * (DIGIT_IMAGE_SHAPE[2] // 2), feature_dim), nn.ReLU(),
        )
        self.head = nn.Linear(feature_dim, num_classes)

    def _check_images(self, images: torch.Tensor) -> None:
        if images.ndim < 4 or tuple(images.shape[-3:]) != DIGIT_IMAGE_SHAPE:
            raise ValueError(
                f"DigitClassifier reads images of shape [*B, {', '.join(map(str, DIGIT_IMAGE_SHAPE))}]; "
                f"got shape {tuple(images.shape)}."
            )

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """Penultimate features ``[*B, feature_dim]`` (after the ReLU) of images ``[*B, 1, 8, 8]``."""
        self._check_images(images)
        batch = images.shape[:-3]
        flat = images.reshape(-1, *DIGIT_IMAGE_SHAPE).clamp(-1.0, 1.0)
        return self.body(flat).reshape(*batch, self.feature_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Class logits ``[*B, num_classes]`` of images ``[*B, 1, 8, 8]``."""
        return self.head(self.features(images))

    def config(self) -> dict[str, object]:
        """The constructor arguments, as plain data (stored beside cached weights)."""
        return {"channels": list(self.channels), "feature_dim": self.feature_dim, "num_classes": self.num_classes}


@dataclass(frozen=True)
class DigitClassifierTraining:
    """How :func:`train_digit_classifier` fits the classifier.

    Attributes:
        epochs: passes over the training images.
        batch_size: images per Adam step.
        learning_rate: Adam's learning rate.
        heldout_fraction: fraction of the data (a seeded random subset) kept out of training
            to measure accuracy.
        seed: seeds the initialization, the split and the batch order (the global RNG is
            left as it was).
    """

    epochs: int = 10
    batch_size: int = 128
    learning_rate: float = 1e-2
    heldout_fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DigitClassifierTraining.{name} must be a positive int; got {value!r}.")
        if not self.learning_rate > 0:
            raise ValueError(f"DigitClassifierTraining.learning_rate must be positive; got {self.learning_rate!r}.")
        if not 0 < self.heldout_fraction < 1:
            raise ValueError(
                f"DigitClassifierTraining.heldout_fraction must be in (0, 1); got {self.heldout_fraction!r}."
            )


def train_digit_classifier(training: DigitClassifierTraining = DigitClassifierTraining(),
                           classifier: DigitClassifier | None = None) -> tuple[DigitClassifier, float]:
    """Fits a :class:`DigitClassifier` on scikit-learn's digits by cross-entropy (CPU, seconds).

    Args:
        training: the settings (:class:`DigitClassifierTraining`).
        classifier: the network to train (default: a new ``DigitClassifier()``, initialized
            from ``training.seed``).

    Returns:
        ``(classifier in eval mode, accuracy on the held-out images)``.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("sklearn")
        >>> classifier, accuracy = train_digit_classifier(DigitClassifierTraining(epochs=1))
        >>> 0.0 <= accuracy <= 1.0
        True
    """
    data = load_digits_images()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(training.seed)
        classifier = DigitClassifier() if classifier is None else classifier
        generator = torch.Generator().manual_seed(training.seed)
        order = torch.randperm(len(data.labels), generator=generator)
        num_heldout = max(1, round(training.heldout_fraction * len(order)))
        heldout, train = order[:num_heldout], order[num_heldout:]
        optimizer = torch.optim.Adam(classifier.parameters(), lr=training.learning_rate)
        classifier.train()
        for _ in range(training.epochs):
            for batch in train[torch.randperm(len(train), generator=generator)].split(training.batch_size):
                loss = nn.functional.cross_entropy(classifier(data.images[batch]), data.labels[batch])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
    classifier.eval()
    with torch.no_grad():
        predicted = classifier(data.images[heldout]).argmax(-1)
    return classifier, (predicted == data.labels[heldout]).float().mean().item()


def _cache_path(cache_dir: str | os.PathLike, training: DigitClassifierTraining) -> Path:
    settings = "_".join(f"{key}{value}" for key, value in asdict(training).items())
    return Path(cache_dir) / f"digit_classifier_v{_CACHE_FORMAT}_{settings}.pt"


def load_or_train_digit_classifier(cache_dir: str | os.PathLike,
                                   training: DigitClassifierTraining = DigitClassifierTraining()) -> DigitClassifier:
    """The trained classifier of ``training``: read from ``cache_dir``, or trained and cached there.

    The file is named after every training setting, so different settings never share a
    file; it holds tensors and plain data only (weights, constructor config, held-out
    accuracy), is written to a temporary file and renamed (a kill during the write leaves no
    partial file) and read with ``torch.load(weights_only=True)``.

    Args:
        cache_dir: folder of the cache (created if needed).
        training: the settings (:class:`DigitClassifierTraining`).

    Returns:
        The classifier in eval mode, on CPU; its held-out accuracy is ``classifier.heldout_accuracy``.

    Raises:
        ValueError: if the cached file does not hold a classifier of this format.

    Examples:
        >>> import pytest, tempfile
        >>> _ = pytest.importorskip("sklearn")
        >>> cache = tempfile.mkdtemp()
        >>> first = load_or_train_digit_classifier(cache, DigitClassifierTraining(epochs=1))
        >>> again = load_or_train_digit_classifier(cache, DigitClassifierTraining(epochs=1))  # read back
        >>> torch.equal(first.head.weight, again.head.weight), again.heldout_accuracy == first.heldout_accuracy
        (True, True)
    """
    path = _cache_path(cache_dir, training)
    if path.exists():
        stored = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(stored, dict) or stored.get("format") != _CACHE_FORMAT:
            raise ValueError(f"{path} is not a digit classifier cache of format {_CACHE_FORMAT}; delete it to retrain.")
        config = stored["config"]
        classifier = DigitClassifier(tuple(config["channels"]), config["feature_dim"], config["num_classes"])
        classifier.load_state_dict(stored["state_dict"])
        classifier.eval()
        accuracy = stored["heldout_accuracy"]
    else:
        classifier, accuracy = train_digit_classifier(training)
        with atomic_file(path) as file:
            torch.save({"format": _CACHE_FORMAT, "config": classifier.config(), "state_dict": classifier.state_dict(),
                        "heldout_accuracy": accuracy, "training": asdict(training)}, file)
    classifier.heldout_accuracy = accuracy
    return classifier
