"""The two-pass exact gradient: forward without a graph, backward in micro-batches.

Once the per-transition terms ``l(u)`` are known, ``dL / d l(u)`` is a known coefficient per
transition (the losses take it with autograd, w.r.t. a detached leaf of the terms:
:class:`~torchrl_tmpo.objectives.TrajectoryGroupLoss`), so the gradient of the loss w.r.t.
the parameters equals the gradient of ``sum_u coef_u * term_u``, evaluated chunk by chunk.
:func:`two_pass_loss` packages that as an ordinary differentiable tensor: its value comes
from a no-grad pass, and calling ``.backward()`` on it recomputes the transitions in
micro-batches, so peak memory is that of one micro-batch whatever K and U are.

:func:`linear_two_pass_loss` is the generic form both group losses use: given, for each
loss value, a per-transition term function (``actor.log_prob``, a per-transition KL) and
the coefficient of each transition's term (``d value / d term_u``, known after the no-grad
pass), it returns the values wired to :func:`linear_terms_gradient`. The loss need not be
linear in the terms: by the chain rule its gradient is always expressible by such
coefficients, as long as it depends on the parameters only through the terms.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torch import Tensor

__all__ = ["LinearTerm", "chunked_apply", "linear_terms_gradient", "linear_two_pass_loss", "two_pass_loss"]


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


class LinearTerm(NamedTuple):
    """One loss value's per-transition term and its coefficients (:func:`linear_two_pass_loss`).

    Attributes:
        fn: maps a flat TensorDict of transitions (batch ``[n]``) to their terms ``[n]``
            (e.g. ``actor.log_prob``), differentiable w.r.t. the parameters.
        coefficient: ``[N]`` detached ``d value / d term_u`` of each row the gradient runs
            over (the rows of ``index``, or every row of the flattened transitions).
    """

    fn: Callable[[TensorDictBase], Tensor]
    coefficient: Tensor


def chunked_apply(
    fn: Callable[[TensorDictBase], Tensor],
    transitions: TensorDictBase,
    chunk_size: int | None = None,
    index: Tensor | None = None,
) -> Tensor:
    """``fn`` on the rows ``index`` of the flattened ``transitions``, ``chunk_size`` rows at a time.

    Args:
        fn: per-transition function, flat TensorDict ``[n]`` -> ``[n]``.
        transitions: TensorDict of any batch shape; its rows are those of ``reshape(-1)``.
        chunk_size: at most this many rows per call (None: one call).
        index: ``[n]`` long row indices (None: every row, in order).

    Returns:
        ``[n]``: ``fn``'s values concatenated in row order (``[N]`` without ``index``).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"x": torch.arange(6.0).reshape(2, 3)}, [2, 3])
        >>> calls = []
        >>> def double(chunk):
        ...     calls.append(chunk.batch_size[0])
        ...     return 2 * chunk["x"]
        >>> chunked_apply(double, td, chunk_size=2, index=torch.tensor([0, 4, 5])), calls
        (tensor([ 0.,  8., 10.]), [2, 1])
    """
    flat = transitions.reshape(-1)
    num_rows = flat.batch_size[0] if index is None else index.shape[0]
    if chunk_size is None or chunk_size >= num_rows:
        return fn(flat if index is None else flat[index])
    pieces = []
    for start in range(0, num_rows, chunk_size):
        rows = slice(start, start + chunk_size) if index is None else index[start : start + chunk_size]
        pieces.append(fn(flat[rows]))
    return torch.cat(pieces)


def linear_terms_gradient(
    transitions: TensorDictBase,
    terms: Sequence[LinearTerm],
    params: Sequence[Tensor],
    chunk_size: int,
    index: Tensor | None = None,
    scales: Sequence[Tensor | float] | None = None,
    *,
    skip_inactive: bool = True,
) -> list[Tensor]:
    """Gradient of ``sum_j scales[j] * sum_u terms[j].coefficient[u] * terms[j].fn(u)``, chunk by chunk.

    Rows whose every scaled coefficient is 0 contribute nothing and are not recomputed
    (uninformative groups, clipped ratios, backward calls that reach one value only); the
    others are recomputed ``chunk_size`` at a time, each chunk's graph freed before the next.
    One host sync (finding those rows); with ``skip_inactive=False`` none: every row is
    recomputed, in order.

    Args:
        transitions: TensorDict of any batch shape (rows of ``reshape(-1)``).
        terms: the per-transition terms and their coefficients.
        params: tensors to differentiate w.r.t.
        chunk_size: rows per recomputation.
        index: ``[n]`` long rows the coefficients refer to (None: every row).
        scales: one multiplier per term (e.g. the incoming gradient of its loss value).
        skip_inactive: skip the rows whose every coefficient is 0 (one host sync to find them).

    Returns:
        One gradient per parameter (zeros where no term reaches it).

    Examples:
        >>> from tensordict import TensorDict
        >>> weight = torch.nn.Parameter(torch.tensor(3.0))
        >>> td = TensorDict({"x": torch.tensor([1.0, 2.0, 4.0])}, [3])
        >>> term = LinearTerm(lambda chunk: weight * chunk["x"], torch.tensor([1.0, 0.0, 0.5]))
        >>> linear_terms_gradient(td, [term], [weight], chunk_size=1)  # 1 * 1 + 0.5 * 4
        [tensor(3.)]
        >>> linear_terms_gradient(td, [term], [weight], chunk_size=2, skip_inactive=False)  # no host sync
        [tensor(3.)]
    """
    flat = transitions.reshape(-1)
    scales = [1.0] * len(terms) if scales is None else list(scales)
    coefficients = [scale * term.coefficient.reshape(-1) for scale, term in zip(scales, terms)]
    if skip_inactive:
        # Transitions whose every coefficient is zero contribute nothing: skip them.
        active = torch.stack(torch.broadcast_tensors(*coefficients)).ne(0).any(0).nonzero().squeeze(-1)
        chunks = active.split(chunk_size)
    else:
        num_rows = flat.batch_size[0] if index is None else index.shape[0]
        chunks = [slice(start, start + chunk_size) for start in range(0, num_rows, chunk_size)]
    grads = [torch.zeros_like(p) for p in params]
    for positions in chunks:
        chunk = flat[positions if index is None else index[positions]]
        with torch.enable_grad():
            objective = sum(
                (coefficient[positions] * term.fn(chunk)).sum() for coefficient, term in zip(coefficients, terms)
            )
            chunk_grads = torch.autograd.grad(objective, params, allow_unused=True)
        for total, grad in zip(grads, chunk_grads):
            if grad is not None:
                total.add_(grad)
    return grads


def linear_two_pass_loss(
    values: Sequence[Tensor],
    terms: Sequence[LinearTerm],
    transitions: TensorDictBase,
    params: Sequence[Tensor],
    chunk_size: int,
    index: Tensor | None = None,
    *,
    skip_inactive: bool = True,
) -> tuple[Tensor, ...]:
    """:func:`two_pass_loss` for losses whose gradient is linear in per-transition terms.

    ``values[j]`` (computed without a graph) gets the gradient
    ``sum_u terms[j].coefficient[u] * grad terms[j].fn(u)``, recomputed ``chunk_size``
    transitions at a time (:func:`linear_terms_gradient`).

    Args:
        values: scalar loss values, one per term.
        terms: :class:`LinearTerm` of each value.
        transitions: the transitions the terms are evaluated on (rows of ``reshape(-1)``).
        params: tensors the gradient flows to.
        chunk_size: transitions per recomputation.
        index: ``[n]`` long rows the coefficients refer to (None: every row).
        skip_inactive: as in :func:`linear_terms_gradient` (False: the backward reads nothing
            back to the host).

    Returns:
        One differentiable tensor per value, as :func:`two_pass_loss`.

    Examples:
        >>> from tensordict import TensorDict
        >>> weight = torch.nn.Parameter(torch.tensor(2.0))
        >>> td = TensorDict({"x": torch.arange(4.0)}, [4])
        >>> with torch.no_grad():  # loss = sum_u (w x_u)^2 / 2: d loss / d term_u = term_u
        ...     term_values = weight * td["x"]
        ...     value = (term_values**2).sum() / 2
        >>> (loss,) = linear_two_pass_loss([value], [LinearTerm(lambda c: weight * c["x"], term_values)],
        ...                                td, [weight], chunk_size=3)
        >>> loss.backward()
        >>> loss.item(), weight.grad.item()  # w * sum x^2
        (28.0, 28.0)
    """
    if len(values) != len(terms):
        raise ValueError(f"linear_two_pass_loss needs one term per value, got {len(values)} and {len(terms)}.")

    def backward_fn(grad_outputs):
        return linear_terms_gradient(transitions, terms, params, chunk_size, index, scales=grad_outputs,
                                     skip_inactive=skip_inactive)

    return two_pass_loss(values, params, backward_fn)
