"""method_loss: a method setting's loss class and hyperparameters, its frozen reference, clear errors."""

import importlib
import sys
from pathlib import Path

import pytest
import torch
from conftest import make_chunk_policy

from torchrl_tmpo import FlowGRPOLoss, TrajectoryBalanceLoss, TrajectoryMatchingLoss
from torchrl_tmpo.objectives.trajectory_matching import RECOMMENDED_BETA
from torchrl_tmpo.experiments import method_loss, method_replay_buffer
from torchrl_tmpo.experiments.strategy_coverage import SCRIPT_SETTING_KEYS

ROOT = Path(__file__).resolve().parents[1]


def _value(attribute):
    """A loss attribute as plain data (the coefficients are registered as tensor buffers)."""
    return attribute.item() if isinstance(attribute, torch.Tensor) else attribute


# setting -> (class, attributes read back from the module; "anchored": whether it holds a reference)
SETTINGS = [
    ({"loss": "reward_max"},
     FlowGRPOLoss, {"clip_epsilon": 0.2, "kl_to_ref_coeff": None, "kl_in_reward_coeff": None, "anchored": False}),
    ({"loss": "reward_max", "kl_to_ref_coeff": 10.0},
     FlowGRPOLoss, {"kl_to_ref_coeff": 10.0, "kl_in_reward_coeff": None, "anchored": True}),
    ({"loss": "reward_max", "kl_in_reward_coeff": 0.25, "loss_kwargs": {"clip_epsilon": 0.1}},
     FlowGRPOLoss, {"clip_epsilon": 0.1, "kl_to_ref_coeff": None, "kl_in_reward_coeff": 0.25, "anchored": True}),
    ({"loss": "tmpo", "beta": 1.0, "standardize": True},
     TrajectoryMatchingLoss, {"beta": 1.0, "standardize_rewards": True, "target": "paper", "kl_to_ref_coeff": None,
                              "anchored": False}),
    ({"loss": "tmpo", "beta": 10.0, "standardize": False, "target": "anchored"},
     TrajectoryMatchingLoss, {"beta": 10.0, "standardize_rewards": False, "target": "anchored",
                              "kl_to_ref_coeff": None, "anchored": True}),
    ({"loss": "tmpo", "beta": 2.0, "standardize": True, "kl_to_ref_coeff": 0.5,
      "loss_kwargs": {"score_reduction": "mean"}},
     TrajectoryMatchingLoss, {"beta": 2.0, "target": "paper", "kl_to_ref_coeff": 0.5, "score_reduction": "mean",
                              "anchored": True}),
    ({"loss": "tmpo_recommended"},
     TrajectoryMatchingLoss, {"beta": RECOMMENDED_BETA, "standardize_rewards": False, "target": "anchored",
                              "kl_to_ref_coeff": None, "anchored": True}),
    ({"loss": "tmpo_recommended", "beta": 3.0, "loss_kwargs": {"micro_batch": 2}},
     TrajectoryMatchingLoss, {"beta": 3.0, "target": "anchored", "micro_batch": 2, "anchored": True}),
    ({"loss": "tmpo_recommended", "kl_budget": 0.03, "trust_region": 0.01, "loss_kwargs": {"kl_budget_scope": "batch"}},
     TrajectoryMatchingLoss, {"kl_budget": 0.03, "kl_budget_scope": "batch", "trust_region": 0.01,
                              "target": "anchored", "anchored": True}),
    ({"loss": "reward_max", "kl_target": 0.5},
     FlowGRPOLoss, {"kl_target": 0.5, "kl_in_reward_coeff": 1.0, "kl_to_ref_coeff": None, "anchored": True}),
    ({"loss": "reward_max", "trust_region": 0.02},
     FlowGRPOLoss, {"trust_region": 0.02, "anchored": False}),
    ({"loss": "trajectory_balance"},
     TrajectoryBalanceLoss, {"beta": 1.0, "kl_budget": None, "anchored": True}),
    ({"loss": "trajectory_balance", "kl_budget": 0.1, "trust_region": 0.05},
     TrajectoryBalanceLoss, {"kl_budget": 0.1, "trust_region": 0.05, "anchored": True}),
]


@pytest.mark.parametrize(("setting", "cls", "expected"), SETTINGS, ids=[str(s) for s, _, _ in SETTINGS])
def test_each_setting_builds_its_loss_with_the_hyperparameters_asked_for(setting, cls, expected):
    policy = make_chunk_policy(2, 2)
    loss = method_loss(setting, policy)
    assert type(loss) is cls and loss.actor_network is policy
    expected = dict(expected)
    assert (loss.reference_actor is not None) == expected.pop("anchored")
    for name, value in expected.items():
        if value is None:
            assert getattr(loss, name) is None, name
        else:
            assert _value(getattr(loss, name)) == pytest.approx(value), name


def test_the_reference_is_a_frozen_copy_of_the_policy_as_it_was_at_the_call():
    policy = make_chunk_policy(2, 2)
    loss = method_loss({"loss": "tmpo", "beta": 1.0, "standardize": False, "target": "anchored"}, policy)
    reference = loss.reference_actor
    pairs = list(zip(policy.parameters(), reference.parameters(), strict=True))
    assert pairs and all(torch.equal(p, r) and p is not r for p, r in pairs)
    assert all(not r.requires_grad for r in reference.parameters())
    assert all(p.requires_grad for p in policy.parameters())  # only the copy is frozen
    with torch.no_grad():  # training the policy leaves the reference where the setting anchored it
        next(policy.parameters()).add_(1.0)
    assert not torch.equal(next(policy.parameters()), next(reference.parameters()))
    # The optimizer's parameters are the policy's, never the reference's.
    assert {id(p) for p in loss.parameters()} == {id(p) for p in policy.parameters()}


def test_a_given_reference_is_the_one_anchored_to_and_an_unanchored_setting_makes_none():
    policy, other = make_chunk_policy(2, 2), make_chunk_policy(2, 2, seed=1)
    anchored = method_loss({"loss": "reward_max", "kl_to_ref_coeff": 1.0}, policy, other)
    assert anchored.reference_actor is other and not any(p.requires_grad for p in other.parameters())
    assert method_loss({"loss": "reward_max"}, policy, make_chunk_policy(2, 2, seed=2)).reference_actor is None


@pytest.mark.parametrize(("setting", "named"), [
    ({}, ["no 'loss' key", "'reward_max'", "'tmpo'", "'tmpo_recommended'"]),
    ({"loss": "ppo"}, ["unknown loss 'ppo'", "'tmpo_recommended'"]),
    ({"loss": ["tmpo"]}, ["unknown loss ['tmpo']"]),
    ({"loss": "tmpo", "standardize": True}, ["needs setting key(s) ['beta']", "'loss'", "'standardize'"]),
    ({"loss": "tmpo", "beta": 1.0}, ["needs setting key(s) ['standardize']"]),
    ({"loss": "reward_max", "kl_to_ref_coef": 1.0}, ["unknown setting key 'kl_to_ref_coef'", "'kl_to_ref_coeff'"]),
    ({"loss": "reward_max", "kernel": "flow_sde"}, ["unknown setting key 'kernel'"]),
    ({"loss": "tmpo_recommended", "standardize": False},
     ["'standardize' does not apply to loss 'tmpo_recommended'", "'loss_kwargs'"]),
    ({"loss": "tmpo", "beta": 1.0, "standardize": True, "kl_in_reward_coeff": 0.1},
     ["'kl_in_reward_coeff' does not apply to loss 'tmpo'"]),
    ({"loss": "tmpo", "beta": 1.0, "standardize": True, "loss_kwargs": {"beta": 2.0}}, ["repeats ['beta']"]),
    ({"loss": "reward_max", "loss_kwargs": {"reference_actor": None}}, ["repeats ['reference_actor']"]),
])
def test_bad_settings_are_refused_naming_the_key_and_the_known_values(setting, named):
    with pytest.raises(ValueError) as error:
        method_loss(setting, make_chunk_policy(2, 2))
    for text in named:
        assert text in str(error.value)


def test_a_setting_or_loss_kwargs_that_is_not_a_dict_is_a_type_error():
    with pytest.raises(TypeError, match="'loss_kwargs' must be a dict.* got 3"):
        method_loss({"loss": "reward_max", "loss_kwargs": 3}, make_chunk_policy(2, 2))
    with pytest.raises(TypeError, match="got list"):
        method_loss(["reward_max"], make_chunk_policy(2, 2))


def test_script_keys_are_accepted_and_left_alone_and_bad_values_reach_the_constructor():
    policy = make_chunk_policy(2, 2)
    loss = method_loss({"loss": "reward_max", "kernel": "flow_noise", "num_epochs": 4}, policy,
                       script_keys=("kernel", "num_epochs"))
    assert type(loss) is FlowGRPOLoss and loss.reference_actor is None
    with pytest.raises(ValueError, match="kl_in_reward_coeff"):
        method_loss({"loss": "reward_max", "kl_in_reward_coeff": -1.0}, policy)
    with pytest.raises(ValueError, match="target"):
        method_loss({"loss": "tmpo", "beta": 1.0, "standardize": True, "target": "nearest"}, policy)


def _example(name: str):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(ROOT / "examples"))


def test_every_method_of_the_examples_and_the_frontier_grid_builds():
    """The key check must accept every setting the scripts ship with (a refusal would break a run)."""
    wall_detour, dual_target, frontier = _example("wall_detour"), _example("dual_target"), _example("frontier")
    settings = [(s, SCRIPT_SETTING_KEYS) for s in wall_detour.METHODS.values()]
    settings += [(s, SCRIPT_SETTING_KEYS) for s in dual_target.METHODS.values()]
    grid = frontier.grid("wall_detour", quick=False)
    settings += [(entry["setting"], SCRIPT_SETTING_KEYS) for entry in grid.values()]
    chosen = next(entry["setting"] for entry in grid.values() if entry["family"] == "matching_anchored")
    settings += [(entry["setting"], SCRIPT_SETTING_KEYS)
                 for entry in frontier.group_size_settings("wall_detour", chosen).values()]
    for setting, script_keys in settings:
        assert isinstance(method_loss(setting, make_chunk_policy(2, 2), script_keys=script_keys),
                          (FlowGRPOLoss, TrajectoryMatchingLoss, TrajectoryBalanceLoss))


def test_a_replay_setting_builds_the_buffer_it_asks_for_and_refuses_other_keys():
    buffer = method_replay_buffer({"loss": "trajectory_balance", "replay": {"capacity": 16, "groups": 4}}, seed=0)
    assert buffer.batch_size == 4 and buffer._storage.max_size == 16 and len(buffer) == 0
    assert method_replay_buffer({"loss": "trajectory_balance"}, seed=0) is None
    with pytest.raises(ValueError, match="'replay' must be a dict with the keys"):
        method_replay_buffer({"loss": "trajectory_balance", "replay": {"capacity": 16}}, seed=0)
