"""scikit-learn's bundled 8x8 digits as image tensors: the data of the laptop-scale T2I task.

The "prompt" of a digits image is its class: :func:`load_digits_images` returns 1797 grey
images ``[N, 1, 8, 8]`` in ``[-1, 1]`` (background -1, full ink +1) and their labels. The data
ships inside scikit-learn, so nothing is downloaded.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["DIGIT_IMAGE_SHAPE", "DIGIT_NUM_CLASSES", "DigitsData", "load_digits_images"]

DIGIT_IMAGE_SHAPE = (1, 8, 8)
"""One digits image: one channel of 8 x 8 pixels."""

DIGIT_NUM_CLASSES = 10
"""The ten digits 0 ... 9."""

_MAX_PIXEL = 16.0  # scikit-learn's digits are integers 0 ... 16 (counts of inked pixels in 4x4 blocks)


class DigitsData(NamedTuple):
    """Digits images and their classes.

    Attributes:
        images: ``[N, 1, 8, 8]`` floating point in ``[-1, 1]`` (``pixel / 8 - 1``).
        labels: ``[N]`` int64 in ``0 ... 9``.
    """

    images: torch.Tensor
    labels: torch.Tensor


def load_digits_images(dtype: torch.dtype = torch.float32) -> DigitsData:
    """scikit-learn's digits (``sklearn.datasets.load_digits``) as ``[N, 1, 8, 8]`` images in ``[-1, 1]``.

    The bundled data (1797 images, 10 classes, offline) is scaled from its integer range
    ``0 ... 16`` by ``pixel / 8 - 1``, so an empty pixel is exactly -1 and a full one +1.

    Args:
        dtype: floating-point dtype of the images.

    Returns:
        :class:`DigitsData` ``(images [1797, 1, 8, 8], labels [1797] int64)``, in scikit-learn's order.

    Raises:
        ImportError: if scikit-learn is not installed.
        TypeError: if ``dtype`` is not a floating-point dtype.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("sklearn")
        >>> data = load_digits_images()
        >>> data.images.shape, data.labels.shape, data.labels[:5].tolist()
        (torch.Size([1797, 1, 8, 8]), torch.Size([1797]), [0, 1, 2, 3, 4])
        >>> data.images.min().item(), data.images.max().item()
        (-1.0, 1.0)
    """
    if not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating-point dtype; got {dtype}.")
    try:
        from sklearn.datasets import load_digits
    except ImportError as err:
        raise ImportError(
            "load_digits_images needs scikit-learn (its bundled digits data): pip install scikit-learn."
        ) from err
    digits = load_digits()
    images = torch.as_tensor(digits.images, dtype=torch.float64)
    images = (images / (_MAX_PIXEL / 2) - 1.0).to(dtype).reshape(-1, *DIGIT_IMAGE_SHAPE)
    labels = torch.as_tensor(digits.target, dtype=torch.long)
    return DigitsData(images, labels)
