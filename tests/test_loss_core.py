"""The loss core (issue 11, section 4; issue 20): compute once, validate once, scale with K,
write a loss once (its forward math; ``micro_batch`` is derived with autograd).

Each test compares against an independent computation: the old expanded gather kept here
as the reference, the functional layer on *every* transition, one-pass autograd graphs in
float64, or call counts of instrumented actors.
"""

import copy
import inspect

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from tensordict import TensorDict
from torch import nn
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.objectives import TrajectoryGroupLoss
from torchrl_tmpo.objectives import functional as F
from torchrl_tmpo.objectives import trajectory_matching
from torchrl_tmpo.objectives.two_pass import LinearTerm, chunked_apply, linear_terms_gradient, linear_two_pass_loss
from torchrl_tmpo.toys import GaussianStepActor
from conftest import gaussian_groups as _groups  # noqa: E402
from conftest import make_gaussian_actor as _actor  # noqa: E402
from conftest import parameter_grads as _grads  # noqa: E402
from conftest import perturbed_copy as _perturbed_copy  # noqa: E402

settings.register_profile("tmpo", deadline=None, max_examples=60, derandomize=True)
settings.load_profile("tmpo")

REWARD = ("trajectories", "episode_reward")
WEIGHT = ("trajectories", "path_weight")
INDEX = ("trajectories", "path_index")


@pytest.fixture
def float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def _total(out):
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def _finish_early(td, steps_kept):
    """Zeroes the weight of every step after ``steps_kept`` of half the trajectories (finished
    slots): those transitions are read by no path with a non-zero weight."""
    td = td.clone()
    td[WEIGHT][:, ::2, steps_kept:] = 0.0
    return td


class CountingActor(nn.Module):
    """Wraps an actor; records how many transitions each ``log_prob`` call scores."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor
        self.rows = []

    def log_prob(self, transitions, *, reduction="sum"):
        self.rows.append(transitions.batch_size.numel())
        return self.actor.log_prob(transitions, reduction=reduction)

    def transition_moments(self, transitions):
        return self.actor.transition_moments(transitions)


# ----------------------------------------------------------------------------- flat gather


def _expanded_gather(values, index):
    """The previous ``gather_path``: values expanded to [*groups, K, U], then gathered."""
    expanded = values.unsqueeze(-2).expand(*values.shape[:-1], index.shape[-2], values.shape[-1])
    return expanded.gather(-1, index)


@st.composite
def _paths(draw):
    group_shape = tuple(draw(st.lists(st.integers(1, 3), min_size=0, max_size=2)))
    k, length, u = draw(st.integers(1, 6)), draw(st.integers(1, 5)), draw(st.integers(1, 9))
    seed = draw(st.integers(0, 2**31 - 1))
    generator = torch.Generator().manual_seed(seed)
    values = torch.randn(*group_shape, u, generator=generator, dtype=torch.float64)
    index = torch.randint(0, u, (*group_shape, k, length), generator=generator)
    weight = torch.rand(*group_shape, k, length, generator=generator, dtype=torch.float64)
    return values, index, weight


@given(_paths())
def test_flat_gather_equals_the_expanded_gather_with_equal_gradients(paths):
    values, index, weight = paths
    got_values = values.clone().requires_grad_(True)
    want_values = values.clone().requires_grad_(True)
    got = F.gather_path(got_values, index)
    want = _expanded_gather(want_values, index)
    assert torch.equal(got, want)
    upstream = torch.randn(got.shape, generator=torch.Generator().manual_seed(1), dtype=got.dtype)
    (got * upstream).sum().backward()
    (want * upstream).sum().backward()
    torch.testing.assert_close(got_values.grad, want_values.grad, atol=1e-12, rtol=0)
    # path_scores, built on it, against the same reference.
    scores_values = values.clone().requires_grad_(True)
    scores = F.path_scores(scores_values, index, weight)
    torch.testing.assert_close(scores, (_expanded_gather(values, index) * weight).sum(-1), atol=1e-12, rtol=0)
    scores.sum().backward()
    # d sum(s) / d log_prob(u) = sum of the weights of the path elements that read u.
    one_hot = torch.nn.functional.one_hot(index, values.shape[-1]).to(weight.dtype)
    expected_grad = (one_hot * weight.unsqueeze(-1)).sum((-3, -2))
    torch.testing.assert_close(scores_values.grad, expected_grad, atol=1e-12, rtol=0)


class _LargestResult(TorchDispatchMode):
    """Records the size of the largest tensor any aten op (backward included) produces."""

    def __init__(self):
        super().__init__()
        self.largest = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        result = func(*args, **(kwargs or {}))
        for tensor in (result if isinstance(result, (tuple, list)) else (result,)):
            if isinstance(tensor, torch.Tensor):
                self.largest = max(self.largest, tensor.numel())
        return result


@pytest.mark.parametrize("gather, grows", [(F.gather_path, False), (_expanded_gather, True)],
                         ids=["flat", "expanded-reference"])
def test_flat_gather_backward_does_not_build_a_k_squared_gradient(gather, grows):
    # Independent trajectories: U = K L. The expanded gather's backward builds a [G, K, U]
    # gradient (K^2 L per group); the flat one never exceeds [G, U].
    values = torch.randn(2, 64 * 10, requires_grad=True)
    index = torch.arange(64 * 10).reshape(1, 64, 10).expand(2, 64, 10)
    out = gather(values, index)
    with _LargestResult() as record:
        torch.autograd.grad(out.sum(), values)
    assert (record.largest > values.numel()) == grows
    assert record.largest == (2 * 64 * 640 if grows else values.numel())


# ----------------------------------------------------------------------------- compute once, validate once


class _CountSyncs(TorchFunctionMode):
    """Counts the calls that read a tensor back to the host (a sync on an accelerator)."""

    SYNCING = {"item", "tolist", "__bool__", "nonzero", "__int__", "__float__", "__index__", "cpu", "numpy",
               "unique", "masked_select", "repeat_interleave"}

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        boolean_index = name == "__getitem__" and any(
            isinstance(a, torch.Tensor) and a.dtype == torch.bool
            for a in (args[1] if isinstance(args[1], tuple) else (args[1],))
        )
        if name in self.SYNCING or boolean_index:
            self.calls.append(name)
        return func(*args, **(kwargs or {}))


def _all_losses(actor):
    reference = _perturbed_copy(actor)
    return {
        "tm": TrajectoryMatchingLoss(actor),
        "tm-kl": TrajectoryMatchingLoss(actor, reference_actor=reference, kl_to_ref_coeff=0.5),
        "tm-micro": TrajectoryMatchingLoss(actor, micro_batch=5),
        "anchored": TrajectoryMatchingLoss(actor, target="anchored", reference_actor=copy.deepcopy(reference)),
        "anchored-micro": TrajectoryMatchingLoss(
            actor, target="anchored", reference_actor=copy.deepcopy(reference), micro_batch=5
        ),
        "grpo": FlowGRPOLoss(actor),
        "grpo-kl": FlowGRPOLoss(actor, reference_actor=copy.deepcopy(reference), kl_to_ref_coeff=0.5),
        "grpo-micro": FlowGRPOLoss(actor, micro_batch=5),
    }


@pytest.mark.parametrize("name", list(_all_losses(_actor())))
@pytest.mark.parametrize("padded", [False, True], ids=["all-used", "finished-slots"])
def test_a_forward_reads_back_to_the_host_twice(name, padded):
    # Once for every batch check (with the count of used transitions), once for the scores:
    # skipping unused transitions costs no extra sync (nonzero_static with the known count).
    actor = _actor()
    loss = _all_losses(actor)[name]
    td = _groups(actor)
    if padded:
        td = _finish_early(td, 1)
    with _CountSyncs() as counter:
        loss(td)
    assert len(counter.calls) == 2, counter.calls


@pytest.mark.parametrize("micro_batch", [None, 4], ids=["one-pass", "micro"])
@pytest.mark.parametrize("target", ["paper", "anchored"])
def test_the_log_target_is_computed_once_per_forward(monkeypatch, micro_batch, target):
    actor = _actor()
    calls = []
    log_target = trajectory_matching.boltzmann_log_target

    def counting_log_target(*args, **kwargs):
        calls.append(1)
        return log_target(*args, **kwargs)

    monkeypatch.setattr(trajectory_matching, "boltzmann_log_target", counting_log_target)
    kwargs = {"target": target, "reference_actor": _perturbed_copy(actor)} if target == "anchored" else {}
    loss = TrajectoryMatchingLoss(actor, micro_batch=micro_batch, **kwargs)
    loss(_groups(actor))["loss_tm"].backward()
    assert len(calls) == 1


@pytest.mark.parametrize("name", list(_all_losses(_actor())))
def test_the_informative_mask_is_computed_once_per_forward(monkeypatch, name):
    # Read once at the boundary (GroupBatch.informative); the target, the advantage, the
    # identical-trajectories check and the diagnostics all reuse it.
    from torchrl_tmpo.objectives import common

    calls = []
    informative_groups = F.informative_groups

    def counting(*args, **kwargs):
        calls.append(1)
        return informative_groups(*args, **kwargs)

    monkeypatch.setattr(F, "informative_groups", counting)
    monkeypatch.setattr(common, "informative_groups", counting)
    actor = _actor()
    loss = _all_losses(actor)[name]
    _total(loss(_groups(actor))).backward()
    assert len(calls) == 1


def test_the_losses_log_target_is_the_prior_alone_on_uninformative_groups():
    # The losses compute the target once (informative mask given): informative groups get
    # softmax(beta R~ + prior), uninformative ones softmax(prior), and the KL from that
    # log-target equals torch.distributions' on the same q and p.
    generator = torch.Generator().manual_seed(0)
    scores, rewards = torch.randn(5, 4, generator=generator), torch.randn(5, 4, generator=generator)
    rewards[1] = 0.3
    prior = torch.randn(5, 4, generator=generator)
    informative = F.informative_groups(rewards)
    log_target = F.boltzmann_log_target(rewards, 1.7, 1e-8, prior, informative=informative)
    standardized = (rewards - rewards.mean(-1, keepdim=True)) / (rewards.std(-1, correction=0, keepdim=True) + 1e-8)
    logits = torch.where(informative.unsqueeze(-1), 1.7 * standardized, torch.zeros_like(rewards)) + prior
    torch.testing.assert_close(log_target, torch.log_softmax(logits, -1))
    expected = torch.distributions.kl_divergence(torch.distributions.Categorical(logits=logits),
                                                 torch.distributions.Categorical(logits=scores))
    torch.testing.assert_close(F.matching_kl(scores, log_target), expected)
    # Without the mask (the validated functional), the uninformative group's target keeps its rewards;
    # it never enters the loss either way.
    torch.testing.assert_close(F.trajectory_matching_loss(scores, rewards, 1.7, target_log_prior=prior),
                               F.masked_mean(expected, informative))


# ----------------------------------------------------------------------------- skipping unused transitions


def _loss_on_every_transition(loss, actor, td, reference=None, kl_coeff=None):
    """The loss recomputed with the functional layer on *every* transition (no skipping)."""
    transitions, reward = td["transitions"], td[REWARD]
    index, weight = td[INDEX], td[WEIGHT]
    log_prob = actor.log_prob(transitions)
    used = F.used_transitions(index, weight, transitions.batch_size[-1])
    if isinstance(loss, FlowGRPOLoss):
        advantage = F.group_advantage(reward, loss.advantage_eps, loss.reward_eps)
        value = F.group_relative_policy_loss(log_prob, transitions["log_prob"], advantage, index, weight,
                                             loss.clip_epsilon)
    else:
        scores = F.path_scores(log_prob, index, weight)
        prior = None
        if loss.target == "anchored":
            old = F.path_scores(transitions["log_prob"], index, weight)
            prior = F.path_scores(loss.reference_actor.log_prob(transitions), index, weight) - old
            scores = scores - old
        value = F.trajectory_matching_loss(scores, reward, loss.beta, loss.reward_eps, prior)
    if kl_coeff is not None:
        mean, std = actor.transition_moments(transitions)
        ref_mean, ref_std = reference.transition_moments(transitions)
        kl = F.gaussian_kl(mean, std, ref_mean, ref_std).sum(-1)
        value = value + kl_coeff * F.masked_mean(kl, used)
    return value


_SKIP_CASES = ["tm", "tm-kl", "anchored", "grpo", "grpo-kl", "tm-micro", "grpo-micro", "anchored-micro"]


@pytest.mark.parametrize("name", _SKIP_CASES)
def test_unused_transitions_are_not_scored_and_the_gradient_is_unchanged(name, float64):
    torch.manual_seed(0)
    base = GaussianStepActor(event_dim=3, hidden=16)
    actor = CountingActor(base)
    td = _finish_early(_groups(base, num_groups=3, group_size=5, steps=4), steps_kept=2)
    td["transitions", "log_prob"] += 0.2 * torch.randn(td["transitions", "log_prob"].shape,
                                                       generator=torch.Generator().manual_seed(2))
    num_used = int(F.used_transitions(td[INDEX], td[WEIGHT], td["transitions"].batch_size[-1]).sum())
    assert num_used < td["transitions"].batch_size.numel()
    reference = _perturbed_copy(base)
    kwargs = {"micro_batch": 4} if name.endswith("micro") else {}
    kl_coeff = 0.5 if name.endswith("kl") else None
    if kl_coeff is not None:
        kwargs.update(reference_actor=reference, kl_to_ref_coeff=kl_coeff)
    if name.startswith("anchored"):
        kwargs.update(target="anchored", reference_actor=reference)
    loss = (FlowGRPOLoss if name.startswith("grpo") else TrajectoryMatchingLoss)(actor, **kwargs)
    # Unused transitions may hold anything: they are never scored.
    unused_rows = ~F.used_transitions(td[INDEX], td[WEIGHT], td["transitions"].batch_size[-1])
    expected = _loss_on_every_transition(loss, base, td, reference, kl_coeff)
    expected.backward()
    expected_grads = _grads(base)
    base.zero_grad()
    actor.rows.clear()
    garbage = td.clone()
    garbage["transitions", "x_next"][unused_rows] = float("nan")
    out = loss(garbage)
    assert sum(actor.rows) == num_used  # the forward scored the used transitions only
    _total(out).backward()
    torch.testing.assert_close(_total(out).detach(), expected.detach(), atol=1e-12, rtol=1e-10)
    for got, want in zip(_grads(base), expected_grads):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)
    assert all(torch.isfinite(value).all() for value in out.values())


def test_reference_kl_runs_on_the_used_transitions_only():
    torch.manual_seed(0)
    base = GaussianStepActor(event_dim=3, hidden=16)
    td = _finish_early(_groups(base), steps_kept=1)
    moments_rows = []

    class CountingMoments(CountingActor):
        def transition_moments(self, transitions):
            moments_rows.append(transitions.batch_size.numel())
            return super().transition_moments(transitions)

    reference = CountingMoments(_perturbed_copy(base))
    loss = TrajectoryMatchingLoss(base, reference_actor=reference, kl_to_ref_coeff=0.1)
    out = loss(td)
    used = F.used_transitions(td[INDEX], td[WEIGHT], td["transitions"].batch_size[-1])
    assert moments_rows == [int(used.sum())]
    mean, std = base.transition_moments(td["transitions"])
    ref_mean, ref_std = reference.transition_moments(td["transitions"])
    torch.testing.assert_close(out["kl_to_ref"], F.masked_mean(F.gaussian_kl(mean, std, ref_mean, ref_std).sum(-1), used))


# ----------------------------------------------------------------------------- anchored reference cache


def _anchored_pair(micro_batch=None):
    actor = _actor()
    reference = CountingActor(_perturbed_copy(actor, scale=0.05))
    loss = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=reference, micro_batch=micro_batch)
    return actor, reference, loss


@pytest.mark.parametrize("micro_batch", [None, 7], ids=["one-pass", "micro"])
def test_anchored_reference_is_scored_once_per_batch(micro_batch):
    actor, reference, loss = _anchored_pair(micro_batch)
    td = _finish_early(_groups(actor), steps_kept=2)
    uncached = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=copy.deepcopy(reference.actor),
                                      micro_batch=micro_batch)
    expected = uncached(td.clone())
    first = loss(td)
    calls_after_first = len(reference.rows)
    second = loss(td)
    assert calls_after_first >= 1 and len(reference.rows) == calls_after_first  # no call in the second forward
    used = F.used_transitions(td[INDEX], td[WEIGHT], td["transitions"].batch_size[-1])
    assert sum(reference.rows) == int(used.sum())  # scored on the used transitions only
    cached = td["transitions", "reference_log_prob"]
    torch.testing.assert_close(cached[used], reference.actor.log_prob(td["transitions"])[used])
    assert (cached[~used] == 0).all()
    for out in (first, second):
        for key in expected.keys():
            torch.testing.assert_close(out[key], expected[key], atol=0, rtol=0)


def test_anchored_cache_gives_the_uncached_gradient(float64):
    actor, reference, loss = _anchored_pair()
    td = _groups(actor)
    td["transitions", "log_prob"] += 0.1
    fresh = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=copy.deepcopy(reference.actor))
    fresh(td.clone())["loss_tm"].backward()
    expected = _grads(actor)
    loss(td)  # writes the cache
    actor.zero_grad()
    loss(td)["loss_tm"].backward()  # reads it
    assert len(reference.rows) == 1
    for got, want in zip(_grads(actor), expected):
        torch.testing.assert_close(got, want, atol=0, rtol=0)


def test_cache_reference_log_prob_before_minibatches():
    actor, reference, loss = _anchored_pair()
    td = _groups(actor, num_groups=6)
    assert loss.cache_reference_log_prob(td) is td
    assert reference.rows == [td["transitions"].batch_size.numel()]
    for epoch in range(2):
        for minibatch in td.split(2):
            loss(minibatch)["loss_tm"].backward()
    assert len(reference.rows) == 1  # minibatch copies read the batch's cache


def test_reference_log_prob_key_is_renamed_by_set_keys():
    actor, reference, loss = _anchored_pair()
    td = _groups(actor)
    loss.set_keys(reference_log_prob=("cache", "ref"))
    out = loss(td)
    assert ("cache", "ref") in td["transitions"].keys(True) and "reference_log_prob" not in td["transitions"].keys()
    loss(td)
    assert len(reference.rows) == 1
    loss.set_keys(reference_log_prob=None)  # back to the default key, absent: scored again
    torch.testing.assert_close(loss(td)["loss_tm"], out["loss_tm"])
    assert len(reference.rows) == 2


def test_a_cached_reference_of_the_wrong_shape_is_refused():
    actor, _, loss = _anchored_pair()
    td = _groups(actor)
    td["transitions", "reference_log_prob"] = torch.zeros(*td["transitions"].batch_size, 2)
    with pytest.raises(ValueError, match=r"'reference_log_prob' inside 'transitions' \(the cached reference "
                                         r"log-density\) has shape \(4, 18, 2\), expected one per transition"):
        loss(td)


def test_a_non_finite_cached_reference_is_refused_like_a_scored_one():
    actor, _, loss = _anchored_pair()
    td = _groups(actor)
    loss(td)
    td["transitions", "reference_log_prob"][1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"the reference scores .* has 1 non-finite"):
        loss(td)


def test_a_locked_batch_is_scored_without_writing_the_cache():
    actor, reference, loss = _anchored_pair()
    td = _groups(actor).lock_()
    expected = loss(td)["loss_tm"]
    torch.testing.assert_close(loss(td)["loss_tm"], expected)
    assert "reference_log_prob" not in td["transitions"].keys() and len(reference.rows) == 2


def test_cache_reference_log_prob_refuses_the_paper_target_and_the_flat_layout():
    actor = _actor()
    with pytest.raises(ValueError, match="TrajectoryMatchingLoss\(target='anchored'\)"):
        TrajectoryMatchingLoss(actor).cache_reference_log_prob(_groups(actor))
    _, _, loss = _anchored_pair()
    td = _groups(actor, num_groups=2, group_size=3, steps=2)
    flat = TensorDict(
        {
            "group_id": torch.arange(2).repeat_interleave(3),
            "transitions": td["transitions"].reshape(2, 3, 2).reshape(6, 2),
            "trajectories": {"episode_reward": td[REWARD].reshape(6)},
        },
        batch_size=[6],
    )
    with pytest.raises(ValueError, match="needs the grouped layout"):
        loss.cache_reference_log_prob(flat)
    torch.testing.assert_close(loss(flat)["loss_tm"], loss(td)["loss_tm"])  # the flat layout still works


def test_anchored_in_keys_and_accepted_keys():
    _, _, loss = _anchored_pair()
    assert "reference_log_prob" in TrajectoryMatchingLoss._AcceptedKeys.__dataclass_fields__
    assert loss.tensor_keys.reference_log_prob == "reference_log_prob"
    # The cache lives inside the transitions, which in_keys already carries whole.
    assert "transitions" in loss.in_keys


# ----------------------------------------------------------------------------- FlowGRPOLoss(micro_batch)


def _off_policy(td, scale, seed=3):
    td = td.clone()
    noise = torch.randn(td["transitions", "log_prob"].shape, generator=torch.Generator().manual_seed(seed))
    td["transitions", "log_prob"] += scale * noise
    return td


@pytest.mark.parametrize("with_reference", [False, True], ids=["no-kl", "kl"])
@pytest.mark.parametrize("off_policy", [0.0, 0.3], ids=["on-policy", "off-policy"])
@pytest.mark.parametrize("micro_batch", [1, 7, 1000])
def test_flow_grpo_micro_batch_equals_one_pass(with_reference, off_policy, micro_batch, float64):
    actor = _actor(learn_std=True)
    td = _off_policy(_groups(actor, num_groups=3, group_size=6, steps=4), off_policy)
    kwargs = {"clip_epsilon": 0.2}
    if with_reference:
        kwargs.update(reference_actor=_perturbed_copy(actor), kl_to_ref_coeff=0.5)
    one_pass = FlowGRPOLoss(actor, **kwargs)
    out = one_pass(td)
    if off_policy:
        assert 0.1 < out["clip_fraction"].item() < 0.9  # some ratios clipped, some not
    _total(out).backward()
    expected = _grads(actor)
    actor.zero_grad()
    micro = FlowGRPOLoss(actor, micro_batch=micro_batch, **copy.deepcopy(kwargs))
    out_micro = micro(td)
    assert not any(value.requires_grad for key, value in out_micro.items() if not key.startswith("loss_"))
    _total(out_micro).backward()
    for got, want in zip(_grads(actor), expected):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)
    assert set(out_micro.keys()) == set(out.keys())
    for key in out.keys():
        torch.testing.assert_close(out_micro[key], out[key].detach(), atol=1e-12, rtol=1e-10)


def test_flow_grpo_micro_batch_recomputes_only_transitions_with_a_gradient():
    base = _actor()
    actor = CountingActor(base)
    td = _groups(base)
    td[REWARD][:2] = 1.0  # two uninformative groups: advantage 0, coefficient 0
    loss = FlowGRPOLoss(actor, micro_batch=5)
    out = loss(td)
    forward_rows = sum(actor.rows)
    out["loss_objective"].backward()
    assert forward_rows == td["transitions"].batch_size.numel()
    assert sum(actor.rows) - forward_rows == td["transitions"][2:].batch_size.numel()
    assert max(actor.rows) <= 5


@pytest.mark.parametrize("value", [True, False, 2.0, "4"])
def test_flow_grpo_micro_batch_refuses_non_integers(value):
    with pytest.raises(TypeError, match=r"micro_batch must be an integer or None, got"):
        FlowGRPOLoss(_actor(), micro_batch=value)


def test_flow_grpo_micro_batch_second_backward_raises():
    actor = _actor()
    out = FlowGRPOLoss(actor, micro_batch=5)(_groups(actor))
    out["loss_objective"].backward()
    with pytest.raises(RuntimeError, match=r"backward through the .*a second time.*retain_graph"):
        out["loss_objective"].backward()


def test_flow_grpo_micro_batch_accepts_numpy_integers():
    assert FlowGRPOLoss(_actor(), micro_batch=np.int64(3)).micro_batch == 3


# ----------------------------------------------------------------------------- the generic two-pass helper


def test_linear_two_pass_loss_gives_the_gradient_of_a_nonlinear_loss_from_its_coefficients(float64):
    # loss_0 = sum_u softplus(a_u . theta) (non-linear, coefficient sigmoid), loss_1 = mean of the
    # squared terms of a second function: both exact by the chain rule, evaluated chunk by chunk.
    generator = torch.Generator().manual_seed(0)
    theta = nn.Parameter(torch.randn(3, generator=generator))
    td = TensorDict({"a": torch.randn(4, 5, 3, generator=generator)}, [4, 5])
    index = torch.tensor([0, 3, 4, 7, 12, 19])

    def first(chunk):
        return chunk["a"] @ theta

    def second(chunk):
        return (chunk["a"] ** 2) @ theta

    flat = td.reshape(-1)[index]
    loss_0 = torch.nn.functional.softplus(first(flat)).sum()
    loss_1 = (second(flat) ** 2).mean()
    expected = torch.autograd.grad(loss_0 + 2 * loss_1, theta)[0]
    with torch.no_grad():
        terms = [
            LinearTerm(first, torch.sigmoid(first(flat))),
            LinearTerm(second, 2 * second(flat) / index.numel()),
        ]
        values = [torch.nn.functional.softplus(first(flat)).sum(), (second(flat) ** 2).mean()]
    got_0, got_1 = linear_two_pass_loss(values, terms, td, [theta], chunk_size=4, index=index)
    (got_0 + 2 * got_1).backward()
    torch.testing.assert_close(theta.grad, expected)
    torch.testing.assert_close(got_0, loss_0.detach())
    direct = linear_terms_gradient(td, terms, [theta], chunk_size=2, index=index, scales=[1.0, 2.0])
    torch.testing.assert_close(direct[0], expected)


def test_chunked_apply_covers_every_row_in_order():
    td = TensorDict({"x": torch.arange(12.0).reshape(3, 4)}, [3, 4])
    sizes = []

    def read(chunk):
        sizes.append(chunk.batch_size[0])
        return chunk["x"]

    assert torch.equal(chunked_apply(read, td, 5), torch.arange(12.0))
    assert sizes == [5, 5, 2]
    assert torch.equal(chunked_apply(read, td, None, torch.tensor([11, 2])), torch.tensor([11.0, 2.0]))


def test_linear_two_pass_loss_needs_one_term_per_value():
    with pytest.raises(ValueError, match="one term per value"):
        linear_two_pass_loss([torch.zeros(())], [], TensorDict({}, [1]), [], chunk_size=1)


# ----------------------------------------------------------------------------- out_keys and select_out_keys


def _loss_key(loss):
    return "loss_objective" if isinstance(loss, FlowGRPOLoss) else "loss_tm"


def _every_loss(actor):
    losses = _all_losses(actor)
    losses["grpo-kl-in-reward"] = FlowGRPOLoss(actor, reference_actor=_perturbed_copy(actor), kl_in_reward_coeff=0.5)
    losses["grpo-kl-in-reward-micro"] = FlowGRPOLoss(actor, reference_actor=_perturbed_copy(actor),
                                                     kl_in_reward_coeff=0.5, micro_batch=5)
    return losses


@pytest.mark.parametrize("name", list(_every_loss(_actor())))
def test_out_keys_list_exactly_what_forward_returns(name):
    actor = _actor()
    loss = _every_loss(actor)[name]
    out = loss(_groups(actor))
    assert list(out.keys()) == [key for key in out.keys() if key in loss.out_keys]
    assert set(out.keys()) == set(loss.out_keys)
    assert all(value.requires_grad == key.startswith("loss_") for key, value in out.items())


@pytest.mark.parametrize("name", list(_every_loss(_actor())))
def test_select_out_keys_keeps_only_the_selected_outputs(name):
    # TorchRL's LossModule convention: select_out_keys(...) changes out_keys in place and the
    # forward returns only those; reset_out_keys() undoes it.
    actor = _actor()
    loss = _every_loss(actor)[name]
    everything = loss.out_keys
    selected = [_loss_key(loss), "frac_informative"] + (["loss_kl_to_ref"] if "loss_kl_to_ref" in everything else [])
    assert loss.select_out_keys(*selected) is loss
    assert loss.out_keys == selected
    out = loss(_groups(actor))
    assert set(out.keys()) == set(selected)
    _total(out).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert loss.reset_out_keys() is loss
    assert loss.out_keys == everything
    assert set(loss(_groups(actor)).keys()) == set(everything)
    with pytest.raises(RuntimeError, match="non existent"):
        loss.select_out_keys("loss_bc")


def test_select_out_keys_selection_gives_the_same_values():
    actor = _actor()
    td = _groups(actor)
    full = TrajectoryMatchingLoss(actor)(td)
    out = TrajectoryMatchingLoss(actor).select_out_keys("loss_tm")(td)
    assert list(out.keys()) == ["loss_tm"]
    assert torch.equal(out["loss_tm"], full["loss_tm"])


# ----------------------------------------------------------------------------- the target, chosen once


def test_the_target_string_is_resolved_to_a_target_object_once():
    actor = _actor()
    paper = TrajectoryMatchingLoss(actor)
    anchored = TrajectoryMatchingLoss(actor, target="anchored", reference_actor=_perturbed_copy(actor))
    assert isinstance(paper._target, trajectory_matching.PaperTarget)
    assert isinstance(anchored._target, trajectory_matching.AnchoredTarget)
    assert (paper.target, anchored.target) == ("paper", "anchored")
    # The anchored target reads the recorded log-density (an in_key) and the reference; the paper's neither.
    recorded = ("transitions", "log_prob")
    assert recorded in anchored.in_keys and recorded not in paper.in_keys
    assert anchored._reads_reference_log_prob and not paper._reads_reference_log_prob


# ----------------------------------------------------------------------------- a new loss on the core


class RewardWeightedRegressionLoss(TrajectoryGroupLoss):
    """Reward-weighted regression on trajectory groups, written against the loss core.

    ``loss_rwr = -mean over informative groups of sum_i softmax(beta R~)_i s_i``, plus a small
    non-linear penalty on the scores (``loss_score_l2``), so that the two-pass gradient has
    two non-trivial loss values to derive. Nothing here is about ``micro_batch``.
    """

    term_keys = ("loss_rwr", "loss_score_l2", "weight_entropy")

    def __init__(self, actor, *, beta=1.0, score_l2=1e-3, **kwargs):
        super().__init__(actor, **kwargs)
        self.register_coeff_buffer("beta", beta)
        self.score_l2 = score_l2

    def loss_terms(self, log_prob, scores, batch):
        log_weight = F.boltzmann_log_target(batch.reward, self.beta.detach(), informative=batch.informative)
        weight = log_weight.exp()
        return {
            "loss_rwr": -F.masked_mean((weight * scores).sum(-1), batch.informative),
            "loss_score_l2": self.score_l2 * (scores**2).mean(),
            "weight_entropy": -(weight * log_weight).sum(-1).mean(),
        }


def test_a_new_loss_is_one_function_under_sixty_lines():
    assert len(inspect.getsource(RewardWeightedRegressionLoss).splitlines()) < 60


@pytest.mark.parametrize("micro_batch", [1, 4, 1000])
@pytest.mark.parametrize("with_reference", [False, True], ids=["no-kl", "kl"])
def test_a_new_loss_gets_micro_batch_for_free(micro_batch, with_reference, float64):
    actor = _actor(learn_std=True)
    td = _finish_early(_groups(actor, num_groups=3, group_size=5, steps=4), steps_kept=2)
    td[REWARD][1] = 0.5  # one uninformative group: weight 0 in loss_rwr, not in loss_score_l2
    kwargs = {"beta": 2.0}
    if with_reference:
        kwargs.update(reference_actor=_perturbed_copy(actor), kl_to_ref_coeff=0.5)
    one_pass = RewardWeightedRegressionLoss(actor, **kwargs)
    out = one_pass(td)
    assert set(out.keys()) == set(one_pass.out_keys)
    _total(out).backward()
    expected = _grads(actor)
    actor.zero_grad()
    micro = RewardWeightedRegressionLoss(actor, micro_batch=micro_batch, **copy.deepcopy(kwargs))
    out_micro = micro(td)
    assert set(out_micro.keys()) == set(out.keys())
    for key in out.keys():
        torch.testing.assert_close(out_micro[key], out[key].detach(), atol=1e-12, rtol=1e-10)
    _total(out_micro).backward()
    for got, want in zip(_grads(actor), expected):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)
    # Each loss value on its own, too.
    for key in [key for key in out.keys() if key.startswith("loss_")]:
        actor.zero_grad()
        one_pass(td)[key].backward()
        expected = _grads(actor)
        actor.zero_grad()
        micro(td)[key].backward()
        for got, want in zip(_grads(actor), expected):
            torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)


def test_a_loss_without_loss_terms_says_so():
    class Unwritten(TrajectoryGroupLoss):
        term_keys = ("loss_x",)

    actor = _actor()
    with pytest.raises(NotImplementedError, match="Unwritten must implement loss_terms"):
        Unwritten(actor)(_groups(actor))


def test_objectives_import_no_private_name_from_another_package():
    import ast
    from pathlib import Path

    folder = Path(trajectory_matching.__file__).parent
    offenders = []
    for path in sorted(folder.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("torchrl_tmpo"):
                if node.module.startswith("torchrl_tmpo.objectives"):
                    continue
                offenders += [f"{path.name}: {alias.name} from {node.module}" for alias in node.names
                              if alias.name.startswith("_")]
    assert offenders == []
