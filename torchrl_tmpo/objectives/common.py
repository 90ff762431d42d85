"""The core of the group losses: keys, layout reading, actor scoring, reference KL, ``micro_batch``.

A loss over trajectory groups subclasses :class:`TrajectoryGroupLoss` and writes its forward
math, :meth:`TrajectoryGroupLoss.loss_terms`, once: the core reads and validates the batch,
scores the transitions, adds the reference KL, and derives the two-pass (``micro_batch``)
gradient from that same function with autograd.
"""

from __future__ import annotations

import inspect
import operator
import warnings
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, TypeVar

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from torchrl_tmpo.checks import (
    DeferredCheck,
    check_choice,
    check_integer,
    check_number,
    non_finite_check,
    raise_first_failure,
)
from torchrl_tmpo.data.keys import TORCHRL_SAMPLE_LOG_PROB_KEYS
from torchrl_tmpo.data.shared_step_grouping import keep_step_grouping, shared_step_grouping
from torchrl_tmpo.data.trajectory_groups import (
    LOG_PROB_REDUCTION_CODES,
    MissingEntryError,
    TrajectoryGroupKeys,
    group_by_id,
    read_layout,
)
from torchrl_tmpo.objectives.functional import (
    _statistics_dtype,
    gaussian_kl,
    indistinguishable_groups,
    informative_groups,
    path_scores,
    used_transitions,
)
from torchrl_tmpo.objectives.two_pass import LinearTerm, chunked_apply, linear_two_pass_loss

__all__ = ["VALIDATION_MODES", "GroupBatch", "TrajectoryGroupLoss", "batch_constant"]

_SCORE_REDUCTIONS = ("sum", "mean")
_TRUST_REGION_MODES = ("mask", "lagrange")
#: Bounds of the trust region's Lagrange multiplier (``trust_region_mode="lagrange"``).
TRUST_REGION_MULTIPLIER_BOUNDS = (1e-6, 1e6)
VALIDATION_MODES = ("always", "once_per_batch", "first_batch", "never")
"""When a loss checks the values of its batches (the ``validate`` argument of every loss):

* ``"always"`` (default): every forward validates its batch and the actor's scores (two host reads;
  ``micro_batch`` adds one per ``backward()``).
* ``"once_per_batch"``: each batch is validated once (its entries by
  :meth:`~TrajectoryGroupLoss.cache_batch` or its first forward, the actor's scores by its first
  forward) and what the loss derived from it is recorded on the batch; the later forwards on that
  same batch (PPO-style epochs) validate nothing and read nothing back.
* ``"first_batch"``: the first batch the loss runs a forward on is validated as with
  ``"once_per_batch"`` (a wiring check: keys, shapes, reductions, values), the others never are.
* ``"never"``: no value check and no host read in any forward.

See :class:`TrajectoryGroupLoss` (*Validation and the fast path*) for what a record holds and when
it is discarded."""

_UNCACHED_BEHAVIOUR = (
    "{loss}: the behaviour moments of the trust region could not be cached in this batch ({why}), so each "
    "forward recomputes them from the current actor and the trust region compares the policy with itself "
    "(KL 0: no constraint). Call loss.cache_behaviour_moments(batch) right after collection, before locking "
    "the batch, storing it in a replay buffer or splitting it, and regroup a flat layout once with "
    "torchrl_tmpo.data.group_by_id. (Warned once per loss.)"
)

_IDENTICAL_TRAJECTORIES = (
    "{loss}: every group of this batch is uninformative because its K trajectories are identical "
    "(equal rewards and equal scores), so the loss and its gradient are 0. Is the policy sampling "
    "deterministically? A TorchRL ProbabilisticActor left in a deterministic exploration mode "
    "(ExplorationType.DETERMINISTIC / MODE / MEAN, e.g. inside set_exploration_type) returns its mode "
    "K times; collect under set_exploration_type(ExplorationType.RANDOM). (Warned once per loss.)"
)


class GroupBatch(NamedTuple):
    """The validated entries of one trajectory-group batch, as :meth:`TrajectoryGroupLoss.loss_terms` gets them.

    Attributes:
        transitions: sub-TensorDict of batch ``[*groups, U]``.
        reward: ``[*groups, K]`` floating-point rewards, detached.
        path_index: ``[*groups, K, L]`` long.
        path_weight: ``[*groups, K, L]``, finite, ``>= 0``, positive somewhere on every path.
        sample_log_prob: ``[*groups, U]`` recorded log-densities, detached and finite
            (None unless the loss reads them).
        informative: ``[*groups]`` boolean, ``max R - min R > reward_eps`` (computed once
            here; every later use reads this mask).
        used: ``[*groups, U]`` boolean, transitions some path reads with a non-zero weight.
        used_index: ``[num_used]`` long indices of the used transitions in
            ``transitions.reshape(-1)``, or None when every transition is scored.
        num_used: how many transitions are used: a Python int read back in the validation
            sync, or a 0-dim long tensor where it was not read back (``mask_unused``).
        reference_scores: ``[*groups, K]`` path scores of the reference actor's log-densities
            (detached, checked finite), for the losses that read them; None otherwise.
        mask_unused: True where the count of used transitions was not read back (a forward
            with ``validate="never"`` on a batch without a record): every transition is then
            scored and the unused ones are masked out with ``used`` (``used_index`` is None).
        sync_free: True on the fast path: this forward reads nothing back to the host, so
            it skips the checks of the actor's scores, and a ``micro_batch`` backward
            recomputes every transition instead of searching for those with a non-zero
            coefficient.
        memo: the per-batch constants of the fast path (:func:`batch_constant`), kept with
            the batch's record for its later forwards; None: computed on every forward.
    """

    transitions: TensorDictBase
    reward: torch.Tensor
    path_index: torch.Tensor
    path_weight: torch.Tensor
    sample_log_prob: torch.Tensor | None
    informative: torch.Tensor
    used: torch.Tensor
    used_index: torch.Tensor | None
    num_used: int | torch.Tensor
    reference_scores: torch.Tensor | None = None
    mask_unused: bool = False
    sync_free: bool = False
    memo: dict | None = None


_Value = TypeVar("_Value")


def _tensor_version(tensor: torch.Tensor) -> int | None:
    """The version counter, which every in-place change of the tensor (or of a view of it) increments."""
    try:
        return tensor._version
    except RuntimeError:  # an inference tensor has none (and is read-only outside inference mode)
        return None


def _state(values: Sequence[object]) -> tuple:
    """What :func:`_same_state` compares of some values: tensors by identity and version counter,
    anything else (None, numbers, strings, dtypes) by ``==``."""
    tensors = tuple(value for value in values if isinstance(value, torch.Tensor))
    plain = tuple(None if isinstance(value, torch.Tensor) else value for value in values)
    return tensors, tuple(map(_tensor_version, tensors)), plain


def _same_state(recorded: tuple, current: tuple) -> bool:
    """Whether two :func:`_state` are equal. Tensors are never compared with ``==`` (elementwise, and a
    host read to use)."""
    return (recorded[1] == current[1] and recorded[2] == current[2] and len(recorded[0]) == len(current[0])
            and all(map(operator.is_, recorded[0], current[0])))


def batch_constant(batch: GroupBatch, name: str, compute: Callable[[], _Value], *depends_on: Any) -> _Value:
    """``compute()``, once per batch on the fast path (memoized in ``batch.memo``), else on every call.

    For the values of a loss's forward that depend on the batch and on ``depends_on`` only (the
    loss's coefficients and settings), never on the actor's parameters: the matching loss's
    target, the group advantages, the reference's path scores. A tensor in ``depends_on`` (a
    schedulable buffer) is compared by identity and version counter, so an in-place update such
    as ``loss.beta = 0.5`` recomputes the value; anything else by ``==``.

    Args:
        batch: the forward's batch; without a ``memo`` (``validate="always"``), ``compute()`` is
            simply called.
        name: the value's name, unique within a loss.
        compute: computes the value (no argument).
        *depends_on: what the value depends on besides the batch.

    Returns:
        ``compute()``'s value, or the one memoized for the same ``depends_on``.

    Examples:
        >>> batch = GroupBatch(None, torch.zeros(1, 2), None, None, None, None, None, None, 2, memo={})
        >>> calls = []
        >>> def double():
        ...     calls.append(1)
        ...     return 2 * batch.reward
        >>> beta = torch.tensor(1.0)
        >>> _ = batch_constant(batch, "doubled", double, beta), batch_constant(batch, "doubled", double, beta)
        >>> len(calls)  # computed once
        1
        >>> beta.fill_(2.0)  # an in-place update: the memo is stale
        tensor(2.)
        >>> _ = batch_constant(batch, "doubled", double, beta)
        >>> len(calls)
        2
    """
    memo = batch.memo
    if memo is None:
        return compute()
    state = _state(depends_on)
    memoized = memo.get(name)
    if memoized is not None and _same_state(memoized[0], state):
        return memoized[1]
    value = compute()
    memo[name] = (state, value)
    return value


@dataclass(eq=False)
class _BatchRecord:
    """What a loss derived from one batch object, for its later forwards (see ``validate``).

    Attributes:
        signature: the loss settings the batch was read with (keys, reduction, reward_eps, ...).
        entries: every leaf of the batch with its version, and the batch sizes (:func:`_batch_state`).
        coefficients: the validated coefficients (``beta``, ...) and their versions (:func:`_state`).
        batch: the :class:`GroupBatch` of the later forwards (``sync_free``, with the memo).
        validated: whether the batch's entries were checked.
        scores_checked: whether a forward checked the actor's scores on it too (the first forward
            after :meth:`~TrajectoryGroupLoss.cache_batch` does).
    """

    signature: tuple
    entries: tuple
    coefficients: tuple
    batch: GroupBatch
    validated: bool
    scores_checked: bool = False


def _batch_state(tensordict: TensorDictBase, transitions_key: NestedKey) -> tuple:
    """Every leaf of a batch with its version counter, and the batch sizes: what a record is made from
    (compared by :func:`_same_state`).

    Any entry replaced, added, removed or modified in place (a view of it included) changes it.
    """
    leaves = tuple(tensordict.values(True, True))
    try:
        versions = tuple([leaf._version for leaf in leaves])
    except (AttributeError, RuntimeError):  # a non-tensor leaf, an inference tensor
        versions = tuple(_tensor_version(leaf) if isinstance(leaf, torch.Tensor) else None for leaf in leaves)
    transitions = tensordict.get(transitions_key, None)
    sizes = (tuple(tensordict.batch_size),
             tuple(transitions.batch_size) if isinstance(transitions, TensorDictBase) else None)
    return leaves, versions, sizes


class _BatchRecords(weakref.WeakKeyDictionary):
    """``loss -> _BatchRecord``, held by the batch object itself (see ``validate``).

    A copy of the batch (``clone``, indexing, ``to``, a replay buffer's sample) is another object and
    starts without records; pickled or deep-copied, the records are dropped.
    """

    def __reduce__(self):
        return (_BatchRecords, ())

    def __deepcopy__(self, memo: dict) -> _BatchRecords:
        return _BatchRecords()


#: The attribute of a batch (TensorDict) object that holds its records; not an entry, so that no
#: copy, replay buffer or concatenation carries it along.
_RECORDS_ATTRIBUTE = "_torchrl_tmpo_batch_records"


def _detached(value: torch.Tensor) -> torch.Tensor:
    """``value.detach()``, without a new tensor for a diagnostic computed without a graph (most are)."""
    return value.detach() if value.requires_grad else value


def _check_and_read(checks: Sequence[DeferredCheck], values: Sequence[torch.Tensor]) -> list[int]:
    """Deferred checks plus integer scalars read back in one host sync.

    As :func:`~torchrl_tmpo.checks.raise_first_failure`, whose flags are booleans; here the
    batch's count of used transitions rides along in the same readback, so that skipping
    unused transitions costs no extra sync.
    """
    verdicts = [bad.any() for bad, _ in checks]
    scalars = [*verdicts, *(value.reshape(()) for value in values)]
    device = scalars[0].device
    if all(scalar.device == device and not scalar.is_floating_point() and not scalar.is_complex()
           for scalar in scalars):
        read = torch.stack(scalars).tolist()  # one op: stack promotes the booleans to the integers' dtype
    else:  # scalars on several devices (or not integers): each moved and cast first
        read = torch.stack([scalar.to(device=device, dtype=torch.long) for scalar in scalars]).tolist()
    for failed, (_, message) in zip(read, checks):
        if failed:
            raise ValueError(message())
    return read[len(checks):]


def _indices_of(mask: torch.Tensor, count: int) -> torch.Tensor:
    """``mask.nonzero()`` of a 1-D mask whose number of true elements is already known: no host sync."""
    try:
        return torch.nonzero_static(mask, size=count).squeeze(-1)
    except (NotImplementedError, RuntimeError):  # a backend without nonzero_static
        return mask.nonzero().squeeze(-1)


def _wrap_hint(actor: nn.Module) -> str:
    """For a bare TorchRL stochastic policy (it has ``get_dist``): how to make it a full actor."""
    if not callable(getattr(actor, "get_dist", None)):
        return ""
    return (
        f" {type(actor).__name__} is a TorchRL stochastic policy: wrap it in torchrl_tmpo.modules.DistributionActor "
        "(log_prob with both reductions, any distribution's action dims reduced, and a reference KL)."
    )


class TrajectoryGroupLoss(LossModule):
    """The core of the losses that read the trajectory-group TensorDict.

    A loss is its forward math alone: a subclass sets :attr:`term_keys` and writes
    :meth:`loss_terms`, which maps the per-transition log-densities (and the trajectory
    scores built from them) to its ``loss_*`` values and detached diagnostics. The core's
    :meth:`forward` reads and validates the batch, scores the used transitions, calls
    :meth:`loss_terms` once, and adds the reference KL (``loss_kl_to_ref``, ``kl_to_ref``)
    when ``kl_to_ref_coeff`` is set. With ``micro_batch`` it calls the same function on a
    detached leaf of the log-densities and takes each ``loss_*`` value's gradient w.r.t. it
    with autograd: those are the per-transition coefficients of the two-pass backward
    (:func:`~torchrl_tmpo.objectives.two_pass.linear_two_pass_loss`), exact because a
    ``loss_*`` value depends on the parameters only through the log-densities. So every
    loss gets ``micro_batch`` for free. ``out_keys`` lists the outputs, and TorchRL's
    ``select_out_keys`` / ``reset_out_keys`` keep some of them.

    The actor is any ``nn.Module`` with
    ``log_prob(transitions[, reduction=...]) -> Tensor`` returning one
    log-density per transition, of shape ``transitions.batch_size``. A reference
    KL additionally needs either ``kl_to(reference_actor, transitions, *, reduction)
    -> Tensor[transitions.batch_size]`` on the actor (used when present: any
    distribution, e.g. :class:`~torchrl_tmpo.modules.DistributionActor`'s closed form
    or Monte Carlo KL) or ``transition_moments(transitions) -> (mean, std)`` on both
    the actor and the reference actor (Gaussian kernels; the KL is then computed here,
    in float32 or wider). A TorchRL stochastic policy (``ProbabilisticActor``) becomes
    such an actor through :class:`~torchrl_tmpo.modules.DistributionActor` (the loss
    cannot wrap it itself: objectives do not import modules); a bare one whose
    ``log_prob`` sums over the action dims also works for ``score_reduction="sum"``
    without a reference KL.

    Every batch is validated once, at the boundary (:meth:`_read_groups`, with one
    host sync for all value checks, and :meth:`_check_scores` once the scores are
    known): a ``ValueError`` naming the key, shape or value is raised for an empty
    batch (G = 0), groups of fewer than two trajectories, non-finite rewards, scores
    or recorded log-densities, negative or non-finite path weights, empty paths, a
    trajectory whose weights are all 0, or a recorded log-density reduced differently
    from ``score_reduction``. Integer and boolean rewards are cast to float and a
    trailing singleton (``[*groups, K, 1]``) is squeezed. A batch whose every group
    holds K identical trajectories (a policy sampling deterministically) triggers a
    ``UserWarning``, once per loss.

    Transitions that no path reads with a non-zero weight (padded queries, finished
    slots) are never scored: ``log_prob`` (and the reference KL) run on the used
    transitions only, in both modes. Host syncs per forward: two (the batch checks with
    the count of used transitions, then the score checks); ``micro_batch`` adds one per
    ``backward()``.

    **Validation and the fast path** (``validate``). By default (``"always"``) every forward
    validates as above. With ``"once_per_batch"`` each batch is validated once: its entries by
    :meth:`cache_batch` (call it right after collection) or by its first forward, the actor's
    scores by its first forward. The loss records on the batch object what it derived from it:
    the outcome, the count and index of the used transitions, the rewards and masks it read,
    the reference's path scores and the per-batch constants of the loss's math (its target,
    the group advantages: :func:`batch_constant`). The later forwards on that same object read
    the record: no value check and no host read, in the forward nor in the backward (the fast
    path), and the same loss values and gradients (bitwise; a ``micro_batch`` backward then
    recomputes every used transition instead of those with a non-zero coefficient, so its
    gradient can differ in the last bits). ``"first_batch"`` validates the first batch
    the loss runs a forward on and no other; ``"never"`` validates none. Without validation,
    :meth:`cache_batch` still reads back the count of used transitions (one host read) so that
    the forwards score those only; a forward on a batch without a record reads nothing and
    scores every transition, the unused ones masked out (their entries must then be valid
    inputs of the actor, as the collectors' padding is). The checks that raise without reading
    a value (missing entries, shapes, dtypes) run whenever a batch is read, in every mode. On
    the fast path a non-finite score (a diverged actor) shows as a NaN loss, not an error.

    A record belongs to the TensorDict object passed and to this loss; it is an attribute of
    the object, not an entry, so no copy, replay buffer or concatenation carries it. It is
    discarded, and the batch read (and validated) again, as soon as any leaf of the batch was
    replaced, added, removed or modified in place (``td[key] = ...``, ``td[key][0] = ...``:
    tensors are compared by identity and version counter, which every in-place change of a
    tensor or of a view of it increments), when ``set_keys``, ``score_reduction``,
    ``reward_eps`` or the reference actor changed, or, in the modes that validate, when a
    validated coefficient (``beta``, ``clip_epsilon``) was updated (``loss.beta = 0.5`` is in
    place). A copy (``clone``, indexing, minibatches, ``to(device)``) is a new batch. What a
    record cannot see: a change through ``tensor.data`` (which bypasses the version counter)
    and inside a non-tensor entry. A flat layout is regrouped once, on its first forward. A
    forward in inference mode records nothing.

    With ``trust_region`` (delta), several epochs on one batch (PPO-style reuse) stay
    within delta nats per transition of the behaviour policy ``pi_b``, the policy that
    collected the batch, instead of fitting the K samples' weights exactly. The distance
    is the exact Gaussian ``KL_u = KL(pi_b(.|u) || pi_theta(.|u))`` of each used
    transition, from the actor's ``transition_moments`` (needed) and the behaviour moments
    ``behaviour_loc`` / ``behaviour_scale`` recorded in the batch, reduced over the event
    dims with ``score_reduction`` and computed in float32 or wider. When the batch lacks
    them, the first forward on it computes them from the current actor (no grad, used
    transitions only) and caches them in the batch, so later epochs compare against the
    collection-time policy: **that first forward must happen before any optimizer step on
    the batch** (:func:`~torchrl_tmpo.trainers.train_step` does this), or call
    :meth:`cache_behaviour_moments` right after collection. Two modes:

    * ``"mask"`` (Flow-DPPO): transitions with ``KL_u > delta`` contribute no gradient
      (their log-density is detached before :meth:`loss_terms`, in both the one-pass and
      the ``micro_batch`` path). Diagnostics ``trust_region_kl`` (mean ``KL_u`` over the
      used transitions) and ``trust_region_masked_fraction``. The mask bounds the gradient,
      not the KL: a masked transition still moves through the parameters it shares with
      the others, and with the momentum of an optimizer such as Adam (plain SGD stops once
      every transition is past delta).
    * ``"lagrange"`` (MPO's M-step): adds ``loss_trust_region = m * mean_u KL_u``,
      differentiable through the current moments, with a multiplier ``m`` (the persistent
      buffer ``trust_region_multiplier``) updated after every forward in training mode with
      grad enabled, by dual ascent in log space::

          m <- clamp(m * 2 ** clamp(KL / delta - 1, -1, 1), 1e-6, 1e6)

      with KL the forward's ``trust_region_kl``. ``KL - delta`` is the gradient of the dual
      function in ``m``; the step is taken on ``log m`` (``m`` stays positive), scaled by
      ``1 / delta`` (the same step for any delta) and clamped to PPO's adaptive-KL factor
      of 2 per update. Its fixed point is ``KL = delta`` exactly, averaged over the forwards
      (PPO's doubling rule has a dead band ``[delta / 1.5, 1.5 delta]`` instead); the first
      forward on a batch measures KL 0 and lowers ``m``, the later epochs raise it while
      they exceed delta. Tensor ops only: no host sync. Diagnostics ``trust_region_kl``
      and ``trust_region_multiplier`` (the value this forward used).

    Args:
        actor: the policy being trained.
        score_reduction: ``"sum"`` (exact density over event dims, the paper) or
            ``"mean"`` (average over event dims, as Flow-GRPO); passed to
            ``actor.log_prob`` as ``reduction=`` and used for the reference KL.
        reference_actor: a frozen copy of the initial policy (optional). It is
            frozen in place (``requires_grad_(False)``) and not returned by
            :meth:`parameters`. A reference sharing parameters with the actor is
            refused unless it declares ``frozen_view_of = actor`` and every shared
            parameter is already frozen (a LoRA actor's adapter-disabled view,
            :class:`~torchrl_tmpo.modules.AdapterDisabledReference`).
        kl_to_ref_coeff: coefficient of ``loss_kl_to_ref`` (None: no KL term).
        reward_eps: informative-group threshold epsilon_R: a group enters the loss
            only if ``max R - min R > reward_eps``.
        micro_batch: if set (a positive int), the two-pass exact gradient
            (:func:`~torchrl_tmpo.objectives.two_pass.linear_two_pass_loss`): the forward
            pass builds no graph and ``backward()`` recomputes at most ``micro_batch``
            transitions at a time. Same gradient, memory flat in K and U. Gradients then
            reach only the actor's parameters (not tensors upstream of the input). As
            with an ordinary graph, a second ``backward()`` raises unless the first
            passed ``retain_graph=True``.
        trust_region: delta (nats per transition, a finite number > 0), or None (no trust
            region). Needs ``actor.transition_moments(transitions) -> (mean, std)``.
        trust_region_mode: ``"mask"`` (default) or ``"lagrange"`` (see above).
        trust_region_multiplier: the initial Lagrange multiplier of ``"lagrange"`` (default
            1.0, within ``[1e-6, 1e6]``); only with ``trust_region_mode="lagrange"``.
        validate: when batches are validated, one of :data:`VALIDATION_MODES`: ``"always"``
            (default), ``"once_per_batch"``, ``"first_batch"`` or ``"never"`` (see above).

    Examples:
        A new loss (here: minus the mean score of each group's best trajectory):

        >>> from torchrl_tmpo.collectors import IndependentGroupCollector
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> class BestOfGroupLoss(TrajectoryGroupLoss):
        ...     term_keys = ("loss_best",)
        ...
        ...     def loss_terms(self, log_prob, scores, batch):
        ...         best = batch.reward.argmax(-1, keepdim=True)
        ...         return {"loss_best": -scores.gather(-1, best).mean()}
        >>> actor = GaussianStepActor(event_dim=2)
        >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
        ...                                       contexts=torch.zeros(2, 2), sample_kwargs={"num_steps": 3})
        >>> td = next(iter(collector))
        >>> one_pass = BestOfGroupLoss(actor)(td)["loss_best"]
        >>> two_pass = BestOfGroupLoss(actor, micro_batch=5)(td)["loss_best"]
        >>> torch.allclose(one_pass, two_pass), two_pass.requires_grad
        (True, True)

        The fast path: a batch validated once (here by :meth:`cache_batch`), whose epochs then
        read nothing back to the host:

        >>> fast = BestOfGroupLoss(actor, validate="once_per_batch")
        >>> batch = fast.cache_batch(td)
        >>> [torch.equal(fast(batch)["loss_best"], one_pass) for epoch in range(2)]
        [True, True]
    """

    term_keys: tuple[str, ...] = ()
    """The keys :meth:`loss_terms` returns, in order; :attr:`out_keys` adds the reference KL's."""

    @dataclass
    class _AcceptedKeys(TrajectoryGroupKeys):
        """Configurable keys (see :class:`~torchrl_tmpo.data.TrajectoryGroupKeys`).

        Attributes:
            transitions: sub-TensorDict of unique transitions, batch ``[G, U]``.
            sample_log_prob: key *inside* ``transitions`` of the sampling-time
                log-density ``[G, U]``. When absent, TorchRL's names are read instead
                (:data:`~torchrl_tmpo.data.keys.TORCHRL_SAMPLE_LOG_PROB_KEYS`: the
                ``"action_log_prob"`` a ``ProbabilisticActor`` writes, then
                ``"sample_log_prob"``), without ``set_keys``; TorchRL records the joint
                log-density, so a loss with ``score_reduction="mean"`` refuses them.
            sample_log_prob_reduction: key *inside* ``transitions`` of the int8 code
                (:data:`~torchrl_tmpo.data.LOG_PROB_REDUCTION_CODES`) of the reduction
                the recorded log-density used (optional). When present, a loss that
                reads the recorded log-density refuses a batch whose code differs
                from its ``score_reduction``.
            episode_reward: ``[G, K]`` rewards (``[G, K, 1]`` is squeezed; integer or
                boolean rewards are cast to float).
            path_index: ``[G, K, L]`` long indices into the U transitions.
            path_weight: ``[G, K, L]`` weights, finite and ``>= 0`` (0 = padding; every
                trajectory needs at least one weight > 0); ones when absent.
            group_id: ``[N]`` group label; when present the input is the flat layout.
            reference_log_prob: key *inside* ``transitions`` of the reference actor's
                log-densities ``[G, U]`` (read by the losses that use them: the anchored
                matching target, Flow-GRPO's KL-in-reward): read when present, written by
                the first forward on a batch without it (and by
                :meth:`~TrajectoryGroupLoss.cache_reference_log_prob`), so further epochs
                over the batch do not rescore the reference. 0 at transitions that no path
                reads with a non-zero weight.
            behaviour_loc: key *inside* ``transitions`` of the mean of the behaviour policy
                (the one that collected the batch) at each transition, ``[*groups, U, *event]``
                with ``*event`` the event shape of the actor's ``transition_moments``; read by a
                loss with ``trust_region``. Read when present; written (with
                ``behaviour_scale``) by the first forward on a batch without it, and by
                :meth:`~TrajectoryGroupLoss.cache_behaviour_moments`, from the actor's
                ``transition_moments`` under no grad: 0 at transitions that no path reads with a
                non-zero weight.
            behaviour_scale: key *inside* ``transitions`` of the behaviour policy's std,
                ``[*groups, U, *event]`` or with singleton event dims (broadcast against
                ``behaviour_loc``), finite and > 0 at the used transitions; 1 at the unused ones
                when written by the loss. Both entries or neither.
        """

        reference_log_prob: NestedKey = "reference_log_prob"
        behaviour_loc: NestedKey = "behaviour_loc"
        behaviour_scale: NestedKey = "behaviour_scale"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor: nn.Module,
        *,
        score_reduction: str = "sum",
        reference_actor: nn.Module | None = None,
        kl_to_ref_coeff: float | None = None,
        reward_eps: float = 1e-6,
        micro_batch: int | None = None,
        trust_region: float | None = None,
        trust_region_mode: str = "mask",
        trust_region_multiplier: float | None = None,
        validate: str = "always",
    ) -> None:
        super().__init__()
        # bool is an int subclass: micro_batch=True would silently mean chunks of 1 (refused).
        micro_batch = check_integer("micro_batch", micro_batch, minimum=1, allow_none=True)
        self.validate = validate
        # validate="first_batch": set once a forward validated its batch and the actor's scores on it.
        self._validated_a_batch = False
        if not callable(getattr(actor, "log_prob", None)):
            raise TypeError(
                f"{type(self).__name__} needs an actor with a log_prob(transitions) method; "
                f"{type(actor).__name__} has none."
            )
        check_choice("score_reduction", score_reduction, _SCORE_REDUCTIONS)
        takes_reduction = "reduction" in inspect.signature(actor.log_prob).parameters
        if score_reduction != "sum" and not takes_reduction:
            raise ValueError(
                f"score_reduction={score_reduction!r} needs actor.log_prob to accept reduction=; "
                f"{type(actor).__name__}.log_prob does not.{_wrap_hint(actor)}"
            )
        check_number("reward_eps", reward_eps, minimum=0)
        self.reward_eps = reward_eps
        self.micro_batch = micro_batch
        self.actor_network = actor
        self.score_reduction = score_reduction
        self._log_prob_kwargs = {"reduction": score_reduction} if takes_reduction else {}
        self._warned_identical_trajectories = False
        self._warned_uncached_behaviour = False
        self._set_reference(actor, reference_actor, kl_to_ref_coeff)
        self._set_trust_region(actor, trust_region, trust_region_mode, trust_region_multiplier)

    def _set_trust_region(
        self,
        actor: nn.Module,
        trust_region: float | None,
        trust_region_mode: str,
        trust_region_multiplier: float | None,
    ) -> None:
        self.trust_region_mode = check_choice("trust_region_mode", trust_region_mode, _TRUST_REGION_MODES)
        self.trust_region = check_number("trust_region", trust_region, minimum=0, strict=True, allow_none=True)
        lagrange = self.trust_region is not None and trust_region_mode == "lagrange"
        if trust_region_multiplier is not None and not lagrange:
            raise ValueError(
                "trust_region_multiplier is the initial multiplier of trust_region_mode='lagrange'; got "
                f"trust_region={trust_region!r}, trust_region_mode={trust_region_mode!r}."
            )
        if self.trust_region is not None and not callable(getattr(actor, "transition_moments", None)):
            raise TypeError(
                "trust_region needs transition_moments(transitions) -> (mean, std) on the actor (the KL to the "
                f"behaviour policy is the Gaussian KL of the transition moments); {type(actor).__name__} has none."
                f"{_wrap_hint(actor)}"
            )
        if not lagrange:
            self.trust_region_multiplier = None
            return
        low, high = TRUST_REGION_MULTIPLIER_BOUNDS
        multiplier = 1.0 if trust_region_multiplier is None else trust_region_multiplier
        multiplier = check_number("trust_region_multiplier", multiplier, minimum=low, maximum=high)
        self.register_buffer("trust_region_multiplier", torch.tensor(multiplier))

    def _set_reference(
        self, actor: nn.Module, reference_actor: nn.Module | None, kl_to_ref_coeff: float | None
    ) -> None:
        if reference_actor is None:
            if kl_to_ref_coeff:
                raise ValueError("kl_to_ref_coeff was given but reference_actor is None.")
            self.reference_actor = None
            self.kl_to_ref_coeff = None
            return
        actor_parameters = {id(p): name for name, p in actor.named_parameters()}
        shared = [actor_parameters[id(p)] for p in reference_actor.parameters() if id(p) in actor_parameters]
        is_frozen_view = getattr(reference_actor, "frozen_view_of", None) is actor
        if reference_actor is actor or (shared and not is_frozen_view):
            raise ValueError(
                "reference_actor shares parameters with the actor; pass a frozen copy "
                "(copy.deepcopy(actor)), or a frozen view of the actor that declares itself with "
                "frozen_view_of = actor (e.g. torchrl_tmpo.modules.AdapterDisabledReference for LoRA)."
            )
        trainable = [name for name in shared if actor.get_parameter(name).requires_grad]
        if trainable:
            raise ValueError(
                f"reference_actor is a frozen view of the actor, but it shares trainable parameters with it "
                f"({trainable[:3]}{' ...' if len(trainable) > 3 else ''}): training would move the reference. "
                "Freeze them (add_lora_adapters does) or pass a frozen copy."
            )
        self.reference_actor = reference_actor.requires_grad_(False)
        if kl_to_ref_coeff is None:  # a reference used only by a subclass (e.g. an anchored target)
            self.kl_to_ref_coeff = None
            return
        if not callable(getattr(actor, "kl_to", None)):
            for module in (actor, reference_actor):
                if not callable(getattr(module, "transition_moments", None)):
                    raise TypeError(
                        "The reference KL needs kl_to(reference_actor, transitions, reduction=) on the actor, or "
                        f"transition_moments(transitions) -> (mean, std) on both actors; {type(module).__name__} "
                        f"has neither.{_wrap_hint(module)}"
                    )
        self.register_coeff_buffer("kl_to_ref_coeff", kl_to_ref_coeff)

    @property
    def validate(self) -> str:
        """When batches are validated, one of :data:`VALIDATION_MODES`; assignable (checked on assignment).

        Examples:
            >>> from torchrl_tmpo import TrajectoryMatchingLoss
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> loss = TrajectoryMatchingLoss(GaussianStepActor(event_dim=2))
            >>> loss.validate
            'always'
            >>> loss.validate = "first_batch"  # e.g. once a first run validated the pipeline
            >>> loss.validate = "sometimes"
            Traceback (most recent call last):
            ...
            ValueError: validate must be one of ('always', 'once_per_batch', 'first_batch', 'never'), got 'sometimes'.
        """
        return self._validate

    @validate.setter
    def validate(self, mode: str) -> None:
        self._validate = check_choice("validate", mode, VALIDATION_MODES)

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def named_parameters(self, prefix: str = "", recurse: bool = True):
        for name, param in super().named_parameters(prefix=prefix, recurse=recurse):
            if not name.startswith(prefix + ("." if prefix else "") + "reference_actor."):
                yield name, param

    # ------------------------------------------------------------------ the loss: forward math only

    def loss_terms(self, log_prob: torch.Tensor, scores: torch.Tensor, batch: GroupBatch) -> dict[str, torch.Tensor]:
        """The loss's forward math: its ``loss_*`` values and diagnostics (subclasses write it).

        Called once per :meth:`forward`, on a validated batch. The ``loss_*`` values must
        depend on the actor's parameters only through ``log_prob`` (and ``scores``, built
        from it): that is what lets the core derive the ``micro_batch`` gradient from this
        function with autograd. The other entries are diagnostics; the core detaches them.

        Args:
            log_prob: ``[*groups, U]`` log-densities of the transitions under the current
                parameters (differentiable); transitions no path reads with a non-zero weight
                are not scored and hold 0 (or :meth:`_unused_log_prob`).
            scores: ``[*groups, K]`` trajectory scores,
                :func:`~torchrl_tmpo.objectives.functional.path_scores` of ``log_prob``
                (checked finite).
            batch: the batch's validated entries (:class:`GroupBatch`).

        Returns:
            A dict of scalar tensors with the keys :attr:`term_keys`.
        """
        raise NotImplementedError(f"{type(self).__name__} must implement loss_terms(log_prob, scores, batch).")

    @property
    def _reads_sample_log_prob(self) -> bool:
        """Whether this loss, as configured, reads the recorded (sampling-time) log-densities."""
        return False

    def _prepare_batch(self, batch: GroupBatch) -> GroupBatch:
        """The batch :meth:`loss_terms` sees (called once per forward, before scoring the actor)."""
        return batch

    def _unused_log_prob(self, batch: GroupBatch) -> torch.Tensor | None:
        """``[*groups, U]`` values held at the unused transitions of ``log_prob`` (None: 0)."""
        return None

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Reads one batch and returns the loss terms, the reference KL terms and diagnostics.

        Args:
            tensordict: the trajectory-group TensorDict (or its flat layout with a group id).

        Returns:
            A TensorDict of scalars with the keys :attr:`out_keys`: ``loss_*`` entries are
            differentiable, the others detached.
        """
        if self.micro_batch is not None:  # chunks are gathered per call: nothing to share, memory to keep low
            return self._forward(tensordict)
        # The actor's and the reference's scorings of the batch share one grouping of its recorded steps.
        with shared_step_grouping():
            return self._forward(tensordict)

    def _forward(self, tensordict: TensorDictBase) -> TensorDict:
        batch, record = self._forward_batch(tensordict)
        batch = self._prepare_batch(batch)
        if batch.memo is not None:  # a recorded batch keeps its grouping: later epochs rescore it without a host read
            keep_step_grouping(batch.memo)
        trust_kl, frozen = self._trust_region_mask(batch)
        if self.micro_batch is None or not torch.is_grad_enabled():
            # Without micro_batch, or without a gradient to build (no_grad, inference_mode):
            # one pass (chunked by micro_batch when set).
            log_prob = self._log_prob(batch)
            if frozen is not None:  # the mask: no gradient through the transitions beyond delta
                log_prob = torch.where(frozen, log_prob.detach(), log_prob)
            terms = self._checked_loss_terms(log_prob, batch)
            reference_kl = self._reference_kl_terms(batch)
            trust = self._trust_region_terms(batch, trust_kl)
        else:
            terms, reference_kl, trust = self._two_pass_terms(batch, trust_kl, frozen)
        # Losses first, then the reference KL and the trust region's, then the diagnostics.
        out = {key: value for key, value in terms.items() if key.startswith("loss_")}
        out.update(reference_kl)
        out.update({key: value for key, value in trust.items() if key.startswith("loss_")})
        out.update({key: _detached(value) for key, value in terms.items() if not key.startswith("loss_")})
        out.update({key: _detached(value) for key, value in trust.items() if not key.startswith("loss_")})
        self._after_forward(out)
        if record is not None:  # kept only now: this forward's checks (the reference scores' included) passed
            record.scores_checked = record.scores_checked or not batch.sync_free
            self._store_record(tensordict, record)
        if not batch.sync_free:  # a validated batch, the actor's scores included
            self._validated_a_batch = True
        return TensorDict(out, batch_size=[])

    # ------------------------------------------------------------------ validation records (the fast path)

    @property
    def _validates_next_batch(self) -> bool:
        """Whether a batch without a record is validated in this loss's ``validate`` mode."""
        mode = self.validate
        return mode in ("always", "once_per_batch") or (mode == "first_batch" and not self._validated_a_batch)

    def _read_batch(self, tensordict: TensorDictBase, *, validate: bool = True, count: bool = True) -> GroupBatch:
        """:meth:`_read_groups` with what this loss reads (the recorded log-densities, behaviour moments)."""
        return self._read_groups(
            tensordict, read_sample_log_prob=self._reads_sample_log_prob,
            read_behaviour_moments=self.trust_region is not None, validate=validate, count=count,
        )

    def _complete_batch(self, batch: GroupBatch, tensordict: TensorDictBase, *, recorded: bool = False) -> GroupBatch:
        """The batch with what every forward compares against: the behaviour moments, the reference scores.

        ``recorded``: the batch goes into a record, which keeps the moments computed here even
        where the batch cannot (a locked batch, a flat layout).
        """
        if self.trust_region is not None:
            batch = self._with_behaviour_moments(batch, tensordict, recorded=recorded)
        if self._reads_reference_log_prob:
            reference_scores = path_scores(self._reference_log_prob(batch), batch.path_index, batch.path_weight)
            batch = batch._replace(reference_scores=reference_scores)
        return batch

    def _forward_batch(self, tensordict: TensorDictBase) -> tuple[GroupBatch, _BatchRecord | None]:
        """This forward's batch, and the record to keep once the forward succeeded (None: nothing to keep).

        ``"always"``: read and validated. Otherwise the batch's record when it has a current one
        (no check, no host read; a validating mode checks the actor's scores once, on the first
        forward after :meth:`cache_batch`), else the batch read (validated or not, per
        ``validate``) with a fresh memo, to be recorded. Nothing is recorded in inference mode:
        the record's tensors would be inference tensors, which a later forward with autograd
        could not use.
        """
        if self.validate == "always":
            return self._complete_batch(self._read_batch(tensordict), tensordict), None
        validating = self._validates_next_batch
        record = self._current_record(tensordict, validating)
        if record is not None:
            if validating and not record.scores_checked:
                return record.batch._replace(sync_free=False), record
            return record.batch, None
        recording = not torch.is_inference_mode_enabled()
        batch = self._read_batch(tensordict, validate=validating, count=validating)
        batch = batch._replace(sync_free=not validating, memo={} if recording else None)
        batch = self._complete_batch(batch, tensordict, recorded=recording)
        return batch, (self._new_record(tensordict, batch, validated=validating) if recording else None)

    def _record_signature(self) -> tuple:
        """The settings a batch is read with: a record made under others is discarded."""
        return (tuple(vars(self.tensor_keys).values()), self.score_reduction, self.reward_eps,
                self.trust_region is not None, self._reads_sample_log_prob, self._reads_reference_log_prob,
                self.reference_actor)

    #: The schedulable coefficients that the validation checks (:meth:`_coefficient_checks`): updating
    #: one in place discards the records of the modes that validate (``"once_per_batch"``).
    _validated_coefficients: tuple[str, ...] = ()

    def _coefficient_state(self) -> tuple:
        return _state([self._buffers[name] for name in self._validated_coefficients])

    def _new_record(self, tensordict: TensorDictBase, batch: GroupBatch, *, validated: bool) -> _BatchRecord:
        """The record of a batch just read (taken after the loss wrote its caches into the batch)."""
        return _BatchRecord(self._record_signature(), _batch_state(tensordict, self.tensor_keys.transitions),
                            self._coefficient_state(), batch._replace(sync_free=True), validated)

    def _current_record(self, tensordict: TensorDictBase, validating: bool) -> _BatchRecord | None:
        """``tensordict``'s record for this loss, if it has one that is still current (see ``validate``)."""
        records = getattr(tensordict, "__dict__", {}).get(_RECORDS_ATTRIBUTE)
        record = None if records is None else records.get(self)
        if record is None or (validating and not record.validated):  # e.g. made before validate changed
            return None
        if record.signature != self._record_signature() or not _same_state(
                record.entries, _batch_state(tensordict, self.tensor_keys.transitions)):
            return None
        # The coefficients matter to the modes that validate only: the others check none.
        if validating and not _same_state(record.coefficients, self._coefficient_state()):
            return None
        return record

    def _store_record(self, tensordict: TensorDictBase, record: _BatchRecord) -> None:
        try:
            records = tensordict.__dict__.setdefault(_RECORDS_ATTRIBUTE, _BatchRecords())
        except AttributeError:  # an object without a __dict__ keeps no record: it is read on every forward
            return
        records[self] = record

    def _after_forward(self, out: dict[str, torch.Tensor]) -> None:
        """Controller updates after each forward (subclasses extend): the Lagrange multiplier's dual step.

        Runs in training mode with grad enabled only; tensor ops, no host sync.
        """
        if self.trust_region_multiplier is None or not (self.training and torch.is_grad_enabled()):
            return
        with torch.no_grad():
            multiplier = self.trust_region_multiplier
            excess = (out["trust_region_kl"] / self.trust_region - 1.0).clamp(-1.0, 1.0)
            excess = torch.nan_to_num(excess, nan=0.0)  # a non-finite KL leaves the multiplier unchanged
            low, high = TRUST_REGION_MULTIPLIER_BOUNDS
            multiplier.copy_((multiplier * torch.exp2(excess).to(multiplier.dtype)).clamp(low, high))

    def after_batch(self) -> None:
        """Call once after the updates on each collected batch (a no-op here; subclasses' controllers).

        The per-batch controllers act here, not per forward: e.g. the adaptive KL coefficient of
        :class:`~torchrl_tmpo.objectives.FlowGRPOLoss` (``kl_target``), whose measured KL does not
        change across the epochs of one batch. :func:`~torchrl_tmpo.trainers.train_step` calls it
        after its epochs; a custom loop calls it after the last optimizer step on each collected
        batch (after all its minibatches).

        Examples:
            >>> from torchrl_tmpo import TrajectoryMatchingLoss
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> TrajectoryMatchingLoss(GaussianStepActor(event_dim=2)).after_batch()  # nothing to update
        """

    @property
    def reads_reference_log_prob(self) -> bool:
        """Whether this loss, as configured, reads the reference actor's log-densities (and caches them)."""
        return self._reads_reference_log_prob

    def cache_batch(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Stores in a fresh batch what later epochs and minibatches compare against: call it once per batch.

        The reference log-densities when the loss reads them (:meth:`cache_reference_log_prob`)
        and the collecting policy's moments with a ``trust_region``
        (:meth:`cache_behaviour_moments`). Call it right after collection, before any update and
        before splitting the batch into minibatches (each minibatch is a copy: what a forward
        caches there is lost with it). Nothing to cache: the batch is returned unchanged.

        With ``validate`` other than ``"always"``, it also records the batch for the fast path
        (see :class:`TrajectoryGroupLoss`): it validates the batch's entries (per ``validate``;
        the reference scores are checked finite too) and reads back the count of used
        transitions, one host read (two with reference scores) here instead of two in every
        forward. With ``"once_per_batch"`` the first forward on this batch object then checks the
        actor's scores (one host read) and the later ones read nothing back; with ``"never"``
        (or ``"first_batch"`` after the first batch) no forward reads anything back.

        Args:
            tensordict: a grouped trajectory-group batch.

        Returns:
            ``tensordict``, with the entries written in place.

        Raises:
            ValueError: with a ``validate`` other than ``"always"``, for a flat layout, and as
                a forward does for a batch that fails validation.

        Examples:
            >>> import copy
            >>> from torchrl_tmpo.collectors import IndependentGroupCollector
            >>> from torchrl_tmpo import TrajectoryMatchingLoss
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> actor = GaussianStepActor(event_dim=2)
            >>> loss = TrajectoryMatchingLoss.recommended(actor, copy.deepcopy(actor), trust_region=0.01)
            >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
            ...                                       contexts=torch.zeros(2, 2), sample_kwargs={"num_steps": 3})
            >>> batch = loss.cache_batch(next(iter(collector)))
            >>> sorted(key for key in batch["transitions"].keys() if key.startswith(("reference", "behaviour")))
            ['behaviour_loc', 'behaviour_scale', 'reference_log_prob']
            >>> fast = TrajectoryMatchingLoss.recommended(actor, copy.deepcopy(actor), trust_region=0.01,
            ...                                           validate="once_per_batch")
            >>> batch = fast.cache_batch(batch)  # validated and recorded: its epochs read nothing back
            >>> torch.equal(fast(batch)["loss_tm"], loss(batch)["loss_tm"])
            True
        """
        if self.validate == "always":
            if self._reads_reference_log_prob:
                self.cache_reference_log_prob(tensordict)
            if self.trust_region is not None:
                self.cache_behaviour_moments(tensordict)
            return tensordict
        if self._is_flat_layout(tensordict):
            raise ValueError(
                "cache_batch needs the grouped layout; a flat layout (with "
                f"{self.tensor_keys.group_id!r}) is regrouped into a new TensorDict on every call, which "
                "would not keep the cache. Regroup it once with torchrl_tmpo.data.group_by_id."
            )
        validating = self._validates_next_batch
        # The cached entries are recomputed (as cache_reference_log_prob and cache_behaviour_moments do), so
        # the recorded ones are not checked first.
        batch = self._read_groups(tensordict, read_sample_log_prob=self._reads_sample_log_prob,
                                  validate=validating, count=True)
        keys = self.tensor_keys
        if self._reads_reference_log_prob:
            batch.transitions.set(keys.reference_log_prob, self._compute_reference_log_prob(batch))
        if self.trust_region is not None:
            loc, scale = self._compute_behaviour_moments(batch)
            batch.transitions.set(keys.behaviour_loc, loc)
            batch.transitions.set(keys.behaviour_scale, scale)
        recording = not torch.is_inference_mode_enabled()
        batch = self._complete_batch(batch._replace(memo={} if recording else None), tensordict, recorded=recording)
        if validating and batch.reference_scores is not None:
            raise_first_failure([self._reference_score_check(batch.reference_scores)])
        if recording:  # the first forward on it checks the actor's scores (validate="once_per_batch")
            self._store_record(tensordict, self._new_record(tensordict, batch, validated=validating))
        return tensordict

    def _log_prob(self, batch: GroupBatch) -> torch.Tensor:
        """The actor's ``[*groups, U]`` log-densities, on the used transitions only."""
        return self._per_transition(self._transition_log_prob, batch, fill=self._unused_log_prob(batch))

    def _checked_loss_terms(self, log_prob: torch.Tensor, batch: GroupBatch) -> dict[str, torch.Tensor]:
        """Scores, checks the scores (one host sync; not on the fast path), then :meth:`loss_terms`."""
        scores = path_scores(log_prob, batch.path_index, batch.path_weight)
        if not batch.sync_free:
            self._check_scores(scores, batch.informative, batch.reference_scores)
        return self.loss_terms(log_prob, scores, batch)

    def _two_pass_terms(
        self, batch: GroupBatch, trust_kl: torch.Tensor | None = None, frozen: torch.Tensor | None = None
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """:meth:`loss_terms` without a graph through the actor, each ``loss_*`` value wired to a
        micro-batched backward; and the reference KL and trust-region terms, wired to the same backward.

        The per-transition coefficient of each ``loss_*`` value is its autograd gradient
        w.r.t. a detached leaf of the log-densities: ``d loss / d log_prob_u``. Its gradient
        w.r.t. the parameters is then ``sum_u coef_u grad log_prob_u``, which the backward
        recomputes ``micro_batch`` transitions at a time. The trust region's mask (``frozen``)
        acts on the leaf, so the masked transitions' coefficients are 0.
        """
        with torch.no_grad():
            log_prob = self._log_prob(batch)
        leaf = log_prob.detach().requires_grad_(True)
        with torch.enable_grad():
            scored = leaf if frozen is None else torch.where(frozen, leaf.detach(), leaf)
            terms = self._checked_loss_terms(scored, batch)
        loss_keys = [key for key in terms if key.startswith("loss_")]
        values, linear_terms = [], []
        for key in loss_keys:
            value = terms[key]
            coefficient = None
            if value.requires_grad:
                (coefficient,) = torch.autograd.grad(value, leaf, retain_graph=True, allow_unused=True)
            if coefficient is None:  # a value that does not depend on the log-densities
                coefficient = torch.zeros_like(leaf)
            values.append(value.detach())
            linear_terms.append(LinearTerm(self._transition_log_prob, self._on_used(coefficient, batch)))
        extra_keys = []
        if self.kl_to_ref_coeff is not None:
            with torch.no_grad():
                kl_to_ref, kl_term = self._reference_kl_linear_term(batch)
            values.append(self.kl_to_ref_coeff * kl_to_ref)
            linear_terms.append(kl_term)
            extra_keys.append("loss_kl_to_ref")
        if self.trust_region_multiplier is not None:
            with torch.no_grad():
                trust, trust_term = self._trust_region_linear_term(batch)
            values.append(trust["loss_trust_region"])
            linear_terms.append(trust_term)
            extra_keys.append("loss_trust_region")
        else:
            trust = self._trust_region_terms(batch, trust_kl)
        losses = self._two_pass_outputs(values, linear_terms, batch)
        terms = {key: losses[loss_keys.index(key)] if key in loss_keys else value for key, value in terms.items()}
        extra = dict(zip(extra_keys, losses[len(loss_keys):]))
        reference_kl = {}
        if self.kl_to_ref_coeff is not None:
            reference_kl = {"loss_kl_to_ref": extra["loss_kl_to_ref"], "kl_to_ref": kl_to_ref}
        if "loss_trust_region" in extra:
            trust["loss_trust_region"] = extra["loss_trust_region"]
        return terms, reference_kl, trust

    # ------------------------------------------------------------------ keys

    @property
    def in_keys(self) -> list:
        keys = self.tensor_keys
        in_keys = [keys.transitions, keys.episode_reward, keys.path_index, keys.path_weight]
        if self._reads_sample_log_prob:
            in_keys.append((keys.transitions, keys.sample_log_prob))
        return in_keys

    def _all_out_keys(self) -> list[str]:
        """Every key :meth:`forward` returns: :attr:`term_keys`, then the reference KL's and the trust region's."""
        keys = list(self.term_keys)
        keys += ["loss_kl_to_ref", "kl_to_ref"] if self.kl_to_ref_coeff is not None else []
        if self.trust_region is not None:
            keys += (["loss_trust_region", "trust_region_kl", "trust_region_multiplier"]
                     if self.trust_region_multiplier is not None
                     else ["trust_region_kl", "trust_region_masked_fraction"])
        return keys

    @property
    def out_keys(self) -> list[str]:
        """The keys :meth:`forward` returns: all of them, or those kept by ``select_out_keys``.

        Examples:
            >>> from torchrl_tmpo import TrajectoryMatchingLoss
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> loss = TrajectoryMatchingLoss(GaussianStepActor(event_dim=2))
            >>> loss.out_keys[:3]
            ['loss_tm', 'kl', 'frac_informative']
            >>> loss.select_out_keys("loss_tm", "kl").out_keys
            ['loss_tm', 'kl']
            >>> len(loss.reset_out_keys().out_keys)
            7
        """
        selected = self.__dict__.get("_selected_out_keys")
        return list(selected) if selected is not None else self._all_out_keys()

    @out_keys.setter
    def out_keys(self, values) -> None:
        # What TorchRL's select_out_keys / reset_out_keys assign; a forward hook then drops the others.
        values = list(values)
        self.__dict__["_selected_out_keys"] = None if values == self._all_out_keys() else values

    @property
    def _out_keys(self) -> list[str]:
        # TorchRL's ``out_keys_source``: every key, whatever the selection.
        return self._all_out_keys()

    def _read_groups(
        self,
        tensordict: TensorDictBase,
        *,
        read_sample_log_prob: bool = False,
        read_behaviour_moments: bool = False,
        validate: bool = True,
        count: bool = True,
    ) -> GroupBatch:
        """Reads and validates one batch; every value check, and the count of used
        transitions, cost one host sync in all.

        Args:
            tensordict: the trajectory-group TensorDict (or its flat layout).
            read_sample_log_prob: the loss uses the recorded log-density: require it,
                check it is finite and, when a reduction code is recorded, that it
                matches ``score_reduction``.
            read_behaviour_moments: the loss has a trust region: when the batch holds
                cached behaviour moments, check their shapes, and that they are finite
                (the std > 0) at the used transitions.
            validate: run the value checks (the structural ones, which read no value, always run).
            count: read the count of used transitions back (implied by ``validate``), so that
                only those are scored; without it, nothing is read back and the batch scores
                every transition, the unused ones masked (``mask_unused``).
        """
        keys = self.tensor_keys
        if self._is_flat_layout(tensordict):
            tensordict = group_by_id(tensordict, keys=keys)
        transitions, reward, path_index, path_weight, layout_checks = read_layout(tensordict, keys, value_checks=validate)
        reward_name = repr(keys.episode_reward)
        if reward.ndim == 0 or reward.shape[-1] < 2:
            raise ValueError(
                f"{reward_name} has shape {tuple(reward.shape)}: a group needs K >= 2 "
                "members along the last dimension."
            )
        sample_log_prob = self._recorded_log_prob(transitions) if read_sample_log_prob else None
        checks = []  # the value checks (none without validate)
        if validate:
            checks = [*layout_checks, non_finite_check(reward, reward_name, "rewards and scores must be finite")]
            if sample_log_prob is not None:
                checks.append(
                    non_finite_check(
                        sample_log_prob,
                        f"{keys.sample_log_prob!r} inside {keys.transitions!r} (the sampling-time log-density)",
                        "recorded log-densities must be finite",
                    )
                )
                checks.extend(self._reduction_checks(transitions))
            checks.extend(self._coefficient_checks())
        num_transitions = transitions.batch_size[-1]
        # Indices clamped: they are not validated before the sync either, and an out-of-range
        # scatter would fail (or assert on a GPU) before the check could name them.
        used = used_transitions(path_index.clamp(0, num_transitions - 1), path_weight, num_transitions)
        if read_behaviour_moments:
            checks.extend(self._behaviour_moment_checks(transitions, used, values=validate))
        used_index, mask_unused = None, False
        if validate or count:
            (num_used,) = _check_and_read(checks, [used.sum()])
            if num_used < used.numel():
                used_index = _indices_of(used.reshape(-1), num_used)
        else:  # nothing read back: every transition is scored, the unused ones masked
            num_used, mask_unused = used.sum(), True
        return GroupBatch(
            transitions, reward.detach(), path_index, path_weight, sample_log_prob,
            informative_groups(reward, self.reward_eps), used, used_index, num_used, mask_unused=mask_unused,
        )

    def _is_flat_layout(self, tensordict: TensorDictBase) -> bool:
        """One row per trajectory (rewards ``[N]`` or ``[N, 1]`` on a batch ``[N]``) with a group id."""
        keys = self.tensor_keys
        reward = tensordict.get(keys.episode_reward, None)
        return (
            keys.group_id in tensordict.keys(True)
            and reward is not None
            and tuple(reward.shape) in (tuple(tensordict.batch_size), (*tensordict.batch_size, 1))
        )

    def _recorded_log_prob(self, transitions: TensorDictBase) -> torch.Tensor:
        """The recorded log-density ``[*groups, U]``: at ``sample_log_prob``, else at TorchRL's names."""
        keys = self.tensor_keys
        key = keys.sample_log_prob
        sample_log_prob = transitions.get(key, None)
        if sample_log_prob is None:
            key, sample_log_prob = self._torchrl_recorded_log_prob(transitions)
        # Like the rewards, a trailing singleton ([*groups, U, 1]) is accepted.
        if sample_log_prob.ndim == transitions.batch_dims + 1 and sample_log_prob.shape[-1] == 1:
            sample_log_prob = sample_log_prob.squeeze(-1)
        if sample_log_prob.shape != transitions.batch_size:
            per_dimension = (
                " TorchRL records a plain Normal's log-density per action dimension: use IndependentNormal (or "
                "TanhNormal), or record the transitions through torchrl_tmpo.modules.DistributionActor, which "
                "sums them."
                if key != keys.sample_log_prob and sample_log_prob.shape[: transitions.batch_dims] == transitions.batch_size
                else ""
            )
            raise ValueError(
                f"{key!r} inside {keys.transitions!r} has shape {tuple(sample_log_prob.shape)}, "
                f"expected one log-density per transition, {tuple(transitions.batch_size)}.{per_dimension}"
            )
        return sample_log_prob.detach()

    def _torchrl_recorded_log_prob(self, transitions: TensorDictBase) -> tuple[NestedKey, torch.Tensor]:
        """The first of TorchRL's recorded log-densities (``TORCHRL_SAMPLE_LOG_PROB_KEYS``) present.

        Raises:
            MissingEntryError: when none is present (naming the keys looked for and those present).
            ValueError: when one is present but ``score_reduction`` is not ``"sum"`` (TorchRL
                records the joint log-density).
        """
        keys = self.tensor_keys
        for key in TORCHRL_SAMPLE_LOG_PROB_KEYS:
            value = transitions.get(key, None)
            if value is None:
                continue
            if self.score_reduction != "sum":
                raise ValueError(
                    f"{type(self).__name__} has score_reduction={self.score_reduction!r}, but the recorded "
                    f"log-density is TorchRL's {key!r} inside {keys.transitions!r} (no {keys.sample_log_prob!r}), "
                    "which is the joint log-density (reduction 'sum'): the ratios would compare different "
                    "quantities. Record with torchrl_tmpo.modules.DistributionActor(actor, reduction="
                    f"{self.score_reduction!r}), or use score_reduction='sum'."
                )
            return key, value
        present = ", ".join(sorted(map(str, transitions.keys(True, True))))
        raise MissingEntryError(
            f"{type(self).__name__} needs the sampling-time log-density at {keys.sample_log_prob!r} inside "
            f"{keys.transitions!r} (or TorchRL's {' / '.join(map(repr, TORCHRL_SAMPLE_LOG_PROB_KEYS))}), whose "
            f"entries are: {present}. Point to it with loss.set_keys(sample_log_prob=...)."
        )

    def _reduction_checks(self, transitions: TensorDictBase) -> list[DeferredCheck]:
        """The recorded reduction code (when present) must be the loss's ``score_reduction``."""
        keys = self.tensor_keys
        code = transitions.get(keys.sample_log_prob_reduction, None)
        if code is None:
            return []
        expected = LOG_PROB_REDUCTION_CODES[self.score_reduction]
        mismatch = code != expected

        def message() -> str:
            recorded_code = int(code.reshape(-1)[mismatch.reshape(-1).nonzero()[0, 0]])
            names = {value: name for name, value in LOG_PROB_REDUCTION_CODES.items()}
            recorded = (
                repr(names[recorded_code])
                if recorded_code in names
                else f"unknown code {recorded_code} (known: {LOG_PROB_REDUCTION_CODES})"
            )
            return (
                f"{keys.sample_log_prob_reduction!r} inside {keys.transitions!r} records that "
                f"{keys.sample_log_prob!r} was reduced over the event dims with {recorded}, but "
                f"{type(self).__name__} has score_reduction={self.score_reduction!r}: the ratios of recomputed "
                "to recorded log-densities would compare different quantities. Build the loss with the "
                "recorded reduction, or sample with the loss's."
            )

        return [(mismatch, message)]

    def _coefficient_checks(self) -> list[DeferredCheck]:
        """Checks of schedulable coefficients, run with the batch's (subclasses extend)."""
        return []

    def _check_scores(
        self,
        scores: torch.Tensor,
        informative: torch.Tensor,
        reference_scores: torch.Tensor | None = None,
    ) -> None:
        """Scores (and reference scores) must be finite; warns once on K identical trajectories.

        One host sync for all of it.
        """
        actor_name = type(self.actor_network).__name__
        transitions_key = self.tensor_keys.transitions
        checks = [
            non_finite_check(
                scores,
                f"the trajectory scores (from {actor_name}.log_prob on {transitions_key!r})",
                "rewards and scores must be finite",
            )
        ]
        if reference_scores is not None:
            checks.append(self._reference_score_check(reference_scores))
        flags = [] if self._warned_identical_trajectories else [
            indistinguishable_groups(scores, None, informative=informative).all()
        ]
        if any(raise_first_failure(checks, flags)):
            self._warned_identical_trajectories = True
            warnings.warn(_IDENTICAL_TRAJECTORIES.format(loss=type(self).__name__), UserWarning, stacklevel=3)

    def _reference_score_check(self, reference_scores: torch.Tensor) -> DeferredCheck:
        return non_finite_check(
            reference_scores,
            f"the reference scores (from {type(self.reference_actor).__name__}.log_prob on "
            f"{self.tensor_keys.transitions!r})",
            "rewards and scores must be finite",
        )

    def _transition_log_prob(self, transitions: TensorDictBase) -> torch.Tensor:
        log_prob = self.actor_network.log_prob(transitions, **self._log_prob_kwargs)
        if not isinstance(log_prob, torch.Tensor) or log_prob.shape != transitions.batch_size:
            shape = tuple(log_prob.shape) if isinstance(log_prob, torch.Tensor) else type(log_prob).__name__
            raise ValueError(
                f"{type(self.actor_network).__name__}.log_prob returned shape {shape} "
                f"for transitions of batch {tuple(transitions.batch_size)}; it must return one "
                f"log-density per transition.{_wrap_hint(self.actor_network)}"
            )
        return log_prob

    # ------------------------------------------------------------------ used transitions

    def _per_transition(
        self,
        fn: Callable[[TensorDictBase], torch.Tensor],
        batch: GroupBatch,
        fill: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``fn`` on the used transitions only, as ``[*groups, U]``: ``fill`` (default 0) elsewhere.

        ``micro_batch`` rows at a time when set (call it under ``no_grad`` then). The unused
        entries are read only with weight 0; ``fill`` keeps them finite where a 0 would not
        be (``FlowGRPOLoss`` fills its log-densities with the recorded ones: ratio 1).
        """
        if batch.used_index is None and self.micro_batch is None and not batch.mask_unused:
            return fn(batch.transitions)
        return self._scatter_used(self._used_values(fn, batch), batch, fill)

    def _used_values(self, fn: Callable[[TensorDictBase], torch.Tensor], batch: GroupBatch) -> torch.Tensor:
        """``fn`` on the used transitions, ``[num_used]`` (the rows of ``used_index``), chunked if set.

        With ``mask_unused``: on every transition, ``[*groups * U]``, 0 at the unused ones.
        """
        if batch.used_index is None and self.micro_batch is None:
            values = fn(batch.transitions).reshape(-1)
        else:
            values = chunked_apply(fn, batch.transitions, self.micro_batch, batch.used_index)
        if batch.mask_unused:
            values = torch.where(batch.used.reshape(-1), values, torch.zeros_like(values))
        return values

    def _scatter_used(self, values: torch.Tensor, batch: GroupBatch, fill: torch.Tensor | None) -> torch.Tensor:
        """Per-used-transition values ``[num_used]`` back to ``[*groups, U]`` (differentiable)."""
        shape = batch.transitions.batch_size
        if batch.used_index is None:
            values = values.reshape(shape)
            if batch.mask_unused and fill is not None:
                values = torch.where(batch.used, values, fill.detach().to(values.dtype))
            return values
        base = values.new_zeros(shape.numel()) if fill is None else fill.detach().reshape(-1).to(values.dtype)
        return base.scatter(0, batch.used_index, values).reshape(shape)

    @staticmethod
    def _per_used_transition(coefficient: torch.Tensor, like: torch.Tensor, batch: GroupBatch) -> torch.Tensor:
        """``coefficient`` on each row of ``like`` (:meth:`_used_values`' rows): 0 at the unused ones."""
        ones = torch.ones_like(like)
        if batch.mask_unused:
            ones = torch.where(batch.used.reshape(-1), ones, torch.zeros_like(ones))
        return coefficient * ones

    @staticmethod
    def _on_used(values: torch.Tensor, batch: GroupBatch) -> torch.Tensor:
        """``[*groups, U]`` values at the used transitions, ``[num_used]`` (the rows of ``used_index``)."""
        flat = values.reshape(-1)
        return flat if batch.used_index is None else flat[batch.used_index]

    # ------------------------------------------------------------------ reference log-densities

    @property
    def _reads_reference_log_prob(self) -> bool:
        """Whether this loss, as configured, reads the reference actor's log-densities."""
        return False

    def cache_reference_log_prob(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Scores the reference actor on a batch once and stores it there.

        For the losses that read reference log-densities (``TrajectoryMatchingLoss`` with
        ``target="anchored"``, ``FlowGRPOLoss`` with ``kl_in_reward_coeff``).

        Writes ``tensor_keys.reference_log_prob`` inside ``tensor_keys.transitions``
        (``[G, U]``; 0 at transitions no path reads with a non-zero weight), which every
        forward reads instead of calling the reference actor. ``forward`` does this by
        itself on a batch it sees twice; call this method before splitting a batch into
        minibatches (or extending a replay buffer with it), whose copies would otherwise be
        scored one by one. The cache does not follow the reference actor: if it changes,
        call this method again (it always rescores) or delete the entry.
        Only the grouped layout holds the cache (a flat layout is regrouped into a new
        TensorDict on every call: regroup it once with ``group_by_id``).

        Args:
            tensordict: a grouped trajectory-group batch.

        Returns:
            ``tensordict``, with the entry written in place.

        Examples:
            >>> import copy
            >>> from torchrl_tmpo.collectors import IndependentGroupCollector
            >>> from torchrl_tmpo import TrajectoryMatchingLoss
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> actor = GaussianStepActor(event_dim=2)
            >>> loss = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=copy.deepcopy(actor))
            >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
            ...                                       contexts=torch.zeros(2, 2), sample_kwargs={"num_steps": 3})
            >>> batch = next(iter(collector))
            >>> td = loss.cache_reference_log_prob(batch)
            >>> td["transitions", "reference_log_prob"].shape
            torch.Size([2, 12])
        """
        if not self._reads_reference_log_prob:
            raise ValueError(
                f"{type(self).__name__} as configured does not read reference log-densities; "
                "cache_reference_log_prob is for TrajectoryMatchingLoss(target='anchored') and "
                "FlowGRPOLoss(kl_in_reward_coeff=...)."
            )
        if self._is_flat_layout(tensordict):
            raise ValueError(
                "cache_reference_log_prob needs the grouped layout; a flat layout (with "
                f"{self.tensor_keys.group_id!r}) is regrouped into a new TensorDict on every call, which "
                "would not keep the cache. Regroup it once with torchrl_tmpo.data.group_by_id."
            )
        batch = self._read_groups(tensordict, read_sample_log_prob=True)
        batch.transitions.set(self.tensor_keys.reference_log_prob, self._compute_reference_log_prob(batch))
        return tensordict

    def _reference_log_prob(self, batch: GroupBatch) -> torch.Tensor:
        """The reference log-densities ``[*groups, U]``: cached in the batch, or computed and cached."""
        key, transitions = self.tensor_keys.reference_log_prob, batch.transitions
        cached = transitions.get(key, None)
        if cached is not None:
            # Like the recorded log-density, a trailing singleton ([*groups, U, 1]) is accepted.
            if cached.ndim == transitions.batch_dims + 1 and cached.shape[-1] == 1:
                cached = cached.squeeze(-1)
            if cached.shape != transitions.batch_size:
                raise ValueError(
                    f"{key!r} inside {self.tensor_keys.transitions!r} (the cached reference log-density) has shape "
                    f"{tuple(cached.shape)}, expected one per transition, {tuple(transitions.batch_size)}. "
                    "Delete it to have it recomputed."
                )
            return cached.detach()
        reference_log_prob = self._compute_reference_log_prob(batch)
        if not transitions.is_locked:  # a locked batch is scored on every call
            transitions.set(key, reference_log_prob)
        return reference_log_prob

    def _compute_reference_log_prob(self, batch: GroupBatch) -> torch.Tensor:
        with torch.no_grad():
            return self._per_transition(self._reference_transition_log_prob, batch)

    def _reference_transition_log_prob(self, transitions: TensorDictBase) -> torch.Tensor:
        return self.reference_actor.log_prob(transitions, **self._log_prob_kwargs)

    # ------------------------------------------------------------------ trust region

    def cache_behaviour_moments(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Records the current actor's transition moments in a batch: the trust region's behaviour policy.

        Call it right after collection, before any optimizer step on the batch and before
        splitting it into minibatches or extending a replay buffer with it (copies made
        before the cache would each cache the policy of their own first forward). Writes
        ``tensor_keys.behaviour_loc`` and ``tensor_keys.behaviour_scale`` inside
        ``tensor_keys.transitions`` (``[G, U, *event]``, computed under no grad on the used
        transitions: 0 and 1 at the others), which every forward then reads as the
        behaviour policy. ``forward`` does the same by itself on a batch without them, so a
        loop whose first forward on each batch precedes its updates
        (:func:`~torchrl_tmpo.trainers.train_step`) needs no call. It always recomputes
        (overwriting a cache). Only the grouped layout holds the cache.

        Args:
            tensordict: a grouped trajectory-group batch, collected by the actor.

        Returns:
            ``tensordict``, with the entries written in place.

        Raises:
            ValueError: if the loss has no ``trust_region``, or for a flat layout.

        Examples:
            >>> from torchrl_tmpo.collectors import IndependentGroupCollector
            >>> from torchrl_tmpo import FlowGRPOLoss
            >>> from torchrl_tmpo.toys import GaussianStepActor
            >>> actor = GaussianStepActor(event_dim=2)
            >>> loss = FlowGRPOLoss(actor, trust_region=0.05)
            >>> collector = IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=2, group_size=4,
            ...                                       contexts=torch.zeros(2, 2), sample_kwargs={"num_steps": 3})
            >>> batch = loss.cache_behaviour_moments(next(iter(collector)))
            >>> batch["transitions", "behaviour_loc"].shape, batch["transitions", "behaviour_scale"].shape
            (torch.Size([2, 12, 2]), torch.Size([2, 12, 2]))
            >>> loss(batch)["trust_region_kl"].item()  # the policy that collected the batch: KL 0
            0.0
        """
        if self.trust_region is None:
            raise ValueError(
                f"{type(self).__name__} has no trust_region; cache_behaviour_moments records the behaviour "
                "policy that the trust region compares with (build the loss with trust_region=...)."
            )
        if self._is_flat_layout(tensordict):
            raise ValueError(
                "cache_behaviour_moments needs the grouped layout; a flat layout (with "
                f"{self.tensor_keys.group_id!r}) is regrouped into a new TensorDict on every call, which "
                "would not keep the cache. Regroup it once with torchrl_tmpo.data.group_by_id."
            )
        batch = self._read_groups(tensordict)
        loc, scale = self._compute_behaviour_moments(batch)
        batch.transitions.set(self.tensor_keys.behaviour_loc, loc)
        batch.transitions.set(self.tensor_keys.behaviour_scale, scale)
        return tensordict

    def _behaviour_moment_checks(
        self, transitions: TensorDictBase, used: torch.Tensor, *, values: bool = True
    ) -> list[DeferredCheck]:
        """Cached behaviour moments: both or neither, the std broadcastable to the mean (raised now);
        finite, the std > 0, at the used transitions (deferred to the batch's host sync; only with
        ``values``)."""
        keys = self.tensor_keys
        loc_key, scale_key, transitions_key = keys.behaviour_loc, keys.behaviour_scale, keys.transitions
        loc, scale = transitions.get(loc_key, None), transitions.get(scale_key, None)
        if loc is None and scale is None:
            return []
        if loc is None or scale is None:
            present, missing = (loc_key, scale_key) if scale is None else (scale_key, loc_key)
            raise ValueError(
                f"{present!r} inside {transitions_key!r} is present but {missing!r} is not: the cached behaviour "
                "moments (mean and std of the policy that collected the batch) come as both or neither. Write both "
                "(loss.cache_behaviour_moments) or delete both to have them recomputed."
            )
        try:
            broadcast = torch.broadcast_shapes(loc.shape, scale.shape)
        except RuntimeError:
            broadcast = None
        if scale.ndim != loc.ndim or broadcast != loc.shape:
            raise ValueError(
                f"{scale_key!r} inside {transitions_key!r} (the cached behaviour std) has shape {tuple(scale.shape)}, "
                f"which does not broadcast to the shape {tuple(loc.shape)} of {loc_key!r}: it must be "
                "[*groups, U, *event] or have singleton event dims. Delete both entries to have them recomputed."
            )
        if not values:
            return []
        batch_dims = transitions.batch_dims

        def on_used(bad: torch.Tensor) -> torch.Tensor:
            return bad & used.reshape(*used.shape, *([1] * (bad.ndim - batch_dims)))

        bad_loc = on_used(~torch.isfinite(loc))
        bad_scale = on_used(~(torch.isfinite(scale) & (scale > 0)))

        def message(key: NestedKey, bad: torch.Tensor, requirement: str) -> Callable[[], str]:
            return lambda: (
                f"{key!r} inside {transitions_key!r} has {int(bad.sum())} value(s) at used transitions that are not "
                f"{requirement} (first at index {tuple(bad.nonzero()[0].tolist())}); the behaviour moments must be "
                f"finite, the std > 0. Delete both entries to have them recomputed from the actor."
            )

        return [(bad_loc, message(loc_key, bad_loc, "finite")),
                (bad_scale, message(scale_key, bad_scale, "finite and > 0"))]

    def _with_behaviour_moments(
        self, batch: GroupBatch, tensordict: TensorDictBase, *, recorded: bool = False
    ) -> GroupBatch:
        """The batch with behaviour moments: cached ones, or the current actor's, then cached in the batch.

        A locked batch (or a flat layout, regrouped on every call) cannot keep them: its
        transitions are then a shallow copy holding them, and a warning says so once, unless
        the batch goes into a record (``recorded``), which keeps them for the later forwards.
        """
        keys, transitions = self.tensor_keys, batch.transitions
        if transitions.get(keys.behaviour_loc, None) is not None:
            return batch
        loc, scale = self._compute_behaviour_moments(batch)
        uncached = "a locked batch" if transitions.is_locked else (
            "a flat layout, regrouped on every call" if self._is_flat_layout(tensordict) else None)
        if uncached is not None:
            if not self._warned_uncached_behaviour and not recorded:
                self._warned_uncached_behaviour = True
                warnings.warn(_UNCACHED_BEHAVIOUR.format(loss=type(self).__name__, why=uncached), UserWarning,
                              stacklevel=3)
            if transitions.is_locked:
                transitions = transitions.copy()
        transitions.set(keys.behaviour_loc, loc)
        transitions.set(keys.behaviour_scale, scale)
        return batch._replace(transitions=transitions)

    def _compute_behaviour_moments(self, batch: GroupBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's moments ``[*groups, U, *event]`` (std expanded) on the used transitions: 0 / 1 elsewhere."""
        with torch.no_grad():
            moments = chunked_apply(self._stacked_moments, batch.transitions, self.micro_batch, batch.used_index)
        shape = batch.transitions.batch_size
        if batch.used_index is not None:
            base = moments.new_zeros(shape.numel(), *moments.shape[1:])
            base[..., 1] = 1.0  # mean 0, std 1 at the unused transitions
            moments = base.index_copy(0, batch.used_index, moments)
        loc, scale = moments.reshape(*shape, *moments.shape[1:]).unbind(-1)
        return loc.contiguous(), scale.contiguous()

    def _stacked_moments(self, transitions: TensorDictBase) -> torch.Tensor:
        """``[*batch, *event, 2]``: mean and (expanded) std of the actor's transition moments."""
        mean, std = self._actor_moments(transitions)
        dtype = torch.promote_types(mean.dtype, std.dtype)
        return torch.stack(torch.broadcast_tensors(mean.to(dtype), std.to(dtype)), -1)

    def _actor_moments(self, transitions: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``actor.transition_moments``, checked: two tensors, the mean ``[*batch, *event]``."""
        moments = self.actor_network.transition_moments(transitions)
        name = type(self.actor_network).__name__
        if (not isinstance(moments, (tuple, list)) or len(moments) != 2
                or not all(isinstance(value, torch.Tensor) for value in moments)):
            raise TypeError(f"{name}.transition_moments must return (mean, std) tensors, got {type(moments).__name__}.")
        mean, std = moments
        if mean.shape[: transitions.batch_dims] != transitions.batch_size:
            raise ValueError(
                f"{name}.transition_moments returned a mean of shape {tuple(mean.shape)} for transitions of batch "
                f"{tuple(transitions.batch_size)}; it must be [*batch, *event]."
            )
        return mean, std

    def _transition_trust_region_kl(self, transitions: TensorDictBase) -> torch.Tensor:
        """KL(pi_behaviour || pi_theta) of each transition, ``[*batch]``, in float32 or wider."""
        keys = self.tensor_keys
        mean, std = self._actor_moments(transitions)
        loc, scale = transitions.get(keys.behaviour_loc), transitions.get(keys.behaviour_scale)
        batch_dims = transitions.batch_dims
        if loc.shape != mean.shape:
            raise ValueError(
                f"{keys.behaviour_loc!r} inside {keys.transitions!r} (the cached behaviour mean) has event shape "
                f"{tuple(loc.shape[batch_dims:])}, but {type(self.actor_network).__name__}.transition_moments "
                f"returns means of event shape {tuple(mean.shape[batch_dims:])}. Delete both behaviour entries to "
                "have them recomputed."
            )
        dtype = _statistics_dtype(mean, std, loc, scale)
        kl = gaussian_kl(loc.to(dtype), scale.to(dtype), mean.to(dtype), std.to(dtype))
        kl = kl.expand(torch.broadcast_shapes(kl.shape, mean.shape))
        event_dims = tuple(range(batch_dims, kl.ndim))
        if not event_dims:
            return kl
        return kl.sum(event_dims) if self.score_reduction == "sum" else kl.mean(event_dims)

    def _trust_region_mask(self, batch: GroupBatch) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Mask mode: the no-grad ``KL_u`` ``[num_used]`` and the ``[*groups, U]`` mask ``KL_u > delta``
        (False at unused transitions). ``(None, None)`` otherwise."""
        if self.trust_region is None or self.trust_region_multiplier is not None:
            return None, None
        with torch.no_grad():
            kl = self._used_values(self._transition_trust_region_kl, batch)
        above = kl > self.trust_region
        shape = batch.transitions.batch_size
        if batch.used_index is None:
            return kl, above.reshape(shape)
        frozen = torch.zeros(shape.numel(), dtype=torch.bool, device=above.device)
        return kl, frozen.scatter(0, batch.used_index, above).reshape(shape)

    def _trust_region_terms(self, batch: GroupBatch, trust_kl: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """One-pass trust-region outputs: the mask's diagnostics, or ``loss_trust_region`` and its own."""
        if self.trust_region is None:
            return {}
        if self.trust_region_multiplier is None:
            return {
                "trust_region_kl": trust_kl.sum() / batch.num_used,
                "trust_region_masked_fraction": (trust_kl > self.trust_region).to(trust_kl.dtype).sum()
                / batch.num_used,
            }
        mean_kl = self._used_values(self._transition_trust_region_kl, batch).sum() / batch.num_used
        multiplier = self.trust_region_multiplier.detach().clone()
        return {"loss_trust_region": multiplier * mean_kl, "trust_region_kl": mean_kl.detach(),
                "trust_region_multiplier": multiplier}

    def _trust_region_linear_term(self, batch: GroupBatch) -> tuple[dict[str, torch.Tensor], LinearTerm]:
        """Two-pass Lagrange term (call under ``no_grad``): its outputs and :class:`LinearTerm`.

        ``loss_trust_region = m * mean_u KL_u``, so each used transition's coefficient is ``m / num_used``.
        """
        kl = self._used_values(self._transition_trust_region_kl, batch)
        mean_kl = kl.sum() / batch.num_used
        multiplier = self.trust_region_multiplier.detach().clone()
        coefficient = self._per_used_transition((multiplier / batch.num_used).to(kl.dtype), kl, batch)
        outputs = {"loss_trust_region": multiplier * mean_kl, "trust_region_kl": mean_kl,
                   "trust_region_multiplier": multiplier}
        return outputs, LinearTerm(self._transition_trust_region_kl, coefficient)

    # ------------------------------------------------------------------ reference KL

    def _transition_reference_kl(self, transitions: TensorDictBase) -> torch.Tensor:
        """KL(pi_theta || pi_ref) of each transition, ``[*batch]``: the actor's ``kl_to`` when it
        has one, else the closed form on both actors' Gaussian moments."""
        kl_to = getattr(self.actor_network, "kl_to", None)
        if callable(kl_to):
            kl = kl_to(self.reference_actor, transitions, reduction=self.score_reduction)
            if kl.shape != transitions.batch_size:
                raise ValueError(
                    f"{type(self.actor_network).__name__}.kl_to returned shape {tuple(kl.shape)} for transitions "
                    f"of batch {tuple(transitions.batch_size)}; it must return one KL per transition."
                )
            return kl
        mean, std = self.actor_network.transition_moments(transitions)
        with torch.no_grad():
            ref_mean, ref_std = self.reference_actor.transition_moments(transitions)
        kl = gaussian_kl(mean, std, ref_mean, ref_std)
        kl = kl.expand(torch.broadcast_shapes(kl.shape, mean.shape))
        event_dims = tuple(range(transitions.batch_dims, kl.ndim))
        if not event_dims:
            return kl
        return kl.sum(event_dims) if self.score_reduction == "sum" else kl.mean(event_dims)

    def _reference_kl_terms(self, batch: GroupBatch) -> dict[str, torch.Tensor]:
        """``loss_kl_to_ref`` and the detached ``kl_to_ref`` diagnostic (empty without a KL term).

        The mean over the used transitions, computed on those only.
        """
        if self.kl_to_ref_coeff is None:
            return {}
        kl_to_ref = self._used_values(self._transition_reference_kl, batch).sum() / batch.num_used
        return {"loss_kl_to_ref": self.kl_to_ref_coeff * kl_to_ref, "kl_to_ref": kl_to_ref.detach()}

    def _reference_kl_linear_term(self, batch: GroupBatch) -> tuple[torch.Tensor, LinearTerm]:
        """Two-pass reference KL (call under ``no_grad``): its value and :class:`LinearTerm`.

        ``loss_kl_to_ref = coeff * mean_u KL_u`` over the used transitions, so each one's
        coefficient is ``coeff / num_used``.
        """
        kl = self._used_values(self._transition_reference_kl, batch)
        kl_to_ref = kl.sum() / batch.num_used
        coefficient = self._per_used_transition(self.kl_to_ref_coeff / batch.num_used, kl, batch)
        return kl_to_ref, LinearTerm(self._transition_reference_kl, coefficient)

    # ------------------------------------------------------------------ two-pass

    def _two_pass_outputs(
        self, values: Sequence[torch.Tensor], terms: Sequence[LinearTerm], batch: GroupBatch
    ) -> tuple[torch.Tensor, ...]:
        """The no-grad ``values``, differentiable through a micro-batched recomputation of ``terms``."""
        params = [p for p in self.actor_network.parameters() if p.requires_grad]
        # The fast path's backward recomputes every row: finding the rows with a non-zero
        # coefficient would read them back to the host.
        return linear_two_pass_loss(values, terms, batch.transitions, params, self.micro_batch, batch.used_index,
                                    skip_inactive=not batch.sync_free)
