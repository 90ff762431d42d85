"""The losses' fast path (``validate=``): no host read once a batch is validated, the same numbers (issue 24).

Host reads are counted by wrapping every ``torch.Tensor`` method that brings a value back to
the host (``item``, ``tolist``, ``__bool__``, ``cpu``, ``numpy``, ``nonzero``, ``__int__``,
``__float__``, ``__index__``) and ``torch.nonzero``; on an accelerator each of them is a
synchronization. The test actor (``GaussianStepActor``) reads nothing back itself, so the counts
are the losses' own.
"""

import copy
import pickle
import warnings

import pytest
import torch
from tensordict import TensorDict

from torchrl_tmpo import FlowGRPOLoss, TrajectoryBalanceLoss, TrajectoryMatchingLoss
from torchrl_tmpo.data import group_by_id
from torchrl_tmpo.objectives import VALIDATION_MODES
from torchrl_tmpo.objectives.common import _RECORDS_ATTRIBUTE
from torchrl_tmpo.trainers import total_loss
from conftest import counting_host_reads, gaussian_groups, make_gaussian_actor, parameter_grads, perturbed_copy

REWARD = ("trajectories", "episode_reward")
WEIGHT = ("trajectories", "path_weight")
# name -> loss(actor, reference, validate): the three losses, with what reads more than the batch's core entries.
LOSSES = {
    "matching": lambda actor, reference, validate: TrajectoryMatchingLoss(actor, validate=validate),
    "matching-anchored-budget-trust": lambda actor, reference, validate: TrajectoryMatchingLoss.recommended(
        actor, reference, kl_budget=0.03, trust_region=0.01, validate=validate),
    "matching-anchored-lagrange-kl": lambda actor, reference, validate: TrajectoryMatchingLoss(
        actor, target="anchored", reference_actor=reference, kl_to_ref_coeff=0.1, trust_region=0.01,
        trust_region_mode="lagrange", validate=validate),
    "matching-micro-trust": lambda actor, reference, validate: TrajectoryMatchingLoss(
        actor, micro_batch=5, trust_region=0.01, validate=validate),
    "grpo": lambda actor, reference, validate: FlowGRPOLoss(actor, validate=validate),
    "grpo-kl-in-reward-trust": lambda actor, reference, validate: FlowGRPOLoss(
        actor, reference_actor=reference, kl_in_reward_coeff=0.1, kl_target=0.01, trust_region=0.01,
        validate=validate),
    "grpo-micro-lagrange-kl": lambda actor, reference, validate: FlowGRPOLoss(
        actor, reference_actor=reference, kl_to_ref_coeff=0.1, trust_region=0.01, trust_region_mode="lagrange",
        micro_batch=5, validate=validate),
    "balance": lambda actor, reference, validate: TrajectoryBalanceLoss(actor, reference, validate=validate),
    "balance-learned-budget-trust": lambda actor, reference, validate: TrajectoryBalanceLoss(
        actor, reference, kl_budget=0.03, log_partition="learned", trust_region=0.01, validate=validate),
    "balance-contexts": lambda actor, reference, validate: TrajectoryBalanceLoss(
        actor, reference, beta=0.5, log_partition="learned", num_contexts=2, validate=validate),
}


def _setup(name, validate="always", seed=0):
    actor = make_gaussian_actor(seed)
    loss = LOSSES[name](actor, perturbed_copy(actor, scale=0.05), validate)
    return actor, loss


def _batch(actor):
    td = gaussian_groups(actor)
    td["context_index"] = torch.tensor([0, 1, 0, 1])  # read by "balance-contexts" only
    return td


def _reads(loss, td, backward=True):
    """The host reads of one forward (and its backward)."""
    with counting_host_reads() as counts:
        out = loss(td)
        if backward:
            total_loss(out).backward()
    return counts


def _micro(loss):
    return loss.micro_batch is not None


# ----------------------------------------------------------------------------- host reads


@pytest.mark.parametrize("name", LOSSES)
def test_the_default_path_reads_back_twice_per_forward(name):
    actor, loss = _setup(name)
    td = _batch(actor)
    # Exactly: one .tolist() of every deferred check on the batch with the count of used transitions
    # (TrajectoryGroupLoss._read_groups), one .tolist() of the score checks with the deterministic-policy
    # flag (_check_scores); micro_batch adds one .nonzero() in backward() (the rows with a non-zero
    # coefficient). On every forward: the first one on a batch (which caches the reference scores and the
    # behaviour moments in it, without a read) and the later ones alike.
    expected = {"tolist": 2, "nonzero": 1} if _micro(loss) else {"tolist": 2}
    for epoch in range(2):
        assert _reads(loss, td) == expected, epoch


@pytest.mark.parametrize("name", LOSSES)
def test_the_fast_path_reads_nothing_back_in_forward_and_backward(name):
    actor, loss = _setup(name, "once_per_batch")
    td = _batch(actor)
    with counting_host_reads() as counts:
        loss.cache_batch(td)
    # cache_batch: the batch checks with the count of used transitions, and the reference scores' check.
    assert counts == {"tolist": 2 if loss.reads_reference_log_prob else 1}
    # The first forward checks the actor's scores once (and a micro_batch backward finds its rows) ...
    assert _reads(loss, td) == ({"tolist": 1, "nonzero": 1} if _micro(loss) else {"tolist": 1})
    # ... the later epochs read nothing back.
    for epoch in range(3):
        assert _reads(loss, td) == {}, epoch


@pytest.mark.parametrize("name", ["matching", "matching-anchored-budget-trust", "grpo-micro-lagrange-kl",
                                  "balance-learned-budget-trust"])
def test_without_cache_batch_the_first_forward_validates_and_the_later_ones_read_nothing(name):
    actor, loss = _setup(name, "once_per_batch")
    td = _batch(actor)
    assert _reads(loss, td) == ({"tolist": 2, "nonzero": 1} if _micro(loss) else {"tolist": 2})
    for epoch in range(2):
        assert _reads(loss, td) == {}, epoch


@pytest.mark.parametrize("name", LOSSES)
def test_without_validation_no_forward_reads_anything_back(name):
    actor, loss = _setup(name, "never")
    for epoch in range(2):  # a fresh batch (no record, no count of used transitions), then its second epoch
        td = _batch(actor) if epoch == 0 else td
        assert _reads(loss, td) == {}, epoch
    with counting_host_reads() as counts:
        loss.cache_batch(_batch(actor))
    assert counts == {"tolist": 1}  # the count of used transitions, for the forwards to score those only


@pytest.mark.parametrize("name", ["matching", "grpo-micro-lagrange-kl", "balance"])
def test_first_batch_validates_the_first_batch_only(name):
    actor, loss = _setup(name, "first_batch")
    first, second = _batch(actor), gaussian_groups(actor, seed=1)
    second["context_index"] = first["context_index"]
    assert _reads(loss, first) == ({"tolist": 2, "nonzero": 1} if _micro(loss) else {"tolist": 2})
    assert _reads(loss, first) == {}
    assert _reads(loss, second) == {} and _reads(loss, second) == {}
    second[REWARD][0, 0] = float("nan")
    loss(second)  # not validated: no error (the loss is NaN)


# ----------------------------------------------------------------------------- the same numbers


@pytest.mark.parametrize("name", LOSSES)
def test_the_fast_path_gives_the_default_values_and_gradients_over_several_epochs(name):
    runs = {}
    for validate in ("always", "once_per_batch"):
        actor, loss = _setup(name, validate)
        optimizer = torch.optim.SGD(loss.parameters(), lr=0.05)
        td = _batch(actor)
        if validate != "always":
            loss.cache_batch(td)
        epochs = []
        for _ in range(3):  # PPO-style reuse: the policy moves, the batch stays
            optimizer.zero_grad()
            out = loss(td)
            total_loss(out).backward()
            epochs.append((out.detach(), parameter_grads(loss)))
            optimizer.step()
        loss.after_batch()
        runs[validate] = epochs, [buffer.clone() for buffer in loss.buffers()]
    (default, default_buffers), (fast, fast_buffers) = runs["always"], runs["once_per_batch"]
    micro = _micro(loss)
    for epoch, ((out, grads), (fast_out, fast_grads)) in enumerate(zip(default, fast)):
        assert list(fast_out.keys()) == list(out.keys())
        for key in out.keys():
            assert torch.equal(fast_out[key], out[key]), (epoch, key)
        for grad, fast_grad in zip(grads, fast_grads):
            if micro:
                # The fast backward recomputes every row in order; the default one skips the rows whose
                # coefficients are all 0 (masked or clipped), so its chunks, and the gradient's last bits, differ.
                torch.testing.assert_close(fast_grad, grad, rtol=1e-5, atol=1e-7)
            else:
                assert torch.equal(fast_grad, grad), epoch
    for buffer, fast_buffer in zip(default_buffers, fast_buffers):  # the Lagrange multiplier, the adaptive KL
        assert torch.equal(fast_buffer, buffer)


@pytest.mark.parametrize("name", ["matching", "matching-anchored-lagrange-kl", "grpo-kl-in-reward-trust",
                                  "matching-micro-trust"])
def test_unused_transitions_without_a_count_are_scored_and_masked_out(name):
    actor, default = _setup(name)
    td = _batch(actor)
    td[WEIGHT][:, ::2, 2:] = 0.0  # finished slots: transitions that no path reads with a non-zero weight
    expected = default(td.clone())
    total_loss(expected).backward()
    expected_grads = parameter_grads(actor)
    for cached in (False, True):  # the whole batch scored (no count), or the count read by cache_batch
        actor.zero_grad()
        loss = LOSSES[name](actor, copy.deepcopy(default.reference_actor), "never")
        batch = td.clone()
        if cached:
            loss.cache_batch(batch)
        out = loss(batch)
        total_loss(out).backward()
        for key in expected.keys():
            torch.testing.assert_close(out[key], expected[key], rtol=1e-5, atol=1e-7)
        for grad, want in zip(parameter_grads(actor), expected_grads):
            torch.testing.assert_close(grad, want, rtol=1e-5, atol=1e-7)


# ----------------------------------------------------------------------------- when a record is discarded


def _nan_reward(td):
    td[REWARD][0, 1] = float("nan")  # in place


def _negative_weight(td):
    weight = td[WEIGHT].clone()
    weight[1, 2, 0] = -0.5
    td[WEIGHT] = weight  # replaced


def _infinite_state(td):
    td["transitions", "x_next"][1, 2, 0] = float("inf")  # read by the actor only: its scores show it


def _nan_recorded_log_prob(td):
    td["transitions", "log_prob"][1, 4] = float("nan")


@pytest.mark.parametrize("mutate, match", [
    (_nan_reward, r"\('trajectories', 'episode_reward'\) has 1 non-finite.*\(0, 1\)"),
    (_negative_weight, r"\('trajectories', 'path_weight'\) has 1 negative value.*\(1, 2, 0\): -0.5"),
    (_infinite_state, r"trajectory scores \(from GaussianStepActor.log_prob on 'transitions'\) has 1 non-finite"),
    (_nan_recorded_log_prob, r"'log_prob' inside 'transitions' \(the sampling-time log-density\) has 1 non-finite"),
], ids=["reward-in-place", "weight-replaced", "state-in-place", "recorded-log-prob"])
def test_a_batch_changed_after_its_record_is_validated_again(mutate, match):
    actor, loss = _setup("matching-anchored-budget-trust", "once_per_batch")
    td = _batch(actor)
    loss.cache_batch(td)
    loss(td)
    assert _reads(loss, td) == {}
    mutate(td)
    with pytest.raises(ValueError, match=match):
        loss(td)


def test_a_scheduled_coefficient_is_validated_again():
    actor, loss = _setup("matching", "once_per_batch")
    td = _batch(actor)
    loss(td)
    loss.beta = 0.5  # in place: the record's target is stale, and beta is checked again
    assert _reads(loss, td) == {"tolist": 2}
    loss.beta = float("nan")
    with pytest.raises(ValueError, match="beta must be a finite number >= 0, got nan"):
        loss(td)


def test_without_validation_a_changed_batch_is_read_again_not_served_stale():
    actor, loss = _setup("matching-anchored-lagrange-kl", "never")
    td = _batch(actor)
    loss(td)
    td[REWARD] = -td[REWARD]  # replaced
    expected = _setup("matching-anchored-lagrange-kl")[1](td.clone())
    out = loss(td)
    assert torch.equal(out["loss_tm"], expected["loss_tm"]) and torch.equal(out["kl"], expected["kl"])


def test_copies_of_a_batch_start_without_its_record():
    actor, loss = _setup("matching", "once_per_batch")
    td = _batch(actor)
    loss.cache_batch(td)
    assert _RECORDS_ATTRIBUTE in td.__dict__
    for copied in (td.clone(), td.clone(False), td[:2], td.to("cpu", non_blocking=False).clone(),
                   copy.deepcopy(td), pickle.loads(pickle.dumps(td))):
        assert not copied.__dict__.get(_RECORDS_ATTRIBUTE)
        assert _reads(loss, copied) == {"tolist": 2}  # a new batch: validated on its first forward
        assert _reads(loss, copied) == {}


def test_settings_that_change_the_reading_discard_the_record():
    actor, loss = _setup("matching", "once_per_batch")
    td = _batch(actor)
    loss(td)
    td["trajectories", "reward"] = td[REWARD]
    loss.set_keys(episode_reward=("trajectories", "reward"))
    assert _reads(loss, td) == {"tolist": 2}
    loss.reward_eps = 1e-3
    assert _reads(loss, td) == {"tolist": 2}
    other = TrajectoryMatchingLoss(actor, validate="once_per_batch")  # another loss keeps its own record
    other.set_keys(episode_reward=("trajectories", "reward"))
    assert _reads(other, td) == {"tolist": 2} and _reads(loss, td) == {} and _reads(other, td) == {}


# ----------------------------------------------------------------------------- validation on: today's errors


def _set(key, index, value):
    def mutate(td):
        td[key][index] = value

    return mutate


BAD_BATCHES = [
    pytest.param(_set(REWARD, (0, 1), float("nan")), r"\('trajectories', 'episode_reward'\) has 1 non-finite.*\(0, 1\)",
                 True, id="reward-nan"),
    pytest.param(_set(WEIGHT, (0, 1, 2), float("inf")), r"\('trajectories', 'path_weight'\) has 1 non-finite",
                 True, id="weight-inf"),
    pytest.param(_set(WEIGHT, (2, 0, slice(None)), 0.0), r"is 0 on every transition of 1 trajectory",
                 True, id="unscored-trajectory"),
    pytest.param(_set(("transitions", "log_prob"), (1, 4), float("nan")),
                 r"'log_prob' inside 'transitions' \(the sampling-time log-density\)", True, id="recorded-nan"),
    pytest.param(_set(("transitions", "x_next"), (1, 2, 0), float("inf")),
                 r"trajectory scores \(from GaussianStepActor.log_prob on 'transitions'\) has 1 non-finite",
                 False, id="score-inf"),
]


@pytest.mark.parametrize("name", ["grpo", "matching-anchored-budget-trust"])
@pytest.mark.parametrize("validate", ["always", "once_per_batch", "first_batch"])
@pytest.mark.parametrize("mutate, match, in_the_batch", BAD_BATCHES)
def test_with_validation_on_bad_input_gives_the_default_error(name, validate, mutate, match, in_the_batch):
    actor, loss = _setup(name, validate)
    td = _batch(actor)
    mutate(td)
    with pytest.raises(ValueError, match=match):
        loss(td.clone())
    if validate == "always":
        return
    # cache_batch checks the batch's entries (and the reference's scores); the first forward the actor's scores.
    if in_the_batch:
        with pytest.raises(ValueError, match=match):
            loss.cache_batch(td)
    elif loss.reads_reference_log_prob:  # an infinite state: the reference's scores are infinite too
        with pytest.raises(ValueError, match=r"the reference scores \(from GaussianStepActor.log_prob on "
                                             r"'transitions'\) has 1 non-finite"):
            loss.cache_batch(td)
    else:
        loss.cache_batch(td)
        with pytest.raises(ValueError, match=match):
            loss(td)


def test_without_validation_structural_errors_still_raise():
    actor, loss = _setup("matching", "never")
    td = _batch(actor)
    del td[("trajectories", "path_index")]
    with pytest.raises(KeyError, match="path_index"):
        loss(td)
    td = _batch(actor)
    td[REWARD] = td[REWARD][:, :1]
    with pytest.raises(ValueError, match=r"'episode_reward'\) has shape \(4, 1\) but .*'path_index'"):
        loss(td)


def test_validate_is_one_of_the_modes():
    assert VALIDATION_MODES == ("always", "once_per_batch", "first_batch", "never")
    with pytest.raises(ValueError, match=r"validate must be one of \('always', 'once_per_batch'"):
        TrajectoryMatchingLoss(make_gaussian_actor(), validate="sometimes")


# ----------------------------------------------------------------------------- layouts and modes


def test_a_locked_batch_keeps_its_record_and_behaviour_moments():
    actor, loss = _setup("matching-micro-trust", "once_per_batch")
    optimizer = torch.optim.SGD(actor.parameters(), lr=0.5)
    td = _batch(actor).lock_()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "behaviour moments could not be cached" warning: the record keeps them
        first = loss(td)
    total_loss(first).backward()
    optimizer.step()
    assert first["trust_region_kl"].item() == 0.0
    optimizer.zero_grad()
    assert _reads(loss, td) == {}
    # The second epoch compares with the policy of the first forward, not with itself.
    assert loss(td)["trust_region_kl"].item() > 0.0


def test_a_flat_layout_is_regrouped_once():
    actor, loss = _setup("matching", "once_per_batch")
    grouped = _batch(actor)
    # One row per trajectory with its own transitions, as group_by_id reads it.
    groups, size = grouped.batch_size[0], grouped[REWARD].shape[-1]
    transitions = grouped["transitions"].reshape(groups * size, -1)
    flat = TensorDict({"transitions": transitions, "group_id": torch.arange(groups).repeat_interleave(size),
                       "trajectories": {"episode_reward": grouped[REWARD].reshape(-1)}}, [groups * size])
    expected = TrajectoryMatchingLoss(actor)(group_by_id(flat))
    loss(flat)
    assert _reads(loss, flat) == {}
    assert torch.equal(loss(flat)["loss_tm"], expected["loss_tm"])


def test_inference_mode_records_nothing():
    actor, loss = _setup("matching-anchored-budget-trust", "once_per_batch")
    td = _batch(actor)
    with torch.inference_mode():
        loss(td)
    assert not td.__dict__.get(_RECORDS_ATTRIBUTE)
    assert _reads(loss, td) == {"tolist": 2}  # then trained on: validated, recorded
    assert _reads(loss, td) == {}


@pytest.mark.parametrize("name", LOSSES)
def test_the_outputs_share_no_memory_with_the_record(name):
    actor, loss = _setup(name, "once_per_batch")
    loss.eval()  # no controller update between the forwards (the Lagrange multiplier, the adaptive KL)
    td = _batch(actor)
    loss.cache_batch(td)
    first = loss(td).detach()
    expected = first.clone()
    for value in first.values():
        value.add_(1.0)  # in place, as a logger accumulating into the output could
    second = loss(td)
    for key in expected.keys():
        assert torch.equal(second[key], expected[key]), key


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", LOSSES)
def test_on_a_gpu_the_fast_path_never_synchronizes(name):
    # The device-level check behind the counts above: CUDA raises on any synchronization, including
    # those the counting wrappers cannot see (a boolean-mask index, a nonzero inside an op).
    actor, loss = _setup(name, "once_per_batch")
    td = _batch(actor).to("cuda")
    loss.to("cuda")
    loss.cache_batch(td)
    total_loss(loss(td)).backward()  # the first forward checks the actor's scores
    never = LOSSES[name](actor, copy.deepcopy(loss.reference_actor), "never")
    fresh = _batch(actor.cpu()).to("cuda")
    actor.to("cuda")
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for epoch in range(2):
            total_loss(loss(td)).backward()
            total_loss(never(fresh)).backward()  # a batch without a record, not validated
    finally:
        torch.cuda.set_sync_debug_mode(0)


def test_read_layout_without_value_checks_runs_no_tensor_operation():
    """``read_layout(value_checks=False)``, how an unvalidated forward reads its batch: the structural
    checks still raise, the value checks are neither built nor run (no tensor operation at all)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from torchrl_tmpo.data import TrajectoryGroupKeys
    from torchrl_tmpo.data.trajectory_groups import read_layout
    from torchrl_tmpo.checks import raise_first_failure

    batch = gaussian_groups(make_gaussian_actor(), num_groups=2, group_size=3)
    batch.set(WEIGHT, batch.get(WEIGHT).clone().index_fill_(-1, torch.tensor([0]), -1.0))  # a bad value
    operations = []

    class Recording(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            operations.append(str(func))
            return func(*args, **(kwargs or {}))

    with Recording():
        *_, checks = read_layout(batch, TrajectoryGroupKeys(), value_checks=False)
    assert checks == [] and operations == []
    *_, checks = read_layout(batch, TrajectoryGroupKeys())
    with pytest.raises(ValueError, match="negative value"):
        raise_first_failure(checks)
    broken = batch.clone(False)
    del broken[REWARD]
    with pytest.raises(KeyError, match="episode_reward"):
        read_layout(broken, TrajectoryGroupKeys(), value_checks=False)
