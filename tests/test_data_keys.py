"""The data contract owns every key: a key renamed at the producer flows to the loss (issue 11)."""

import copy
import dataclasses
import re
from pathlib import Path

import pytest
import torch

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.collectors import FixedScheduler, IndependentGroupCollector, TreeCollector
from torchrl_tmpo.data import (
    CollectorKeys,
    DemonstrationKeys,
    MissingEntryError,
    TrajectoryGroupKeys,
    TransitionKeys,
    replace_keys,
)
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity, OutcomeDensityFlow
from torchrl_tmpo.objectives import FlowMatchingBCLoss
from torchrl_tmpo.toys import GaussianStepActor, HistogramPolicy

ROOT = Path(__file__).resolve().parents[1]

RENAMED_TRANSITIONS = TransitionKeys(x="state", x_next="next_state", t="time", t_next="next_time", step="grid_step",
                                     cond=("condition", "context"), log_prob="sample_log_prob",
                                     log_prob_reduction="sample_log_prob_reduction")
RENAMED_COLLECTOR = CollectorKeys(transitions="records", episode_reward=("trajectories", "reward"),
                                  path_index=("paths", "index"), path_weight=("paths", "weight"),
                                  sample=("trajectories", "final"), context="prompt", root_noise="noise",
                                  branch_levels="levels", nfe="model_calls")


def _sampler(keys=None):
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return FlowSampler(MLPVelocity(2, hidden=16, cond_dim=3), FlowSDE(0.7), event_shape=(2,), num_steps=4,
                           keys=keys)


def _collector(kind, sampler, keys=None):
    contexts = torch.arange(9.0).reshape(3, 3) / 9
    if kind == "tree":
        return TreeCollector(sampler, contexts, reward_fn=lambda x: x[..., 0], branch_factor=2,
                             scheduler=FixedScheduler([1, 2], 4), seed=0, keys=keys)
    return IndependentGroupCollector(sampler, lambda x: x[..., 0], group_size=4, contexts=contexts, seed=0, keys=keys)


def _losses(sampler):
    return [TrajectoryMatchingLoss(sampler, target="anchored", reference_actor=copy.deepcopy(sampler), beta=1.0),
            FlowGRPOLoss(sampler, clip_epsilon=0.2)]


def _value(out):
    return out["loss_tm"] if "loss_tm" in out.keys() else out["loss_objective"]


@pytest.mark.parametrize("kind", ["tree", "independent"])
def test_renamed_keys_flow_from_the_collector_to_both_losses(kind):
    default_sampler, renamed_sampler = _sampler(), _sampler(RENAMED_TRANSITIONS)
    default = next(iter(_collector(kind, default_sampler)))
    renamed = next(iter(_collector(kind, renamed_sampler, RENAMED_COLLECTOR)))
    # The same draws, written under the new names only.
    pairs = [(TrajectoryGroupKeys.transitions, RENAMED_COLLECTOR.transitions),
             (TrajectoryGroupKeys.episode_reward, RENAMED_COLLECTOR.episode_reward),
             (TrajectoryGroupKeys.path_index, RENAMED_COLLECTOR.path_index),
             (TrajectoryGroupKeys.path_weight, RENAMED_COLLECTOR.path_weight),
             (CollectorKeys.sample, RENAMED_COLLECTOR.sample), (CollectorKeys.context, RENAMED_COLLECTOR.context)]
    if kind == "tree":
        pairs += [(CollectorKeys.root_noise, "noise"), (CollectorKeys.branch_levels, "levels"),
                  (CollectorKeys.nfe, "model_calls")]
    for old, new in pairs:
        if isinstance(default.get(old), torch.Tensor):
            assert torch.equal(renamed.get(new), default.get(old)), new
        assert old not in renamed.keys(True), old
    records, expected = renamed.get("records"), default.get("transitions")
    for field in dataclasses.fields(TransitionKeys):
        old, new = getattr(TransitionKeys(), field.name), getattr(RENAMED_TRANSITIONS, field.name)
        assert torch.equal(records.get(new), expected.get(old)), new
        assert old not in records.keys(True), old
    # The renamed sampler rescores its own records.
    torch.testing.assert_close(renamed_sampler.log_prob(records), records.get("sample_log_prob"), atol=1e-5, rtol=0)
    for default_loss, renamed_loss in zip(_losses(default_sampler), _losses(renamed_sampler)):
        with pytest.raises(MissingEntryError, match="records"):  # unread until the loss is told
            renamed_loss(renamed)
        renamed_loss.set_keys(**dataclasses.asdict(TrajectoryGroupKeys.from_producers(RENAMED_TRANSITIONS,
                                                                                      RENAMED_COLLECTOR)))
        torch.testing.assert_close(_value(renamed_loss(renamed)), _value(default_loss(default)))


def test_a_renamed_recorded_log_prob_alone_needs_only_set_keys_sample_log_prob():
    sampler = _sampler().set_keys(log_prob="recorded_log_prob")
    td = next(iter(_collector("independent", sampler)))
    assert "recorded_log_prob" in td["transitions"].keys() and "log_prob" not in td["transitions"].keys()
    for loss in _losses(sampler):
        with pytest.raises(KeyError, match="log_prob"):
            loss(td)
        loss.set_keys(sample_log_prob="recorded_log_prob")
        assert torch.isfinite(_value(loss(td)))


def test_torchrl_names_of_the_recorded_log_prob_need_no_set_keys():
    # TorchRL's actors write action_log_prob (older versions sample_log_prob): read as a fallback.
    reference = None
    for name in ("log_prob", "sample_log_prob", "action_log_prob"):
        sampler = _sampler().set_keys(log_prob=name)
        td = next(iter(_collector("independent", sampler)))
        values = [_value(loss(td)) for loss in _losses(sampler)]
        if reference is None:
            reference = values
        for value, expected in zip(values, reference):
            torch.testing.assert_close(value, expected)


def test_default_keys_are_unchanged():
    assert dataclasses.asdict(TransitionKeys()) == {
        "x": "x", "x_next": "x_next", "t": "t", "t_next": "t_next", "step": "step", "cond": "cond",
        "log_prob": "log_prob", "log_prob_reduction": "log_prob_reduction"}
    assert dataclasses.asdict(TrajectoryGroupKeys()) == {
        "transitions": "transitions", "sample_log_prob": "log_prob", "sample_log_prob_reduction": "log_prob_reduction",
        "episode_reward": ("trajectories", "episode_reward"), "path_index": ("trajectories", "path_index"),
        "path_weight": ("trajectories", "path_weight"), "group_id": "group_id"}
    assert TrajectoryGroupKeys.from_producers() == TrajectoryGroupKeys()
    td = next(iter(_collector("tree", _sampler())))
    assert {"transitions", "root_noise", "branch_levels", "nfe", "context"} <= set(td.keys())
    assert set(td["trajectories"].keys()) == {"episode_reward", "path_index", "path_weight", "sample"}
    assert set(td["transitions"].keys()) == set(dataclasses.asdict(TransitionKeys()).values())
    assert FlowMatchingBCLoss(MLPVelocity(2)).tensor_keys.sample == DemonstrationKeys.sample == "x"


def test_every_producer_takes_the_keys():
    renamed = TransitionKeys(x_next="outcome", log_prob="lp", log_prob_reduction="lp_code", cond="c")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        flow = OutcomeDensityFlow(MLPVelocity(2, hidden=8), event_dim=2, num_steps=4, keys=renamed)
    _, transitions = flow.sample(batch_size=3)
    assert set(transitions.keys()) == {"outcome", "lp", "lp_code"}
    torch.testing.assert_close(flow.log_prob(transitions), transitions["lp"])
    histogram = HistogramPolicy(num_bins=4, keys=renamed)
    _, transitions = histogram.sample(batch_size=3)
    assert set(transitions.keys()) == {"outcome", "lp", "lp_code"}
    actor = GaussianStepActor(event_dim=2, keys=renamed)
    _, transitions = actor.sample(batch_size=3)
    assert set(transitions.keys()) == {"x", "t", "outcome", "lp", "lp_code"}
    torch.testing.assert_close(actor.log_prob(transitions), transitions["lp"])
    with pytest.raises(ValueError, match=r"TransitionKeys has no key \['logprob'\]"):
        _sampler().set_keys(logprob="lp")
    with pytest.raises(ValueError, match=r"CollectorKeys has no key \['reward'\]"):
        _collector("independent", _sampler()).set_keys(reward="r")
    assert replace_keys(CollectorKeys(), nfe="calls").nfe == "calls"


def _documented_keys() -> dict[str, str]:
    """``{field: default}`` from the key table of docs/architecture.md."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    section = text[text.index("## The trajectory-group TensorDict"):]
    section = section[: section.index("\n## ", 4)]
    rows = re.findall(r"^\| `(\w+)\.(\w+)` \| `([^`]*)`", section, flags=re.M)
    return {f"{owner}.{field}": default for owner, field, default in rows}


def test_the_architecture_table_documents_every_key_with_its_default():
    documented = _documented_keys()
    for keys in (TransitionKeys(), TrajectoryGroupKeys(), CollectorKeys(), DemonstrationKeys()):
        for field in dataclasses.fields(keys):
            name = f"{type(keys).__name__}.{field.name}"
            assert name in documented, name
            assert documented[name] == repr(getattr(keys, field.name)).replace("'", '"'), name


def test_renamed_grouped_collector_keys_flow_to_the_loss():
    """GroupedCollector writes under CollectorKeys: renamed entries reach a loss that reads them."""
    from conftest import make_chunk_policy

    from torchrl_tmpo.collectors import GroupedCollector
    from torchrl_tmpo.tasks import WallDetourEnv

    def batch(**renamed):
        collector = GroupedCollector(WallDetourEnv(4), make_chunk_policy(2, 2), groups_per_batch=2, group_size=2,
                                     max_steps=4, total_groups=2, record_keys=["success"])
        collector.set_keys(**renamed)
        out = next(iter(collector))
        collector.shutdown()
        return out

    default = batch()
    renamed = batch(episode_reward=("groups", "return"), path_weight=("groups", "weight"),
                    env_steps="steps_taken", steps="per_step", steps_valid="executed")
    assert torch.equal(renamed["groups", "return"], default["trajectories", "episode_reward"])
    assert torch.equal(renamed["groups", "weight"], default["trajectories", "path_weight"])
    assert torch.equal(renamed["steps_taken"], default["trajectories", "env_steps"])
    assert torch.equal(renamed["per_step", "executed"], default["steps", "valid"])
    assert ("trajectories", "episode_reward") not in renamed.keys(True)
    policy = make_chunk_policy(2, 2)
    loss = TrajectoryMatchingLoss(policy)
    with pytest.raises(KeyError, match="episode_reward"):
        loss(renamed)
    loss.set_keys(episode_reward=("groups", "return"), path_weight=("groups", "weight"))
    torch.testing.assert_close(loss(renamed)["loss_tm"], TrajectoryMatchingLoss(policy)(default)["loss_tm"])
