"""digit_flow_policy: the T2I digits policy rebuilt from plain data, through save_policy / load_policy."""

import json

import pytest
import torch
from safetensors.torch import load_file

from torchrl_tmpo.modules import FlowSampler, lora_parameters
from torchrl_tmpo.rewards import DIGIT_IMAGE_SHAPE
from torchrl_tmpo.experiments.t2i_digits import (
    DIGIT_POLICY_BUILDER,
    DIGIT_VELOCITY_MODELS,
    digit_flow_policy,
    digit_velocity,
    save_lora_adapter,
)
from torchrl_tmpo.trainers import load_policy, save_policy

CONFIGS = [
    {"model": "mlp", "num_steps": 3, "noise_level": 0.7, "lora_rank": None},
    {"model": "flux-tiny", "num_steps": 3, "noise_level": 0.5, "lora_rank": None},
    {"model": "flux-tiny", "num_steps": 2, "noise_level": 0.7, "lora_rank": 2},
    {"model": "sd3-tiny", "num_steps": 2, "noise_level": 0.7, "lora_rank": 3},
]


def _trained(config: dict) -> FlowSampler:
    """A policy moved away from its initialization (LoRA: its adapters only, lora_B starts at 0)."""
    torch.manual_seed(0)
    policy = digit_flow_policy(**config)
    moved = lora_parameters(policy) if config["lora_rank"] else list(policy.parameters())
    with torch.no_grad():
        for parameter in moved:
            parameter.add_(0.05 * torch.randn_like(parameter))
    return policy


def _samples(policy, seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    images, transitions = policy.sample(torch.arange(10), generator=torch.Generator().manual_seed(seed))
    return images, transitions["log_prob"]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c['model']}-lora{c['lora_rank']}")
def test_save_and_load_policy_round_trip_samples_bit_for_bit(tmp_path, config):
    if config["model"] != "mlp":
        pytest.importorskip("diffusers")
    if config["lora_rank"]:
        pytest.importorskip("peft")
    policy = _trained(config)
    save_policy(tmp_path / "policy", policy, builder=DIGIT_POLICY_BUILDER, config=config, metadata={"seed": 0})
    torch.manual_seed(123)  # the rebuilt module's initialization differs: the saved weights must replace it all
    loaded = load_policy(tmp_path / "policy")
    assert isinstance(loaded, FlowSampler) and loaded.num_steps == config["num_steps"]
    assert loaded.saved_metadata == {"seed": 0}
    assert len(lora_parameters(loaded)) == len(lora_parameters(policy))
    images, log_prob = _samples(loaded)
    expected_images, expected_log_prob = _samples(policy)
    assert images.shape == (10, *DIGIT_IMAGE_SHAPE) and torch.isfinite(images).all()
    assert torch.equal(images, expected_images) and torch.equal(log_prob, expected_log_prob)


def test_the_lora_adapter_is_saved_in_peft_format_and_reloads_into_the_base_model(tmp_path):
    pytest.importorskip("diffusers")
    peft = pytest.importorskip("peft")
    config = CONFIGS[2]
    policy = _trained(config)
    folder = save_lora_adapter(policy, tmp_path / "adapter")
    assert sorted(path.name for path in folder.iterdir()) == ["adapter_config.json", "adapter_model.safetensors"]
    saved = json.loads((folder / "adapter_config.json").read_text())
    assert saved["r"] == 2 and saved["peft_type"] == "LORA"
    weights = load_file(folder / "adapter_model.safetensors")
    assert weights and all("lora_" in name for name in weights)
    # The base model (same weights, a fresh adapter) with peft's own loader samples as the trained policy.
    torch.manual_seed(1)
    fresh = digit_flow_policy(**config)
    base = {name: value for name, value in policy.state_dict().items() if "lora_" not in name}
    fresh.load_state_dict(base, strict=False)
    transformer = fresh.velocity_net.transformer
    result = peft.set_peft_model_state_dict(transformer, weights, adapter_name="default")
    assert not result.unexpected_keys
    assert torch.equal(_samples(fresh)[0], _samples(policy)[0])


def test_bad_arguments_are_refused_naming_them():
    with pytest.raises(ValueError, match="'flux'"):
        digit_flow_policy("flux")
    with pytest.raises(ValueError, match="lora_rank"):
        digit_flow_policy("mlp", lora_rank=2)
    with pytest.raises(ValueError, match="num_steps"):
        digit_flow_policy("mlp", num_steps=0)
    with pytest.raises(ValueError, match="reduction"):
        digit_flow_policy("mlp", reduction="max")
    with pytest.raises(ValueError, match="DiffusersVelocity"):
        save_lora_adapter(digit_flow_policy("mlp"), "unused")
    assert set(DIGIT_VELOCITY_MODELS) == {"flux-tiny", "sd3-tiny", "mlp"}


def test_digit_velocity_draws_its_initialization_from_the_global_generator():
    torch.manual_seed(5)
    first = digit_velocity("mlp").state_dict()
    torch.manual_seed(5)
    second = digit_velocity("mlp").state_dict()
    assert all(torch.equal(first[name], second[name]) for name in first)
