"""``examples/t2i_digits_torchrun.py`` under ``torchrun --nproc_per_node 2`` (gloo, CPU) against one process.

The one-process run (``--simulate-ranks 2``) collects the same two ranks' groups and steps once on their
union: with a loss that averages per group (a fixed ``beta``) the two runs make the same updates, up to the
float summation order of DDP's all-reduce (Adam then rescales each coordinate: compared as update vectors).
The torchrun run is stopped after one DDP update and resumed under torchrun from rank 0's checkpoint with the
transformer sharded by FSDP2 (``--fsdp``): both forms and the resume between them must make the one-process
updates.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from torchrl_tmpo.experiments.digit_base_model import pretrained_digit_velocity
from torchrl_tmpo.trainers.distributed import DistributedRun, shard_contexts

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "t2i_digits_torchrun.py"
COMMON = ["--method", "matching_beta", "--pretrain-updates", "30", "--eval-samples", "4", "--checkpoint-every", "1"]


def _run(command: list[str], out: Path, cache: Path, *extra: str) -> None:
    # A session of its own: on a timeout the whole group goes (torchrun's workers too), none is left waiting.
    process = subprocess.Popen([*command, str(SCRIPT), "--out", str(out), "--cache", str(cache), *COMMON, *extra],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                               start_new_session=True)
    try:
        _, stderr = process.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        raise
    assert process.returncode == 0, stderr[-3000:]


def _weights(out: Path) -> dict[str, torch.Tensor]:
    (folder,) = (out / "policies").iterdir()
    return load_file(next(folder.glob("*.safetensors")))


def test_two_processes_ddp_then_fsdp_after_a_resume_make_the_one_process_updates(tmp_path):
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cache = tmp_path / "cache"
    _run([sys.executable], tmp_path / "one", cache, "--simulate-ranks", "2", "--iterations", "2")
    _run(torchrun, tmp_path / "two", cache, "--iterations", "1")  # DDP; stops after one update, checkpointed
    _run(torchrun, tmp_path / "two", cache, "--iterations", "2", "--resume", "--fsdp")

    metrics = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert metrics["processes"] == 2 and metrics["world_size"] == 2 and metrics["backend"] == "gloo"
    assert metrics["sharding"] == "fsdp2"
    assert len(metrics["curve"]) == 2  # one update before the stop, one after the resume
    one = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert one["processes"] == 1 and one["world_size"] == 2
    # The same groups: the mean rewards of both batches agree (the second after the resume, too).
    for a, b in zip(one["curve"], metrics["curve"]):
        assert a["reward"] == pytest.approx(b["reward"], rel=1e-6)

    start = {f"velocity_net.{k}": v for k, v in pretrained_digit_velocity(cache, updates=30).state_dict().items()}
    single, distributed = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    assert single.keys() == distributed.keys()
    moved = [name for name in single if name in start and not torch.equal(single[name], start[name])]
    assert moved, "the updates moved no weight: nothing was compared"
    step_single = torch.cat([(single[n] - start[n]).flatten() for n in moved])
    step_distributed = torch.cat([(distributed[n] - start[n]).flatten() for n in moved])
    assert (step_distributed - step_single).norm() <= 1e-3 * step_single.norm()


def test_the_prompts_split_evenly_over_the_ranks_or_are_refused_by_count():
    runs = [DistributedRun(rank, 2, rank, torch.device("cpu"), "gloo") for rank in range(2)]
    shards = [shard_contexts(torch.arange(10), run) for run in runs]
    assert torch.equal(torch.sort(torch.cat(shards)).values, torch.arange(10))  # every prompt on exactly one rank
    assert [len(shard) for shard in shards] == [5, 5]
    with pytest.raises(ValueError, match="10 contexts do not split evenly over 3 ranks"):
        shard_contexts(torch.arange(10), DistributedRun(0, 3, 0, torch.device("cpu"), "gloo"))
