"""The two-pass exact gradient: forward without a graph, backward in micro-batches.

Because ``dL / d l(u)`` is a known coefficient per transition (``transition_credit``),
the gradient of a loss that is linear in the per-transition terms equals the
gradient of ``sum_u coef_u * term_u`` evaluated chunk by chunk. :func:`two_pass_loss`
packages that as an ordinary differentiable tensor: its value comes from a
no-grad pass, and calling ``.backward()`` on it recomputes the transitions in
micro-batches, so peak memory is that of one micro-batch whatever K and U are.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

__all__ = ["two_pass_loss"]


class _TwoPassGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, backward_fn, num_values, *values_and_params):
        ctx.backward_fn = backward_fn
        ctx.num_values = num_values
        ctx.num_params = len(values_and_params) - num_values
        return tuple(value.detach().clone() for value in values_and_params[:num_values])

    @staticmethod
    def backward(ctx, *grad_outputs):
        param_grads = ctx.backward_fn(grad_outputs)
        return (None, None, *([None] * ctx.num_values), *param_grads)


def two_pass_loss(
    values: Sequence[Tensor],
    params: Sequence[Tensor],
    backward_fn: Callable[[tuple[Tensor, ...]], Sequence[Tensor | None]],
) -> tuple[Tensor, ...]:
    """Wraps precomputed loss values so that their gradient comes from ``backward_fn``.

    Args:
        values: scalar loss values computed without a graph.
        params: the tensors the gradient flows to (the actor's parameters that
            require grad).
        backward_fn: called once during backward with the incoming gradient of each
            value; returns one gradient (or ``None``) per entry of ``params``.

    Returns:
        One tensor per value, equal to it, differentiable w.r.t. ``params``.

    Examples:
        >>> weight = torch.nn.Parameter(torch.tensor(2.0))
        >>> x = torch.arange(4.0)
        >>> def backward_fn(grads):  # d/dw of sum(w * x), recomputed in two chunks
        ...     total = torch.zeros(())
        ...     for chunk in x.split(2):
        ...         with torch.enable_grad():
        ...             total = total + torch.autograd.grad((weight * chunk).sum() * grads[0], weight)[0]
        ...     return [total]
        >>> with torch.no_grad():
        ...     value = (weight * x).sum()
        >>> (loss,) = two_pass_loss([value], [weight], backward_fn)
        >>> loss.backward()
        >>> loss.item(), weight.grad.item()
        (12.0, 6.0)
    """
    return _TwoPassGradient.apply(backward_fn, len(values), *values, *params)
