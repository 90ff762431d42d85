"""save_policy / load_policy: weights in safetensors, the constructor as plain JSON, nothing unpickled."""

import json

import pytest
import torch
from safetensors.torch import load_file

from torchrl_tmpo.toys import GaussianStepActor
from torchrl_tmpo.trainers import load_policy, save_policy
from torchrl_tmpo.trainers.saved_policy import POLICY_FILE, WEIGHTS_FILE

BUILDER = "torchrl_tmpo.toys:GaussianStepActor"


def trained_actor() -> GaussianStepActor:
    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=3)
    with torch.no_grad():
        for parameter in actor.parameters():
            parameter.add_(torch.randn_like(parameter))  # away from the initialization a rebuild would give
    return actor


def test_round_trip_gives_the_same_weights_and_metadata(tmp_path):
    actor = trained_actor()
    save_policy(tmp_path / "run", actor, builder=BUILDER, config={"event_dim": 3}, metadata={"seed": 4, "reward": 0.5})
    loaded = load_policy(tmp_path / "run")
    assert type(loaded) is GaussianStepActor and not loaded.training
    assert loaded.saved_metadata == {"seed": 4, "reward": 0.5}
    original, restored = actor.state_dict(), loaded.state_dict()
    assert original.keys() == restored.keys()
    for name in original:
        assert torch.equal(original[name], restored[name]), name
    # The weights file is plain safetensors, readable without this library.
    assert set(load_file(tmp_path / "run" / WEIGHTS_FILE)) == set(original)


def test_a_builder_outside_the_library_is_refused_on_save_and_on_load(tmp_path):
    with pytest.raises(ValueError, match="torchrl_tmpo"):
        save_policy(tmp_path / "bad", trained_actor(), builder="os:system", config={})
    assert not (tmp_path / "bad").exists()  # nothing written
    save_policy(tmp_path / "run", trained_actor(), builder=BUILDER, config={"event_dim": 3})
    document = json.loads((tmp_path / "run" / POLICY_FILE).read_text())
    document["builder"] = "subprocess:run"
    (tmp_path / "run" / POLICY_FILE).write_text(json.dumps(document))
    with pytest.raises(ValueError, match="subprocess:run"):
        load_policy(tmp_path / "run")


def test_unknown_function_missing_file_and_wrong_shape_are_named(tmp_path):
    with pytest.raises(ValueError, match="no function 'NotAThing'"):
        save_policy(tmp_path / "a", trained_actor(), builder="torchrl_tmpo.toys:NotAThing", config={})
    with pytest.raises(FileNotFoundError, match=POLICY_FILE):
        load_policy(tmp_path / "missing")
    save_policy(tmp_path / "run", trained_actor(), builder=BUILDER, config={"event_dim": 2})  # config of another size
    with pytest.raises(RuntimeError, match="size mismatch"):
        load_policy(tmp_path / "run")


def test_config_that_is_not_json_is_refused_before_writing(tmp_path):
    with pytest.raises(ValueError, match="JSON data"):
        save_policy(tmp_path / "run", trained_actor(), builder=BUILDER, config={"event_dim": torch.tensor(3)})
    assert not (tmp_path / "run").exists()


def test_saving_again_replaces_both_files(tmp_path):
    first, second = trained_actor(), GaussianStepActor(event_dim=3)
    save_policy(tmp_path / "run", first, builder=BUILDER, config={"event_dim": 3}, metadata={"version": 1})
    save_policy(tmp_path / "run", second, builder=BUILDER, config={"event_dim": 3}, metadata={"version": 2})
    loaded = load_policy(tmp_path / "run")
    assert loaded.saved_metadata == {"version": 2}
    for name, tensor in second.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == sorted([WEIGHTS_FILE, POLICY_FILE])  # no temporaries left
