"""Both losses inside torchrl.trainers.Trainer (loss and optimizer hooks) and with TorchRL's replay-buffer samplers."""

import copy
import functools
import warnings

import gymnasium
import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.data import (
    LazyTensorStorage,
    PrioritizedSampler,
    RandomSampler,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
)
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
from torchrl.trainers import ReplayBufferTrainer, Trainer

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.envs import GymnasiumGroupEnv
from torchrl_tmpo.modules import DistributionActor

GROUPS, SLOTS, STEPS, BATCHES = 4, 4, 5, 3
pytestmark = pytest.mark.filterwarnings("ignore:The .* hook stage will be replaced:FutureWarning")

LOSSES = {
    "tm": lambda policy: TrajectoryMatchingLoss(policy),
    "tm-anchored-kl": lambda policy: TrajectoryMatchingLoss(
        policy, target="anchored", reference_actor=DistributionActor(copy.deepcopy(policy.actor)), kl_to_ref_coeff=0.1),
    "grpo": lambda policy: FlowGRPOLoss(policy),
}


def _actor(seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(MLP(in_features=3, out_features=2, num_cells=[16]), NormalParamExtractor())
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=TanhNormal, return_log_prob=True)


def _collector(actor, batches=BATCHES):
    env = GymnasiumGroupEnv(functools.partial(gymnasium.make, "Pendulum-v1"), GROUPS * SLOTS)
    return GroupedCollector(env, actor, groups_per_batch=GROUPS, group_size=SLOTS, max_steps=STEPS,
                            total_groups=GROUPS * batches)


def _trainer(collector, loss_fn, optimizer, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # TorchRL's own OptimizerHook deprecation notice
        return Trainer(collector=collector, total_frames=collector.total_frames, frame_skip=1, loss_module=loss_fn,
                       optimizer=optimizer, progress_bar=False, **kwargs)


def _loss_sum(losses):
    return sum(value for key, value in losses.items() if key.startswith("loss"))


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_the_trainer_makes_the_manual_loops_updates(name):
    """Trainer's loss and optimizer hooks give the parameters of the plain loop on the same batches."""
    parameters = []
    for use_trainer in (True, False):
        actor = _actor()
        loss_fn = LOSSES[name](DistributionActor(actor))
        optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-2)
        collector = _collector(actor)
        torch.manual_seed(1)  # the actor's sampling noise
        if use_trainer:
            trainer = _trainer(collector, loss_fn, optimizer, optim_steps_per_batch=2)
            trainer.train()
            assert trainer.collected_frames == GROUPS * BATCHES  # TorchRL counts groups as frames here
            assert trainer._optim_count == 2 * BATCHES
        else:
            for batch in collector:
                for _ in range(2):
                    loss = _loss_sum(loss_fn(batch))
                    loss.backward()
                    optimizer.step()
                    optimizer.zero_grad()
        parameters.append([p.detach().clone() for p in actor.parameters()])
    initial = list(_actor().parameters())
    assert any(not torch.equal(p, q) for p, q in zip(parameters[0], initial))  # it trained
    for with_trainer, by_hand in zip(*parameters):
        torch.testing.assert_close(with_trainer, by_hand)


SAMPLERS = {
    "random": lambda: RandomSampler(),
    "without_replacement": lambda: SamplerWithoutReplacement(),
    "prioritized": lambda: PrioritizedSampler(max_capacity=GROUPS * BATCHES, alpha=0.7, beta=0.5),
}


def _prioritized_sampler_available() -> bool:
    try:  # its segment trees are a compiled extension, absent from some torchrl builds
        SAMPLERS["prioritized"]()
    except RuntimeError:
        return False
    return True


@pytest.mark.parametrize("sampler", sorted(SAMPLERS))
@pytest.mark.parametrize("name", sorted(LOSSES))
def test_replay_buffer_samples_of_groups_give_the_loss_of_those_groups(name, sampler):
    """With ReplayBufferTrainer, each sampled sub-batch scores as the collected groups it holds."""
    if sampler == "prioritized" and not _prioritized_sampler_available():
        pytest.skip("this torchrl build has no PrioritizedSampler (SumSegmentTreeFp32 is not compiled)")
    actor = _actor()
    loss_fn = LOSSES[name](DistributionActor(actor))
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-2)
    collector = _collector(actor)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(GROUPS * BATCHES), sampler=SAMPLERS[sampler](),
                                    batch_size=2)
    trainer = _trainer(collector, loss_fn, optimizer, optim_steps_per_batch=2)
    collected, checked = [], []
    trainer.register_op("batch_process", lambda batch: collected.append(batch.clone()))
    ReplayBufferTrainer(buffer, batch_size=2).register(trainer)

    def compare_with_the_collected_groups(sub_batch, losses):
        index = sub_batch["index"]
        groups = torch.cat(collected)[index]
        groups["transitions"] = groups["transitions"].exclude("reference_log_prob")  # recomputed, not cached
        with torch.no_grad():
            expected = loss_fn(groups)
        assert sub_batch.batch_size == (2,)
        for key in losses.keys():  # a TensorDict iterates over its batch, not its keys
            if key.startswith("loss"):
                torch.testing.assert_close(losses[key].detach(), expected[key])
        checked.append(index)
        return losses

    trainer.register_op("process_loss", compare_with_the_collected_groups)
    trainer.train()
    assert len(checked) == 2 * BATCHES
    assert torch.isfinite(torch.stack([torch.as_tensor(v) for v in trainer._log_dict["optim_steps"]])).all()
