"""train_step / total_loss / script outputs: exact step counts, every loss term, atomic JSON."""

import argparse
import copy
import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.toys import GaussianStepActor
from torchrl_tmpo.experiments import script_config, write_json
from torchrl_tmpo.trainers import total_loss, train_step


def _loss_and_batch():
    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=2)
    loss = TrajectoryMatchingLoss(actor, reference_actor=copy.deepcopy(actor), kl_to_ref_coeff=0.5)
    collector = IndependentGroupCollector(actor, lambda x: x[..., 0], 3, 4, contexts=torch.randn(3, 2),
                                          sample_kwargs={"num_steps": 2})
    return actor, loss, next(iter(collector))


def test_total_loss_sums_exactly_the_loss_entries():
    losses = TensorDict({"loss_a": torch.tensor(1.0), "loss_b": torch.tensor(2.5), "kl": torch.tensor(7.0)}, [])
    assert total_loss(losses).item() == 3.5
    with pytest.raises(KeyError, match="no 'loss_\\*' entry.*kl"):
        total_loss(TensorDict({"kl": torch.tensor(1.0)}, []))


@pytest.mark.parametrize("num_epochs", [1, 3])
def test_train_step_takes_exactly_num_epochs_optimizer_steps(num_epochs):
    _, loss, batch = _loss_and_batch()
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.1)
    steps = []
    optimizer.register_step_post_hook(lambda *args: steps.append(1))
    train_step(loss, optimizer, batch, num_epochs=num_epochs)
    assert len(steps) == num_epochs


def test_train_step_follows_the_gradient_of_every_loss_term():
    actor, loss, batch = _loss_and_batch()
    reference_loss = copy.deepcopy(loss)
    out = reference_loss(batch)
    (out["loss_tm"] + out["loss_kl_to_ref"]).backward()
    expected = {name: param - 0.1 * param.grad for name, param in reference_loss.named_parameters()}
    result = train_step(loss, torch.optim.SGD(loss.parameters(), lr=0.1), batch)
    assert torch.isclose(result["loss"], out["loss_tm"] + out["loss_kl_to_ref"])
    for name, param in loss.named_parameters():
        torch.testing.assert_close(param, expected[name])


def test_train_step_clips_the_gradient_norm_and_reports_it_before_clipping():
    _, loss, batch = _loss_and_batch()
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.0)
    result = train_step(loss, optimizer, batch, max_grad_norm=1e-3)
    clipped = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in loss.parameters() if p.grad is not None]))
    assert clipped <= 1e-3 * (1 + 1e-4) and result["grad_norm"] > 1e-3


@pytest.mark.parametrize("arguments", [{"num_epochs": 0}, {"num_epochs": True}, {"num_epochs": 1.5},
                                       {"max_grad_norm": 0.0}, {"max_grad_norm": -1.0}])
def test_train_step_refuses_bad_arguments_by_name(arguments):
    _, loss, batch = _loss_and_batch()
    with pytest.raises(ValueError, match=next(iter(arguments))):
        train_step(loss, torch.optim.SGD(loss.parameters(), lr=0.1), batch, **arguments)


def test_script_config_drops_execution_arguments_and_write_json_is_atomic(tmp_path):
    args = argparse.Namespace(out=tmp_path, seed=3, resume=True, checkpoint_every=5, stop_after_checkpoints=None)
    assert script_config(args) == {"out": str(tmp_path), "seed": 3}
    path = write_json(tmp_path / "metrics.json", {"a": [1, 2]})
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    assert sorted(p.name for p in Path(tmp_path).iterdir()) == ["metrics.json"]


def test_modes_kept_counts_modes_at_or_above_the_threshold():
    from torchrl_tmpo.metrics import MODE_KEPT_THRESHOLD, modes_kept

    generator = torch.Generator().manual_seed(0)
    for _ in range(20):
        mass = torch.rand(5, generator=generator) * 0.2
        assert modes_kept(mass) == sum(float(m) >= MODE_KEPT_THRESHOLD for m in mass)
    assert modes_kept([0.08, 0.0799]) == 1
