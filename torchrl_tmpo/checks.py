"""Argument checks and the atomic file writer, in one neutral place every package may import.

One error type per kind of mistake, one wording:

* a value of the wrong *type* (a float where a count is expected, a bool as a count) raises
  ``TypeError``: ``"<name> must be an integer, got 2.5 (float)."``;
* a value of the right type outside its range, not finite, or not among the choices raises
  ``ValueError``: ``"<name> must be an integer >= 1, got 0."``,
  ``"<name> must be a finite number > 0, got nan."``, ``"<name> must be one of ('a', 'b'), got 'c'."``.

Tensor checks are *deferred* (:data:`DeferredCheck`): their verdicts stay on the device and
:func:`raise_first_failure` reads them all back in one host synchronization.

This module imports nothing of ``torchrl_tmpo`` (``tests/test_dependencies.py``).
"""

from __future__ import annotations

import contextlib
import math
import numbers
import os
import tempfile
from collections.abc import Callable, Collection, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import torch

__all__ = [
    "DeferredCheck",
    "atomic_file",
    "check_choice",
    "check_integer",
    "check_number",
    "non_finite_check",
    "raise_first_failure",
]


def check_integer(name: str, value: Any, minimum: int | None = None, *, allow_none: bool = False) -> int | None:
    """``value`` as an ``int`` if it is an integer (not a bool) ``>= minimum``; raises otherwise.

    Args:
        name: how the error message names the argument.
        value: the value to check.
        minimum: the smallest value accepted (``None``: no bound).
        allow_none: accept (and return) ``None``.

    Raises:
        TypeError: if ``value`` is not an integer (floats such as ``2.0`` and bools are refused).
        ValueError: if ``value < minimum``.

    Examples:
        >>> check_integer("num_steps", 4, minimum=1)
        4
        >>> check_integer("num_steps", 2.5)
        Traceback (most recent call last):
        ...
        TypeError: num_steps must be an integer, got 2.5 (float).
        >>> check_integer("group_size", 1, minimum=2)
        Traceback (most recent call last):
        ...
        ValueError: group_size must be an integer >= 2, got 1.
    """
    if value is None and allow_none:
        return None
    # bool is an Integral subclass, but True as a count or an index is almost always a bug.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        expected = "an integer or None" if allow_none else "an integer"
        raise TypeError(f"{name} must be {expected}, got {value!r} ({type(value).__name__}).")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}.")
    return int(value)


def check_number(
    name: str,
    value: Any,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    strict: bool = False,
    allow_none: bool = False,
) -> float | None:
    """``value`` as a finite ``float`` within ``[minimum, maximum]`` (open bounds with ``strict``).

    Args:
        name: how the error message names the argument.
        value: a real number (a one-element tensor is read with ``float``).
        minimum: the lower bound (``None``: none).
        maximum: the upper bound (``None``: none).
        strict: exclude the bounds themselves (``minimum=0, strict=True`` means ``> 0``).
        allow_none: accept (and return) ``None``.

    Raises:
        TypeError: if ``value`` is not a real number (bools are refused).
        ValueError: if it is not finite or lies outside the bounds.

    Examples:
        >>> check_number("learning_rate", 1e-3, minimum=0, strict=True)
        0.001
        >>> check_number("clip_epsilon", 0.0, minimum=0, strict=True)
        Traceback (most recent call last):
        ...
        ValueError: clip_epsilon must be a finite number > 0, got 0.0.
        >>> check_number("fraction", 1.5, minimum=0, maximum=1, strict=True)
        Traceback (most recent call last):
        ...
        ValueError: fraction must be a finite number in (0, 1), got 1.5.
    """
    if value is None and allow_none:
        return None
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_complex():
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        expected = "a real number or None" if allow_none else "a real number"
        raise TypeError(f"{name} must be {expected}, got {value!r} ({type(value).__name__}).")
    number = float(value)
    below = minimum is not None and (number <= minimum if strict else number < minimum)
    above = maximum is not None and (number >= maximum if strict else number > maximum)
    if not math.isfinite(number) or below or above:
        raise ValueError(f"{name} must be a finite number{_range_words(minimum, maximum, strict)}, got {value!r}.")
    return number


def _range_words(minimum: float | None, maximum: float | None, strict: bool) -> str:
    if minimum is not None and maximum is not None:
        left, right = ("(", ")") if strict else ("[", "]")
        return f" in {left}{minimum:g}, {maximum:g}{right}"
    if minimum is not None:
        return f" {'>' if strict else '>='} {minimum:g}"
    if maximum is not None:
        return f" {'<' if strict else '<='} {maximum:g}"
    return ""


def check_choice(name: str, value: Any, choices: Collection) -> Any:
    """``value`` if it is one of ``choices``; raises ``ValueError`` naming them otherwise.

    Examples:
        >>> check_choice("reduction", "sum", ("sum", "mean"))
        'sum'
        >>> check_choice("reduction", "max", ("sum", "mean"))
        Traceback (most recent call last):
        ...
        ValueError: reduction must be one of ('sum', 'mean'), got 'max'.
    """
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}.")
    return value


DeferredCheck = tuple[torch.Tensor, Callable[[], str]]
"""A value check whose verdict is still on the device: ``(bad, message)``, where ``bad``
is a boolean tensor (any true element fails the check) and ``message()`` builds the
error text, called only on failure."""


def raise_first_failure(checks: Sequence[DeferredCheck], flags: Sequence[torch.Tensor] = ()) -> list[bool]:
    """Runs deferred checks and reads extra boolean flags with a single host sync.

    Every ``bool(tensor)`` on an accelerator waits for it; a batch validated entry by
    entry would stall once per check. Here all verdicts are stacked and read at once;
    the messages (which sync again) are built only on the error path.

    Args:
        checks: ``(bad, message)`` pairs; the first whose ``bad`` has a true element raises.
        flags: scalar boolean tensors to read back along with the verdicts.

    Returns:
        The flags as Python bools.

    Raises:
        ValueError: with the message of the first failing check.

    Examples:
        >>> values = torch.tensor([1.0, -2.0])
        >>> raise_first_failure([(values < -5, lambda: "too small")], [values.gt(0).all()])
        [False]
        >>> raise_first_failure([(values < 0, lambda: "negative value")])
        Traceback (most recent call last):
        ...
        ValueError: negative value
    """
    verdicts = [bad.any() for bad, _ in checks] + [flag.reshape(()).bool() for flag in flags]
    if not verdicts:
        return []
    device = verdicts[0].device
    read = torch.stack([verdict.to(device) for verdict in verdicts]).tolist()
    for failed, (_, message) in zip(read, checks):
        if failed:
            raise ValueError(message())
    return read[len(checks):]


def _non_finite_message(tensor: torch.Tensor, name: str, requirement: str) -> str:
    bad = ~torch.isfinite(tensor)
    first = tuple(int(i) for i in bad.nonzero()[0].tolist())
    return (
        f"{name} has {int(bad.sum())} non-finite value(s) out of {tensor.numel()} "
        f"(first at index {first}: {tensor.detach()[first].item()}); {requirement}."
    )


def non_finite_check(tensor: torch.Tensor, name: str, requirement: str) -> DeferredCheck:
    """A deferred check that ``tensor`` holds no NaN or infinity (see :func:`raise_first_failure`).

    Examples:
        >>> bad, message = non_finite_check(torch.tensor([0.0, float("nan")]), "'reward'", "rewards must be finite")
        >>> bool(bad.any()), message()
        (True, "'reward' has 1 non-finite value(s) out of 2 (first at index (1,): nan); rewards must be finite.")
    """
    return ~torch.isfinite(tensor), lambda: _non_finite_message(tensor, name, requirement)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Opens a temporary file beside ``path``; on a clean exit it is synced and renamed over ``path``.

    Readers see the old file or the new one, never half of one; on an exception (a kill
    during the write included) the temporary file is removed and ``path`` is untouched.
    The folder is created if needed. Every writer of this library goes through it.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "notes.txt"
        >>> with atomic_file(path, "w") as file:
        ...     _ = file.write("done")
        >>> path.read_text()
        'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, mode) as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)  # atomic on POSIX and Windows
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
