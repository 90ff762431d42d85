"""FlowGRPOLoss(kl_target=...): PPO's adaptive KL coefficient, applied once per collected batch.

The measured KL is controlled exactly by writing the cached reference log-densities
(``s_old - s_ref`` is then a known constant per trajectory), so each case of the rule is
checked against its hand-computed factor.
"""

import copy
import math

import pytest
import torch
from conftest import gaussian_groups, make_gaussian_actor
from tensordict import TensorDict
from torch import nn

from torchrl_tmpo import FlowGRPOLoss
from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.trainers import train_step

STEPS = 3  # transitions per trajectory in gaussian_groups, each of weight 1
TARGET = 0.3


def _loss(**kwargs):
    actor = make_gaussian_actor()
    kwargs = {"kl_target": TARGET, "kl_in_reward_coeff": 0.4, **kwargs}
    return actor, FlowGRPOLoss(actor, reference_actor=copy.deepcopy(actor), **kwargs)


def _batch_with_kl(actor, kl, seed=0):
    """A batch whose every trajectory has ``s_old - s_ref = kl`` (through its cached reference log-densities)."""
    td = gaussian_groups(actor, steps=STEPS, seed=seed)
    td["transitions", "reference_log_prob"] = td["transitions", "log_prob"] - kl / STEPS
    return td


@pytest.mark.parametrize("forwards", [1, 4])
@pytest.mark.parametrize(
    ("ratio", "factor"),
    [(3.0, 2.0), (1.55, 2.0), (1.45, 1.0), (1.0, 1.0), (0.7, 1.0), (0.64, 0.5), (0.1, 0.5)],
)
def test_the_rule_runs_once_per_batch_whatever_the_number_of_forwards(ratio, factor, forwards):
    actor, loss = _loss()
    td = _batch_with_kl(actor, ratio * TARGET)
    for _ in range(forwards):
        out = loss(td)
        assert out["kl_in_reward"].item() == pytest.approx(ratio * TARGET, rel=1e-5)
        assert out["kl_in_reward_coeff"].item() == pytest.approx(0.4)  # not updated per forward
    loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == pytest.approx(0.4 * factor, rel=1e-6)
    loss.after_batch()  # no forward since the last call: nothing to apply
    assert loss.kl_in_reward_coeff.item() == pytest.approx(0.4 * factor, rel=1e-6)
    assert out["kl_in_reward_coeff"].item() == pytest.approx(0.4)  # the output is not the live buffer


def test_the_rule_reads_the_mean_of_the_forwards_since_the_last_call():
    # 2.9 T then 0.5 T: their mean (1.7 T) is above the band: doubled once. Applied per
    # forward, the rule would have doubled and then halved it.
    actor, loss = _loss()
    loss(_batch_with_kl(actor, 2.9 * TARGET))
    loss(_batch_with_kl(actor, 0.5 * TARGET))
    loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == pytest.approx(0.8, rel=1e-6)


def test_only_training_forwards_are_measured():
    actor, loss = _loss()
    td = _batch_with_kl(actor, 10 * TARGET)
    with torch.no_grad():
        loss(td)
    loss.eval()
    loss(td)
    loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == pytest.approx(0.4)


def test_the_factors_are_configurable():
    actor, loss = _loss(kl_increment=3.0, kl_decrement=0.25)
    loss(_batch_with_kl(actor, 2 * TARGET))
    loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == pytest.approx(1.2, rel=1e-6)
    loss(_batch_with_kl(actor, 0.1 * TARGET))
    loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == pytest.approx(0.3, rel=1e-6)


def test_the_default_initial_coefficient_is_one_and_the_keys_are_listed():
    actor = make_gaussian_actor()
    loss = FlowGRPOLoss(actor, reference_actor=copy.deepcopy(actor), kl_target=TARGET)
    assert loss.kl_in_reward_coeff.item() == 1.0
    out = loss(_batch_with_kl(actor, TARGET))
    assert set(out.keys()) == set(loss.out_keys)
    assert {"kl_in_reward", "kl_in_reward_coeff"} <= set(out.keys())
    fixed = FlowGRPOLoss(actor, reference_actor=copy.deepcopy(actor), kl_in_reward_coeff=1.0)
    assert "kl_in_reward_coeff" not in fixed.out_keys
    fixed.after_batch()  # without kl_target: a no-op
    assert fixed.kl_in_reward_coeff.item() == 1.0


def test_the_controller_state_round_trips_through_state_dict():
    actor, loss = _loss()
    loss(_batch_with_kl(actor, 2 * TARGET))
    loss.after_batch()  # 0.8
    loss(_batch_with_kl(actor, 0.2 * TARGET))  # pending: measured, not yet applied
    loss(_batch_with_kl(actor, 0.4 * TARGET))
    state = loss.state_dict()
    assert {"kl_in_reward_coeff", "kl_in_reward_sum", "kl_in_reward_count"} <= set(state)
    other = make_gaussian_actor(seed=1)
    restored = FlowGRPOLoss(other, reference_actor=copy.deepcopy(other), kl_target=TARGET)
    restored.load_state_dict(state)
    assert restored.kl_in_reward_coeff.item() == pytest.approx(0.8)
    assert restored.kl_in_reward_count.item() == 2
    torch.testing.assert_close(restored.kl_in_reward_sum, loss.kl_in_reward_sum)
    restored.after_batch()
    loss.after_batch()
    assert restored.kl_in_reward_coeff.item() == loss.kl_in_reward_coeff.item() == pytest.approx(0.4)


# ----------------------------------------------------------------------------- train_step


@pytest.mark.parametrize("num_epochs", [1, 3])
def test_train_step_calls_after_batch_once_per_call(num_epochs):
    actor, loss = _loss()
    calls = []
    original = loss.after_batch
    loss.after_batch = lambda: calls.append(1) or original()
    optimizer = torch.optim.SGD(actor.parameters(), lr=0.0)  # keeps the measured KL fixed
    td = _batch_with_kl(actor, 2 * TARGET)
    train_step(loss, optimizer, td, num_epochs=num_epochs)
    assert len(calls) == 1
    assert loss.kl_in_reward_coeff.item() == pytest.approx(0.8, rel=1e-6)  # doubled once, not num_epochs times
    train_step(loss, optimizer, td, num_epochs=num_epochs)
    assert len(calls) == 2
    assert loss.kl_in_reward_coeff.item() == pytest.approx(1.6, rel=1e-6)


def test_train_step_trains_a_module_without_after_batch():
    class SquareLoss(nn.Module):
        def __init__(self):
            super().__init__()
            self.weight = nn.Parameter(torch.tensor(1.0))

        def forward(self, batch):
            return TensorDict({"loss_square": self.weight**2}, [])

    module = SquareLoss()
    train_step(module, torch.optim.SGD(module.parameters(), lr=0.25), TensorDict({}, []), num_epochs=2)
    assert module.weight.item() == pytest.approx(0.25)  # 1 -> 0.5 -> 0.25


# ----------------------------------------------------------------------------- behaviour


def _kl_run(kl_target, iterations=15):
    """Reward maximization (push x[0] up) anchored by the KL in the reward, starting at 0.1 (too weak)."""
    actor = make_gaussian_actor()
    loss = FlowGRPOLoss(actor, reference_actor=copy.deepcopy(actor), kl_in_reward_coeff=0.1, kl_target=kl_target)
    collector = IndependentGroupCollector(actor, lambda x: x[..., 0], 4, 8, contexts=torch.zeros(4, 3),
                                          generator=torch.Generator().manual_seed(0), total_iterations=iterations,
                                          sample_kwargs={"num_steps": STEPS})
    optimizer = torch.optim.Adam(actor.parameters(), lr=0.02)
    kls = [train_step(loss, optimizer, batch, num_epochs=2)["kl_in_reward"].item() for batch in collector]
    return sum(kls[-3:]) / 3, loss.kl_in_reward_coeff.item()


def test_the_adaptive_coefficient_brings_the_kl_to_the_reference_near_its_target():
    target = 1.0
    fixed_kl, fixed_coeff = _kl_run(None)
    adaptive_kl, adaptive_coeff = _kl_run(target)
    assert fixed_coeff == pytest.approx(0.1)
    assert fixed_kl > 10 * target  # too weak an anchor: the policy drifts far from the reference
    assert adaptive_coeff > 1.0  # raised from 0.1
    assert abs(adaptive_kl - target) < 0.25 * abs(fixed_kl - target)


# ----------------------------------------------------------------------------- bad settings


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kl_target": 0.1}, r"kl_target adapts kl_in_reward_coeff.*but reference_actor is None"),
        ({"kl_target": 0.1, "reference": True, "kl_to_ref_coeff": 0.5},
         r"kl_target adapts kl_in_reward_coeff \(the KL folded into the reward\), not kl_to_ref_coeff"),
        ({"kl_target": 0.0, "reference": True}, r"kl_target must be a finite number > 0, got 0.0"),
        ({"kl_target": -1.0, "reference": True}, r"kl_target must be a finite number > 0, got -1.0"),
        ({"kl_target": math.inf, "reference": True}, r"kl_target must be a finite number"),
        ({"kl_target": 0.1, "reference": True, "kl_in_reward_coeff": 0.0},
         r"kl_in_reward_coeff must be a finite number > 0, got 0.0"),
        ({"kl_target": 0.1, "reference": True, "kl_increment": 0.5}, r"kl_increment must be a finite number >= 1"),
        ({"kl_target": 0.1, "reference": True, "kl_decrement": 0.0}, r"kl_decrement must be a finite number in \(0, 1\]"),
        ({"kl_target": 0.1, "reference": True, "kl_decrement": 2.0}, r"kl_decrement must be a finite number in \[0, 1\]"),
    ],
)
def test_bad_settings_are_refused(kwargs, message):
    actor = make_gaussian_actor()
    if kwargs.pop("reference", False):
        kwargs["reference_actor"] = copy.deepcopy(actor)
    with pytest.raises(ValueError, match=message):
        FlowGRPOLoss(actor, **kwargs)


def test_kl_target_with_both_anchors_adapts_only_the_reward_one():
    actor = make_gaussian_actor()
    loss = FlowGRPOLoss(actor, reference_actor=copy.deepcopy(actor), kl_to_ref_coeff=0.5, kl_in_reward_coeff=0.4,
                        kl_target=TARGET)
    loss(_batch_with_kl(actor, 3 * TARGET))
    loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == pytest.approx(0.8)
    assert loss.kl_to_ref_coeff.item() == 0.5


def test_a_target_that_cannot_be_reached_stops_the_coefficient_at_its_bound_instead_of_overflowing():
    import copy

    from torchrl_tmpo import FlowGRPOLoss
    from torchrl_tmpo.objectives.flow_grpo import ADAPTIVE_KL_COEFF_BOUNDS
    from torchrl_tmpo.toys import GaussianStepActor

    actor = GaussianStepActor(event_dim=2)
    loss = FlowGRPOLoss(actor, reference_actor=copy.deepcopy(actor), kl_target=0.01, kl_in_reward_coeff=1.0)
    for _ in range(200):  # 2^200 overflows float32: the measured KL stays far above the target
        loss.kl_in_reward_sum.fill_(5.0), loss.kl_in_reward_count.fill_(1)
        loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == ADAPTIVE_KL_COEFF_BOUNDS[1]
    for _ in range(200):
        loss.kl_in_reward_sum.fill_(0.0), loss.kl_in_reward_count.fill_(1)
        loss.after_batch()
    assert loss.kl_in_reward_coeff.item() == pytest.approx(ADAPTIVE_KL_COEFF_BOUNDS[0])
