"""Bad, degenerate and low-precision input to the group losses (issue 10).

Each test checks a result against independent truth (closed forms, numpy/float64
recomputations, torch.distributions, the behaviour of an ordinary autograd graph)
or that the error names the key, argument or value at fault.
"""

import copy
import math
import re
import warnings

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from tensordict import TensorDict

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.data import LOG_PROB_REDUCTION_CODES, check_layout, independent_groups
from torchrl_tmpo.objectives import functional as F
from torchrl_tmpo.toys import HistogramPolicy
from conftest import gaussian_groups as _groups  # noqa: E402
from conftest import make_gaussian_actor as _actor  # noqa: E402
from conftest import parameter_grads as _grads  # noqa: E402

settings.register_profile("tmpo", deadline=None, max_examples=60, derandomize=True)
settings.load_profile("tmpo")

REWARD = ("trajectories", "episode_reward")
WEIGHT = ("trajectories", "path_weight")
INDEX = ("trajectories", "path_index")
HALF_DTYPES = [torch.float16, torch.bfloat16]


def _loss_value(loss, td):
    out = loss(td)
    return out["loss_tm"] if "loss_tm" in out.keys() else out["loss_objective"]


def _both_losses(actor, **kwargs):
    return [TrajectoryMatchingLoss(actor, **kwargs), FlowGRPOLoss(actor, **kwargs)]


def _anchored(actor, **kwargs):
    return TrajectoryMatchingLoss(actor, target="anchored", reference_actor=copy.deepcopy(actor), **kwargs)


def _standardized_numpy(rewards, eps=1e-8):
    """Float64 numpy standardization, written independently of the library."""
    values = np.asarray(rewards, dtype=np.float64)
    centered = values - values.mean(-1, keepdims=True)
    return centered / (values.std(-1, keepdims=True) + eps)


def _cast(td, dtype):
    return td.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)


# ----------------------------------------------------------------------------- 1. constant groups


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, *HALF_DTYPES])
@pytest.mark.parametrize("value", [0.7, 0.1, -3.3, 1e4 + 0.3])
def test_group_standardize_maps_an_unrepresentable_constant_group_to_exact_zeros(dtype, value):
    rewards = torch.full((3, 8), value, dtype=dtype)
    # The naive (R - mean) / (std + eps) is far from 0 here: the rounding error of the mean
    # divided by 1e-8 (this is what the issue observed for 0.7 in float32).
    assert F.group_standardize(rewards).abs().max().item() == 0.0
    assert F.group_advantage(rewards).abs().max().item() == 0.0
    assert F.group_advantage(rewards, informative=F.informative_groups(rewards)).abs().max().item() == 0.0


@given(
    st.floats(-1e6, 1e6, allow_nan=False, width=32),
    st.integers(2, 30),
    st.sampled_from([torch.float32, torch.float64, torch.float16, torch.bfloat16]),
)
def test_group_standardize_of_any_constant_group_is_exactly_zero(value, group_size, dtype):
    rewards = torch.full((2, group_size), value).to(dtype)
    assume(bool(torch.isfinite(rewards).all()))  # beyond float16's range
    assert torch.equal(F.group_standardize(rewards), torch.zeros_like(rewards))


@given(st.integers(1, 4), st.integers(2, 9), st.integers(0, 2**31 - 1))
def test_group_standardize_keeps_its_results_on_ordinary_groups(num_groups, group_size, seed):
    rewards = torch.randn(num_groups, group_size, generator=torch.Generator().manual_seed(seed)) * 5 + 2
    expected = torch.from_numpy(_standardized_numpy(rewards.double().numpy())).float()
    got = F.group_standardize(rewards)
    assert got.dtype == rewards.dtype
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, *HALF_DTYPES])
def test_flow_grpo_on_constant_groups_gives_exact_zero_loss_and_gradient(dtype):
    actor = _actor()
    td = _groups(actor, num_groups=4, group_size=8)
    td[REWARD] = torch.full((4, 8), 0.7, dtype=dtype)
    loss = FlowGRPOLoss(actor)
    out = loss(td)
    out["loss_objective"].backward()
    # Zero advantage: -min(r * 0, clip(r) * 0) = 0 for every transition.
    assert out["loss_objective"].item() == 0.0
    assert out["advantage_abs_mean"].item() == 0.0
    assert all(g.abs().max().item() == 0.0 for g in _grads(actor))


@pytest.mark.parametrize("dtype", [torch.float32, *HALF_DTYPES])
def test_matching_loss_on_constant_groups_has_a_uniform_target(dtype):
    actor = _actor()
    td = _groups(actor, num_groups=4, group_size=8)
    td[REWARD] = torch.full((4, 8), 0.7, dtype=dtype)
    out = TrajectoryMatchingLoss(actor, beta=5.0)(td)
    out["loss_tm"].backward()
    assert out["loss_tm"].item() == 0.0
    assert all(g.abs().max().item() == 0.0 for g in _grads(actor))
    # No informative group: the diagnostics average every group, whose target is uniform.
    assert out["target_entropy"].item() == pytest.approx(math.log(8), abs=1e-6)


def test_near_constant_group_gets_zero_advantage_while_others_keep_theirs():
    actor = _actor()
    td = _groups(actor, num_groups=2, group_size=4, steps=2)
    rewards = torch.tensor([[0.0, 1.0, 3.0, 2.0], [0.7, 0.7, 0.7 + 5e-7, 0.7]])
    td[REWARD] = rewards
    FlowGRPOLoss(actor, reward_eps=1e-6)(td)["loss_objective"].backward()
    got = _grads(actor)
    actor.zero_grad()
    # On policy the GRPO gradient is -mean_i A_i mean_l grad log pi (as in test_losses), with
    # A = standardized rewards in the informative group and 0 in the near-constant one.
    advantage = torch.from_numpy(_standardized_numpy(rewards.numpy())).float()
    advantage[1] = 0.0
    log_prob = actor.log_prob(td["transitions"]).reshape(2, 4, 2)
    (-(advantage * log_prob.mean(-1)).mean()).backward()
    for g, want in zip(got, _grads(actor)):
        torch.testing.assert_close(g, want, atol=1e-6, rtol=1e-5)


def test_standardization_eps_is_an_argument_of_both_losses():
    actor = _actor()
    td = _groups(actor)
    rewards = td[REWARD]
    eps = 0.75
    standardized = torch.from_numpy(_standardized_numpy(rewards.numpy(), eps))
    grpo = FlowGRPOLoss(actor, advantage_eps=eps)(td)
    torch.testing.assert_close(grpo["advantage_abs_mean"].double(), standardized.abs().mean(), atol=1e-6, rtol=1e-6)
    beta = 2.0
    target = torch.distributions.Categorical(logits=beta * standardized)
    tm = TrajectoryMatchingLoss(actor, beta=beta, standardize_eps=eps)(td)
    torch.testing.assert_close(tm["target_entropy"].double(), target.entropy().mean(), atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda actor: TrajectoryMatchingLoss(actor, standardize_eps=-1e-8), "standardize_eps"),
        (lambda actor: TrajectoryMatchingLoss(actor, standardize_eps=float("nan")), "standardize_eps"),
        (lambda actor: FlowGRPOLoss(actor, advantage_eps=-1.0), "advantage_eps"),
        (lambda actor: FlowGRPOLoss(actor, reward_eps=float("inf")), "reward_eps"),
    ],
)
def test_bad_eps_arguments_are_refused_by_name(make, name):
    with pytest.raises(ValueError, match=rf"{name} must be a finite number >= 0"):
        make(_actor())


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda actor: FlowGRPOLoss(actor, clip_epsilon=0.0), ValueError, r"clip_epsilon must be a finite number > 0, got 0.0"),
        (lambda actor: FlowGRPOLoss(actor, clip_epsilon=float("inf")), ValueError, r"clip_epsilon must be a finite number > 0"),
        (lambda actor: FlowGRPOLoss(actor, clip_epsilon="0.2"), TypeError, r"clip_epsilon must be a real number, got '0.2' \(str\)"),
        (lambda actor: TrajectoryMatchingLoss(actor, beta=-1.0), ValueError, r"beta must be a finite number >= 0, got -1.0"),
        (lambda actor: TrajectoryMatchingLoss(actor, beta=True), TypeError, r"beta must be a real number, got True \(bool\)"),
        (lambda actor: TrajectoryMatchingLoss(actor, reward_eps=None), TypeError, r"reward_eps must be a real number, got None"),
        (lambda actor: TrajectoryMatchingLoss(actor, score_reduction="max"), ValueError,
         r"score_reduction must be one of \('sum', 'mean'\), got 'max'"),
        (lambda actor: TrajectoryMatchingLoss(actor, target="tilted"), ValueError,
         r"target must be one of \('paper', 'anchored'\), got 'tilted'"),
    ],
)
def test_bad_arguments_raise_type_or_value_errors_in_the_checks_wording(make, error, match):
    # torchrl_tmpo.checks: TypeError for a wrong type, ValueError for a value out of range.
    with pytest.raises(error, match=match):
        make(_actor())


def test_scheduled_non_positive_clip_epsilon_is_refused():
    actor = _actor()
    loss = FlowGRPOLoss(actor)
    loss.clip_epsilon = 0.0
    with pytest.raises(ValueError, match=r"clip_epsilon must be a finite number > 0, got 0.0"):
        loss(_groups(actor))


# ----------------------------------------------------------------------------- 2. shared validation


def _set(key, index, value):
    def mutate(td):
        td[key][index] = value

    return mutate


_NON_FINITE_INPUTS = [
    pytest.param(_set(REWARD, (0, 1), float("nan")), r"\('trajectories', 'episode_reward'\) has 1 non-finite.*\(0, 1\)",
                 id="reward-nan"),
    pytest.param(_set(("transitions", "x_next"), (1, 2, 0), float("inf")),
                 r"trajectory scores \(from GaussianStepActor.log_prob on 'transitions'\) has 1 non-finite.*\(1, 0\)",
                 id="score-inf"),
    pytest.param(_set(WEIGHT, (0, 1, 2), float("nan")),
                 r"\('trajectories', 'path_weight'\) has 1 non-finite.*\(0, 1, 2\)", id="weight-nan"),
    pytest.param(_set(WEIGHT, (2, 0, 0), float("inf")),
                 r"\('trajectories', 'path_weight'\) has 1 non-finite.*\(2, 0, 0\)", id="weight-inf"),
]


@pytest.mark.parametrize("mutate, match", _NON_FINITE_INPUTS)
@pytest.mark.parametrize("make_loss", [FlowGRPOLoss, TrajectoryMatchingLoss,
                                       lambda actor: TrajectoryMatchingLoss(actor, micro_batch=5),
                                       lambda actor: FlowGRPOLoss(actor, micro_batch=5)],
                         ids=["grpo", "tm", "tm-micro", "grpo-micro"])
def test_non_finite_input_is_refused_by_both_losses(make_loss, mutate, match):
    actor = _actor()
    td = _groups(actor)
    mutate(td)
    with pytest.raises(ValueError, match=match):
        make_loss(actor)(td)


@pytest.mark.parametrize("make_loss", [FlowGRPOLoss, _anchored, lambda actor: _anchored(actor, micro_batch=4),
                                       lambda actor: FlowGRPOLoss(actor, micro_batch=4)],
                         ids=["grpo", "anchored", "anchored-micro", "grpo-micro"])
def test_non_finite_recorded_log_prob_names_the_recorded_key(make_loss):
    actor = _actor()
    td = _groups(actor)
    td["transitions", "log_prob"][1, 4] = float("nan")
    with pytest.raises(ValueError, match=r"'log_prob' inside 'transitions' \(the sampling-time log-density\) "
                                         r"has 1 non-finite.*\(1, 4\)"):
        make_loss(actor)(td)


def test_rewards_are_checked_for_finiteness_once_per_forward(monkeypatch):
    actor = _actor()
    td = _groups(actor)
    reward = td[REWARD]
    calls = []
    isfinite = torch.isfinite

    def counting_isfinite(tensor):
        if isinstance(tensor, torch.Tensor) and tensor.data_ptr() == reward.data_ptr():
            calls.append(tensor.shape)
        return isfinite(tensor)

    monkeypatch.setattr(torch, "isfinite", counting_isfinite)
    for loss in [*_both_losses(actor), TrajectoryMatchingLoss(actor, micro_batch=5), _anchored(actor),
                 FlowGRPOLoss(actor, micro_batch=5)]:
        calls.clear()
        loss(td)
        assert len(calls) == 1, type(loss).__name__


# ----------------------------------------------------------------------------- 3. precision


@pytest.mark.parametrize("dtype", HALF_DTYPES)
def test_half_precision_matching_equals_a_float64_reference(dtype):
    generator = torch.Generator().manual_seed(3)
    scores = (torch.randn(5, 7, generator=generator) * 3).to(dtype).requires_grad_(True)
    rewards = torch.randn(5, 7, generator=generator).to(dtype)
    rewards[2] = 0.7  # a constant group too: masked, it must not poison the gradient
    loss = F.trajectory_matching_loss(scores, rewards, beta=2.0)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(scores.grad).all()
    reference_scores = scores.detach().double().requires_grad_(True)
    reference = F.trajectory_matching_loss(reference_scores, rewards.double(), beta=2.0)
    reference.backward()
    torch.testing.assert_close(loss.double(), reference, atol=1e-5, rtol=1e-5)
    # The gradient lands in the scores' own dtype: compare to its resolution.
    tolerance = 2 * torch.finfo(dtype).eps
    torch.testing.assert_close(scores.grad.double(), reference_scores.grad, atol=tolerance, rtol=tolerance)
    assert scores.grad[2].abs().max().item() == 0.0


@pytest.mark.parametrize("dtype", HALF_DTYPES)
def test_half_precision_constant_rewards_give_exact_zero_with_zero_gradient(dtype):
    scores = torch.randn(3, 5).to(dtype).requires_grad_(True)
    loss = F.trajectory_matching_loss(scores, torch.full((3, 5), 0.7, dtype=dtype))
    loss.backward()
    assert loss.item() == 0.0
    assert scores.grad.abs().max().item() == 0.0


@pytest.mark.parametrize("dtype", HALF_DTYPES)
@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss], ids=["tm", "grpo"])
def test_half_precision_rewards_in_the_losses_equal_a_float64_reference(make_loss, dtype):
    actor = _actor()
    td = _groups(actor)
    td[REWARD] = td[REWARD].to(dtype)
    loss = _loss_value(make_loss(actor), td)
    loss.backward()
    got = _grads(actor)
    assert torch.isfinite(loss) and all(torch.isfinite(g).all() for g in got)
    # Reference: the same (rounded) rewards, actor and data in float64.
    actor64 = copy.deepcopy(actor).double()
    td64 = _cast(td, torch.float64)
    expected = _loss_value(make_loss(actor64), td64)
    expected.backward()
    torch.testing.assert_close(loss.double(), expected, atol=1e-5, rtol=1e-4)
    for g, want in zip(got, _grads(actor64)):
        torch.testing.assert_close(g.double(), want, atol=1e-5, rtol=1e-3)


@pytest.mark.parametrize("dtype", HALF_DTYPES)
@pytest.mark.parametrize(
    "make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss, lambda actor: TrajectoryMatchingLoss(actor, micro_batch=7),
                  lambda actor: FlowGRPOLoss(actor, micro_batch=7)],
    ids=["tm", "grpo", "tm-micro", "grpo-micro"],
)
def test_half_precision_actor_and_data_stay_finite_and_close_to_float64(make_loss, dtype):
    actor = _actor()
    td = _cast(_groups(actor), dtype)
    actor_half = copy.deepcopy(actor).to(dtype)
    loss = _loss_value(make_loss(actor_half), td)
    loss.backward()
    assert loss.dtype == torch.float32  # statistics in float32, not in the half dtype
    assert torch.isfinite(loss)
    assert all(torch.isfinite(g).all() for g in _grads(actor_half))
    actor64 = copy.deepcopy(actor).double()
    expected = _loss_value(make_loss(actor64), _cast(td, torch.float64))
    # The half-precision network itself computes log-densities to ~1e-3 (float16) / 1e-2 (bfloat16).
    tolerance = 0.01 if dtype == torch.float16 else 0.05
    torch.testing.assert_close(loss.double(), expected, atol=tolerance, rtol=tolerance)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, *HALF_DTYPES])
@pytest.mark.parametrize("beta", [1e-3, 1.0, 1e4])
def test_extreme_temperature_and_scores_stay_finite_in_every_dtype(dtype, beta):
    # 1e6 is beyond float16's range (65504): its extreme is 6e4.
    scale = 6e4 if dtype == torch.float16 else 1e6
    generator = torch.Generator().manual_seed(0)
    scores = ((torch.rand(3, 16, generator=generator) * 2 - 1) * scale).to(dtype).requires_grad_(True)
    rewards = torch.randn(3, 16, generator=generator).to(dtype)
    loss = F.trajectory_matching_loss(scores, rewards, beta=beta)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(scores.grad).all()
    reference = F.trajectory_matching_loss(scores.detach().double(), rewards.double(), beta=beta)
    # log-softmax of scores of magnitude 1e6 in float32 rounds to ~0.1 absolute.
    torch.testing.assert_close(loss.double(), reference, atol=0.5 if dtype != torch.float64 else 1e-9, rtol=1e-6)


# ----------------------------------------------------------------------------- 4. empty batches


def _empty_batch(actor):
    return _groups(actor)[:0]


@pytest.mark.parametrize(
    "make_loss", [TrajectoryMatchingLoss, lambda actor: TrajectoryMatchingLoss(actor, micro_batch=4), FlowGRPOLoss,
                  _anchored, lambda actor: FlowGRPOLoss(actor, micro_batch=4)],
    ids=["tm", "tm-micro", "grpo", "anchored", "grpo-micro"],
)
def test_empty_batch_is_refused_naming_the_empty_group_dimension(make_loss):
    actor = _actor()
    td = _empty_batch(actor)
    assert td.batch_size == (0,)
    with pytest.raises(ValueError, match=r"holds no groups \(G = 0\).*'episode_reward'\) has shape \(0, 6\)"):
        make_loss(actor)(td)


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss])
def test_empty_flat_layout_is_refused(make_loss):
    actor = _actor()
    flat = TensorDict(
        {
            "group_id": torch.zeros(0, dtype=torch.long),
            "transitions": TensorDict({"log_prob": torch.zeros(0, 2)}, [0, 2]),
            "trajectories": {"episode_reward": torch.zeros(0)},
        },
        batch_size=[0],
    )
    with pytest.raises(ValueError, match=r"no rows \(N = 0\), so the batch holds no groups \(G = 0\)"):
        make_loss(actor)(flat)


# ----------------------------------------------------------------------------- 5. path weights


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss])
def test_negative_path_weight_is_refused_naming_key_index_and_value(make_loss):
    actor = _actor()
    td = _groups(actor)
    td[WEIGHT][1, 2, 0] = -0.5
    td[WEIGHT][3, 0, 1] = -2.0
    with pytest.raises(ValueError, match=r"\('trajectories', 'path_weight'\) has 2 negative value\(s\) "
                                         r"\(first at index \(1, 2, 0\): -0.5\)"):
        make_loss(actor)(td)


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss])
def test_trajectory_without_positive_weight_is_refused(make_loss):
    actor = _actor()
    td = _groups(actor)
    td[WEIGHT][2, 3] = 0.0
    with pytest.raises(ValueError, match=r"'path_weight'\) is 0 on every transition of 1 trajectory\(ies\) "
                                         r"\(first: \[\*groups, K\] index \(2, 3\)\)"):
        make_loss(actor)(td)


def test_empty_paths_are_refused():
    actor = _actor()
    td = _groups(actor)
    td[INDEX] = td[INDEX][..., :0]
    td[WEIGHT] = td[WEIGHT][..., :0]
    for loss in _both_losses(actor):
        with pytest.raises(ValueError, match=r"'path_index'\) has shape \(4, 6, 0\): the paths are empty \(L = 0\)"):
            loss(td)


def _with_padded_queries(td, pad):
    """Appends ``pad`` padded transitions per trajectory with weight 0 (as GroupedCollector pads)."""
    index, weight = td[INDEX], td[WEIGHT]
    padded = td.clone()
    # Padding points at real transitions (valid data) and is masked by its weight.
    padded[INDEX] = torch.cat([index, index[..., :pad]], -1)
    padded[WEIGHT] = torch.cat([weight, torch.zeros_like(weight[..., :pad])], -1)
    return padded


@pytest.mark.parametrize(
    "make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss, lambda actor: TrajectoryMatchingLoss(actor, micro_batch=5),
                  lambda actor: FlowGRPOLoss(actor, micro_batch=5)],
    ids=["tm", "grpo", "tm-micro", "grpo-micro"],
)
def test_zero_weight_padding_is_accepted_and_changes_nothing(make_loss):
    actor = _actor()
    td = _groups(actor)
    expected = _loss_value(make_loss(actor), td)
    expected.backward()
    expected_grads = _grads(actor)
    actor.zero_grad()
    padded = _with_padded_queries(td, pad=2)
    loss = _loss_value(make_loss(actor), padded)
    loss.backward()
    torch.testing.assert_close(loss, expected.detach())
    for g, want in zip(_grads(actor), expected_grads):
        torch.testing.assert_close(g, want)


def test_check_layout_applies_the_weight_rules():
    td = independent_groups(TensorDict({}, [2, 3, 2]), torch.rand(2, 3))
    td[WEIGHT][0, 1] = torch.tensor([0.0, 0.5])  # partly padded: fine
    check_layout(td)
    td[WEIGHT][0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match=r"'path_weight'\) has 1 non-finite.*\(0, 1, 1\)"):
        check_layout(td)


# ----------------------------------------------------------------------------- 8. recorded reduction


@pytest.mark.parametrize(
    "make_loss", [FlowGRPOLoss, _anchored, lambda actor, **kw: _anchored(actor, micro_batch=4, **kw),
                  lambda actor, **kw: FlowGRPOLoss(actor, micro_batch=4, **kw)],
    ids=["grpo", "anchored", "anchored-micro", "grpo-micro"],
)
@pytest.mark.parametrize("recorded, scored", [("sum", "mean"), ("mean", "sum")])
def test_recorded_reduction_must_match_score_reduction(make_loss, recorded, scored):
    actor = _actor()
    td = _groups(actor, reduction=recorded)
    loss = make_loss(actor, score_reduction=scored)
    with pytest.raises(ValueError, match=rf"'log_prob_reduction' inside 'transitions' records that 'log_prob' was "
                                         rf"reduced over the event dims with '{recorded}', but \w+ has "
                                         rf"score_reduction='{scored}'"):
        loss(td)


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_matching_reduction_is_accepted_and_on_policy(reduction):
    actor = _actor()
    td = _groups(actor, reduction=reduction)
    assert (td["transitions", "log_prob_reduction"] == LOG_PROB_REDUCTION_CODES[reduction]).all()
    assert td["transitions", "log_prob_reduction"].dtype == torch.int8
    out = FlowGRPOLoss(actor, score_reduction=reduction)(td)
    # Recorded and recomputed with the same reduction: the ratio is 1, nothing is clipped.
    assert out["ratio_mean"].item() == pytest.approx(1.0, abs=1e-6)
    assert out["clip_fraction"].item() == 0.0


def test_batch_without_reduction_code_is_accepted():
    actor = _actor()
    td = _groups(actor, reduction="mean")
    td["transitions"].del_("log_prob_reduction")
    out = FlowGRPOLoss(actor, score_reduction="mean")(td)
    assert out["ratio_mean"].item() == pytest.approx(1.0, abs=1e-6)


def test_unknown_reduction_code_is_named():
    actor = _actor()
    td = _groups(actor)
    td["transitions", "log_prob_reduction"][0, 3] = 7
    with pytest.raises(ValueError, match=r"with unknown code 7 \(known: \{'sum': 0, 'mean': 1\}\)"):
        FlowGRPOLoss(actor)(td)


def test_set_keys_renames_the_reduction_code():
    actor = _actor()
    td = _groups(actor, reduction="sum")
    td["transitions"].rename_key_("log_prob_reduction", "code")
    loss = FlowGRPOLoss(actor, score_reduction="mean")
    loss(td)  # the default key is absent: nothing to check
    loss.set_keys(sample_log_prob_reduction="code")
    with pytest.raises(ValueError, match=r"'code' inside 'transitions' records that 'log_prob'"):
        loss(td)


def test_paper_target_does_not_read_the_recorded_log_prob():
    actor = _actor()
    td = _groups(actor, reduction="sum")
    td["transitions", "log_prob"][0, 0] = float("nan")  # neither read nor checked
    out = TrajectoryMatchingLoss(actor, score_reduction="mean")(td)
    assert torch.isfinite(out["loss_tm"])


def test_histogram_policy_records_its_reduction():
    policy = HistogramPolicy(num_bins=8)
    td = next(iter(IndependentGroupCollector(policy, lambda x: x[..., 0], 3, 4, sample_kwargs={"reduction": "mean"})))
    assert td["transitions", "log_prob_reduction"].tolist() == [[LOG_PROB_REDUCTION_CODES["mean"]] * 4] * 3
    assert policy.sample_step(5)["log_prob_reduction"].tolist() == [LOG_PROB_REDUCTION_CODES["sum"]] * 5


# ----------------------------------------------------------------------------- reward dtypes and shapes


@pytest.mark.parametrize("dtype", [torch.long, torch.int32, torch.bool])
@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss])
def test_integer_and_bool_rewards_are_cast_to_float(make_loss, dtype):
    actor = _actor()
    td = _groups(actor)
    integer_rewards = (td[REWARD] > 0) if dtype == torch.bool else (10 * td[REWARD]).round().to(dtype)
    td[REWARD] = integer_rewards.to(torch.float32)
    expected = _loss_value(make_loss(actor), td)
    td[REWARD] = integer_rewards
    torch.testing.assert_close(_loss_value(make_loss(actor), td), expected)


def test_functional_accepts_integer_rewards():
    scores = torch.randn(3, 4)
    rewards = torch.randint(0, 3, (3, 4))
    expected = F.trajectory_matching_loss(scores, rewards.float())
    torch.testing.assert_close(F.trajectory_matching_loss(scores, rewards), expected)


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss])
def test_trailing_singleton_reward_is_squeezed(make_loss):
    actor = _actor()
    td = _groups(actor)
    expected = _loss_value(make_loss(actor), td)
    td[REWARD] = td[REWARD].unsqueeze(-1)
    torch.testing.assert_close(_loss_value(make_loss(actor), td), expected)


def test_trailing_singleton_reward_in_the_flat_layout_is_squeezed():
    actor = _actor()
    td = _groups(actor, num_groups=2, group_size=3, steps=2)
    flat = TensorDict(
        {
            "group_id": torch.arange(2).repeat_interleave(3),
            "transitions": td["transitions"].reshape(2, 3, 2).reshape(6, 2),
            "trajectories": {"episode_reward": td[REWARD].reshape(6, 1)},
        },
        batch_size=[6],
    )
    loss = TrajectoryMatchingLoss(actor)
    torch.testing.assert_close(loss(flat)["loss_tm"], loss(td)["loss_tm"])


@pytest.mark.parametrize("shape", [(4, 7), (4, 6, 2), (4,)])
def test_reward_shape_mismatch_names_the_reward_key(shape):
    actor = _actor()
    td = _groups(actor)
    td[REWARD] = torch.zeros(shape)
    for loss in _both_losses(actor):
        with pytest.raises(ValueError, match=rf"^\('trajectories', 'episode_reward'\) has shape {re_shape(shape)}"):
            loss(td)


def re_shape(shape):
    return re.escape(str(tuple(shape)))


# ----------------------------------------------------------------------------- anchored target keys


def test_anchored_target_without_recorded_log_prob_suggests_set_keys():
    actor = _actor()
    td = _groups(actor)
    td["transitions"].rename_key_("log_prob", "recorded_log_prob")
    loss = _anchored(actor)
    with pytest.raises(KeyError, match=r"sampling-time log-density at 'log_prob' inside 'transitions' \(or TorchRL's "
                                       r"'action_log_prob' / 'sample_log_prob'\).*set_keys\(sample_log_prob=\.\.\.\)"):
        loss(td)
    loss.set_keys(sample_log_prob="recorded_log_prob")
    assert torch.isfinite(loss(td)["loss_tm"])


def test_torchrl_action_log_prob_is_read_without_set_keys():
    actor = _actor()
    td = _groups(actor)
    expected = _anchored(actor)(td.clone())["loss_tm"]
    td["transitions"].rename_key_("log_prob", "action_log_prob")
    torch.testing.assert_close(_anchored(actor)(td)["loss_tm"], expected)


# ----------------------------------------------------------------------------- micro_batch


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss], ids=["tm", "grpo"])
@pytest.mark.parametrize("value", [True, False, 2.0, "4"])
def test_micro_batch_refuses_non_integers(make_loss, value):
    with pytest.raises(TypeError, match=r"micro_batch must be an integer or None, got"):
        make_loss(_actor(), micro_batch=value)


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss], ids=["tm", "grpo"])
@pytest.mark.parametrize("value", [0, -3])
def test_micro_batch_refuses_non_positive_sizes(make_loss, value):
    with pytest.raises(ValueError, match=rf"micro_batch must be an integer >= 1, got {value}"):
        make_loss(_actor(), micro_batch=value)


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss], ids=["tm", "grpo"])
def test_micro_batch_accepts_numpy_integers(make_loss):
    assert make_loss(_actor(), micro_batch=np.int64(3)).micro_batch == 3


def _total(out):
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def _reference_kwargs(actor):
    reference = copy.deepcopy(actor)
    with torch.no_grad():
        for p in reference.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    return {"reference_actor": reference, "kl_to_ref_coeff": 0.5}


_LOSS_CLASSES = pytest.mark.parametrize("loss_class", [TrajectoryMatchingLoss, FlowGRPOLoss], ids=["tm", "grpo"])


@_LOSS_CLASSES
@pytest.mark.parametrize("micro_batch", [None, 5], ids=["one-pass", "micro"])
def test_second_backward_raises_like_an_ordinary_graph(loss_class, micro_batch):
    actor = _actor()
    td = _groups(actor)
    total = _total(loss_class(actor, micro_batch=micro_batch, **_reference_kwargs(actor))(td))
    total.backward()
    first = _grads(actor)
    with pytest.raises(RuntimeError, match=r"backward through the .*a second time.*retain_graph"):
        total.backward()
    for g, want in zip(_grads(actor), first):  # nothing was added
        torch.testing.assert_close(g, want, atol=0, rtol=0)


@_LOSS_CLASSES
def test_micro_batch_with_retain_graph_accumulates_like_one_pass(loss_class):
    actor = _actor()
    td = _groups(actor)
    grads = {}
    for micro_batch in (None, 5):
        actor.zero_grad()
        total = _total(loss_class(actor, micro_batch=micro_batch, **_reference_kwargs(actor))(td))
        total.backward(retain_graph=True)
        total.backward()
        grads[micro_batch] = _grads(actor)
    for g, want in zip(grads[5], grads[None]):
        torch.testing.assert_close(g, want, atol=1e-6, rtol=1e-5)


@_LOSS_CLASSES
def test_micro_batch_terms_can_be_differentiated_separately(loss_class):
    actor = _actor()
    td = _groups(actor)
    joint = loss_class(actor, micro_batch=5, **_reference_kwargs(actor))(td)
    _total(joint).backward()
    expected = _grads(actor)
    actor.zero_grad()
    out = loss_class(actor, micro_batch=5, **_reference_kwargs(actor))(td)
    out["loss_tm" if "loss_tm" in out.keys() else "loss_objective"].backward()
    out["loss_kl_to_ref"].backward()
    for g, want in zip(_grads(actor), expected):
        torch.testing.assert_close(g, want, atol=1e-6, rtol=1e-5)


# ----------------------------------------------------------------------------- deterministic sampling


def _identical_trajectories(actor, num_groups=3, group_size=4, steps=2):
    """What a policy in deterministic mode collects: K copies of one trajectory per group."""
    td = _groups(actor, num_groups, group_size, steps)
    transitions = td["transitions"].reshape(num_groups, group_size, steps)
    copies = transitions[:, torch.zeros(group_size, dtype=torch.long)]
    td["transitions"] = copies.reshape(num_groups, group_size * steps)
    td[REWARD] = torch.arange(num_groups, dtype=torch.float32).unsqueeze(-1).expand(num_groups, group_size).clone()
    return td


def _user_warnings(record):
    return [w for w in record if issubclass(w.category, UserWarning) and "identical" in str(w.message)]


@pytest.mark.parametrize(
    "make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss, lambda actor: TrajectoryMatchingLoss(actor, micro_batch=3),
                  lambda actor: FlowGRPOLoss(actor, micro_batch=3)],
    ids=["tm", "grpo", "tm-micro", "grpo-micro"],
)
def test_identical_trajectories_warn_once_per_loss(make_loss):
    actor = _actor()
    loss = make_loss(actor)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")  # count every call: the once-only is the loss's own
        values = [_loss_value(loss, _identical_trajectories(actor, num_groups=3 + seed)) for seed in (0, 1)]
    found = _user_warnings(record)
    assert len(found) == 1
    message = str(found[0].message)
    assert "deterministic exploration mode" in message and "ExplorationType.RANDOM" in message
    assert [value.item() for value in values] == [0.0, 0.0]


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss])
def test_normal_and_constant_reward_batches_do_not_warn(make_loss):
    actor = _actor()
    loss = make_loss(actor)
    constant = _groups(actor, seed=1)
    constant[REWARD].fill_(1.0)  # uninformative, but the trajectories differ
    partly = _identical_trajectories(actor)
    partly[REWARD][0] = torch.tensor([0.0, 1.0, 2.0, 3.0])  # one informative group
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        loss(_groups(actor))
        loss(constant)
        loss(partly)
    assert _user_warnings(record) == []


def test_indistinguishable_groups_against_a_direct_definition():
    rewards = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0]])
    scores = torch.tensor([[-1e3, -1e3, -1e3], [-2.0, -2.1, -2.0], [-5.0, -5.0, -5.0]])
    assert F.indistinguishable_groups(scores, rewards).tolist() == [True, False, False]
    # The losses pass the mask they computed once instead of the rewards.
    informative = F.informative_groups(rewards)
    assert F.indistinguishable_groups(scores, None, informative=informative).tolist() == [True, False, False]


# ----------------------------------------------------------------------------- schedulable coefficients


def test_scheduled_negative_beta_is_refused():
    actor = _actor()
    loss = TrajectoryMatchingLoss(actor)
    loss.beta = -1.0
    with pytest.raises(ValueError, match=r"beta must be a finite number >= 0, got -1.0"):
        loss(_groups(actor))
