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


_SECOND_BACKWARD = (
    "Trying to backward through the two-pass (micro_batch) loss a second time: its gradient "
    "was already accumulated into the parameters, and another pass would add it again. Call "
    "backward() once (on the sum of the loss terms), or, to accumulate on purpose as with an "
    "ordinary graph, pass retain_graph=True to the earlier backward."
)


class _TwoPassGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, backward_fn, num_values, *values_and_params):
        values = values_and_params[:num_values]
        ctx.backward_fn = backward_fn
        ctx.num_values = num_values
        ctx.num_params = len(values_and_params) - num_values
        ctx.value_like = [(value.shape, value.dtype, value.device) for value in values]
        ctx.differentiated = [False] * num_values
        # Outputs not being differentiated then arrive as None, not zeros: backward can tell
        # which values a given backward() call is about.
        ctx.set_materialize_grads(False)
        # Saved only as a probe: PyTorch frees saved tensors after a backward without
        # retain_graph=True, which is how a later backward learns whether it may run again.
        ctx.save_for_backward(*values)
        return tuple(value.detach().clone() for value in values)

    @staticmethod
    def backward(ctx, *grad_outputs):
        requested = [index for index, grad in enumerate(grad_outputs) if grad is not None]
        try:
            ctx.saved_tensors
            graph_retained = True
        except RuntimeError:  # freed by an earlier backward that did not retain the graph
            graph_retained = False
        if not graph_retained and any(ctx.differentiated[index] for index in requested):
            raise RuntimeError(_SECOND_BACKWARD)
        for index in requested:
            ctx.differentiated[index] = True
        grad_outputs = tuple(
            torch.zeros(shape, dtype=dtype, device=device) if grad is None else grad
            for grad, (shape, dtype, device) in zip(grad_outputs, ctx.value_like)
        )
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
        backward_fn: called at each backward with the incoming gradient of each value
            (zeros for the values that backward does not reach); returns one gradient
            (or ``None``) per entry of ``params``.

    Returns:
        One tensor per value, equal to it, differentiable w.r.t. ``params``. Like an
        ordinary graph, each value can be differentiated once unless the earlier
        backward passed ``retain_graph=True``: a second ``backward()`` raises a
        ``RuntimeError`` instead of silently adding the gradient again. Values can be
        differentiated in separate calls (``losses[0].backward(); losses[1].backward()``).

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
        >>> loss.backward()
        Traceback (most recent call last):
        ...
        RuntimeError: Trying to backward through the two-pass (micro_batch) loss a second time: ...
    """
    return _TwoPassGradient.apply(backward_fn, len(values), *values, *params)
