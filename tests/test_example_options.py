"""The options every example takes: ``--logger`` (TorchRL's loggers), ``--device`` and ``--dtype``.

The logger factory and the device helpers are tested directly (seconds); one example, the cheapest
(``five_peaks.py`` with a few updates), runs end to end with ``--logger csv --device cpu`` and is
refused a logger whose package is missing before it does any work.
"""

import argparse
import copy
import importlib.util
import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_tmpo.experiments import LOGGER_KINDS, ExperimentCheckpoint, add_device_arguments, add_logger_argument
from torchrl_tmpo.experiments import make_logger, script_config
from torchrl_tmpo.experiments.device import AutocastModule, act_on_device, seeded_generator, to_device
from torchrl_tmpo.modules import MLPVelocity

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
INSTALLED = {kind: importlib.util.find_spec(package) is not None for kind, package in PACKAGES.items()}
MISSING = [kind for kind, installed in INSTALLED.items() if not installed]


def _parser(*, dtype: bool = False) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="example")
    add_device_arguments(parser, dtype=dtype)
    add_logger_argument(parser)
    return parser


def _usage_error(parser: argparse.ArgumentParser, argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        parser.parse_args(argv)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


# ----------------------------------------------------------------------------- --logger


def test_the_logger_choices_and_the_default():
    assert LOGGER_KINDS == ("csv", "tensorboard", "wandb", "mlflow")
    assert _parser().parse_args([]).logger == "csv"


def test_the_csv_logger_writes_one_scalars_file_per_name(tmp_path):
    logger = make_logger("csv", tmp_path, "demo")
    for step, value in enumerate((0.5, 0.25)):
        logger.log_scalar("tmpo/seed0/reward", value, step=step)
    logger.log_scalar("tmpo/seed0/loss", 1.5, step=0)
    logger.shutdown()
    scalars = tmp_path / "demo" / "scalars"
    assert sorted(path.relative_to(scalars).as_posix() for path in scalars.glob("**/*.csv")) == [
        "tmpo/seed0/loss.csv", "tmpo/seed0/reward.csv"]
    assert (scalars / "tmpo" / "seed0" / "reward.csv").read_text() == "0,0.5\n1,0.25\n"


def test_the_csv_logger_is_the_one_the_checkpoint_restores(tmp_path):
    """Resume with --logger csv: rows logged after the last checkpoint are dropped, as before --logger existed."""
    args = argparse.Namespace(logger="csv", resume=False, checkpoint_every=1, stop_after_checkpoints=None)
    logger = make_logger(args, tmp_path, "demo")
    checkpoint = ExperimentCheckpoint.from_args(args, tmp_path, logger)
    logger.log_scalar("run/reward", 1.0, step=0)
    checkpoint.save_progress("run", 1, {})
    logger.log_scalar("run/reward", 2.0, step=1)  # after the checkpoint: a kill loses it
    args.resume = True
    resumed = make_logger(args, tmp_path, "demo")
    ExperimentCheckpoint.from_args(args, tmp_path, resumed)
    assert (tmp_path / "demo" / "scalars" / "run" / "reward.csv").read_text() == "0,1.0\n"


@pytest.mark.parametrize("kind", MISSING or [pytest.param(None, marks=pytest.mark.skip("all installed"))])
def test_a_logger_whose_package_is_missing_is_refused_naming_the_package(kind, tmp_path, capsys):
    package = PACKAGES[kind]
    message = _usage_error(_parser(), ["--logger", kind], capsys)
    assert f"--logger {kind} needs the {package!r} package" in message and f"pip install {package}" in message
    with pytest.raises(ImportError, match=f"needs the '{package}' package"):
        make_logger(kind, tmp_path, "demo")
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_an_unknown_logger_is_refused(tmp_path, capsys):
    assert "invalid choice: 'neptune'" in _usage_error(_parser(), ["--logger", "neptune"], capsys)
    with pytest.raises(ValueError, match="choose one of"):
        make_logger("neptune", tmp_path, "demo")


@pytest.mark.skipif(not INSTALLED["tensorboard"], reason="tensorboard is not installed")
def test_the_tensorboard_logger_writes_event_files_under_out(tmp_path):
    logger = make_logger("tensorboard", tmp_path, "demo")
    logger.log_scalar("tmpo/seed0/reward", 0.5, step=0)
    logger.shutdown()
    assert list((tmp_path / "tensorboard" / "demo").glob("events.out.tfevents.*"))


def test_script_config_records_the_device_and_leaves_the_logger_out():
    args = _parser(dtype=True).parse_args(["--device", "cpu", "--dtype", "bfloat16", "--logger", "csv"])
    assert script_config(args) == {"device": "cpu", "dtype": "bfloat16"}
    json.dumps(script_config(args))  # JSON data: the device is a string


# ----------------------------------------------------------------------------- --device and --dtype


def test_device_cpu_parses_to_a_torch_device():
    args = _parser(dtype=True).parse_args(["--device", "cpu"])
    assert args.device == torch.device("cpu") and args.dtype == "float32"


@pytest.mark.parametrize("device", ["cuda:7", "nonsense"])
def test_a_device_this_machine_lacks_or_torch_does_not_know_is_a_usage_error(device, capsys):
    if device == "cuda:7" and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    message = _usage_error(_parser(), ["--device", device], capsys)
    assert f"--device {device!r}" in message
    expected = "is not a torch device" if device == "nonsense" else "CUDA device"
    assert expected in message, message


def test_a_dtype_other_than_the_three_is_refused(capsys):
    assert "invalid choice: 'float64'" in _usage_error(_parser(dtype=True), ["--dtype", "float64"], capsys)


def test_on_the_cpu_the_device_helpers_return_what_they_were_given():
    batch = TensorDict({"x": torch.zeros(2), "nested": {"y": torch.ones(2, 3)}}, [2])
    assert to_device(batch, "cpu") is batch and to_device(batch, torch.device("cpu")) is batch
    tensor = torch.arange(3)
    assert to_device(tensor, "cpu") is tensor
    policy = TensorDictModule(torch.nn.Linear(2, 2), in_keys=["observation"], out_keys=["action"])
    assert act_on_device(policy, "cpu") is policy
    assert not policy._forward_pre_hooks and not policy._forward_hooks  # no hooks on the CPU: the same calls
    first, second = seeded_generator(5), torch.Generator().manual_seed(5)
    assert torch.equal(torch.rand(4, generator=first), torch.rand(4, generator=second))


def test_a_policy_acting_for_a_simulator_elsewhere_returns_its_outputs_there():
    """The hooks of act_on_device, with the meta device standing in for the simulator's (no GPU needed)."""
    policy = TensorDictModule(torch.nn.Linear(2, 2), in_keys=["observation"], out_keys=["action"])
    act_on_device(policy, "cpu", env_device="meta")
    out = policy(TensorDict({"observation": torch.zeros(3, 2)}, [3]))
    assert out["action"].device == torch.device("meta") and out["action"].shape == (3, 2)
    copied = pickle.loads(pickle.dumps(policy))  # the hooks travel with the policy (collector workers pickle it)
    assert copied(TensorDict({"observation": torch.zeros(1, 2)}, [1]))["action"].device == torch.device("meta")
    act_on_device(policy, "cpu", env_device="meta")  # once only
    assert len(policy._forward_hooks) == 1


def test_autocast_module_computes_in_bfloat16_and_returns_float32():
    torch.manual_seed(0)
    net = MLPVelocity(event_dim=2, hidden=32)
    x, t = torch.randn(64, 2), torch.rand(64)
    full = net(x, t, None)
    wrapped = AutocastModule(copy.deepcopy(net), "bfloat16")
    half = wrapped(x, t, None)
    assert half.dtype == torch.float32 and torch.isfinite(half).all()
    relative = ((half - full).norm() / full.norm()).item()
    assert 0.0 < relative < 5e-2, relative  # measured 4e-3 on CPU
    assert AutocastModule(net, "float32")(x, t, None).equal(full)  # float32: the module itself


# ----------------------------------------------------------------------------- one example, end to end


def _five_peaks(out: Path, *options: str) -> subprocess.CompletedProcess:
    command = [sys.executable, str(ROOT / "examples" / "five_peaks.py"), "--out", str(out), "--steps", "4",
               "--eval-every", "2", "--bins", "50", *options]
    return subprocess.run(command, capture_output=True, text=True, cwd=ROOT)


def test_an_example_logs_its_scalars_with_the_csv_logger_on_the_cpu(tmp_path):
    result = _five_peaks(tmp_path, "--logger", "csv", "--device", "cpu")
    assert result.returncode == 0, result.stderr[-3000:]
    scalars = tmp_path / "five_peaks" / "scalars"
    logged = sorted(path.relative_to(scalars).as_posix() for path in scalars.glob("**/*.csv"))
    assert logged == sorted(f"{method}/{key}.csv" for method in ("tmpo", "reward_max")
                            for key in ("expected_reward", "mode_entropy", "loss"))
    steps = [line.split(",")[0] for line in (scalars / "tmpo" / "loss.csv").read_text().splitlines()]
    assert steps == ["0", "1", "2", "3"]  # one row per update
    assert [line.split(",")[0] for line in (scalars / "tmpo" / "mode_entropy.csv").read_text().splitlines()] == [
        "0", "2", "4"]  # one per evaluation
    config = json.loads((tmp_path / "metrics.json").read_text())["config"]
    assert config["device"] == "cpu" and "logger" not in config


@pytest.mark.skipif(not MISSING, reason="every logger package is installed")
def test_an_example_refuses_a_missing_logger_package_before_any_work(tmp_path):
    kind = MISSING[0]
    result = _five_peaks(tmp_path / "out", "--logger", kind)
    assert result.returncode == 2 and f"needs the '{PACKAGES[kind]}' package" in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()
