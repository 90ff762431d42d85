"""Overhead and memory of TrajectoryMatchingLoss, measured side by side in one run.

1. Time: loss forward+backward divided by the actor's own ``log_prob``
   forward+backward on the same transitions (G=8, K=27), rounds interleaved so
   machine noise hits both alike. Target: one pass <= 1.10.
2. Memory: extra peak RSS of one pass vs ``micro_batch`` at K=27 and K=108, each
   configuration in a fresh subprocess (CPU has no allocator peak counter): peak
   RSS (VmHWM, reset through /proc/self/clear_refs) minus the RSS before the loss. The
   child runs with ``MALLOC_MMAP_THRESHOLD_=65536`` so that freed tensors go back
   to the OS and the peak RSS follows live memory.

    python benchmarks/bench_loss.py [--rounds 30] [--out results.json]

Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import torch

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.testing import GaussianStepActor, random_groups
from timing import emit, median_times  # benchmarks/timing.py

NUM_GROUPS, STEPS, EVENT_DIM, HIDDEN = 8, 10, 256, 1024


def make_problem(group_size: int, seed: int = 0):
    torch.manual_seed(seed)
    actor = GaussianStepActor(event_dim=EVENT_DIM, hidden=HIDDEN)
    td = random_groups(actor, NUM_GROUPS, group_size, STEPS, generator=torch.Generator().manual_seed(seed))
    return actor, td


def timing(rounds: int, group_size: int = 27) -> dict:
    actor, td = make_problem(group_size)
    one_pass = TrajectoryMatchingLoss(actor, beta=1.0)
    micro = TrajectoryMatchingLoss(actor, beta=1.0, micro_batch=512)

    def bare():
        actor.zero_grad()
        actor.log_prob(td["transitions"]).sum().backward()

    def with_loss(loss):
        def run():
            actor.zero_grad()
            loss(td)["loss_tm"].backward()

        return run

    candidates = {"log_prob_only": bare, "one_pass": with_loss(one_pass), "micro_batch": with_loss(micro)}
    median = median_times(candidates, rounds)
    return {
        "num_groups": NUM_GROUPS,
        "group_size": group_size,
        "transitions": NUM_GROUPS * group_size * STEPS,
        "median_seconds": median,
        "ratio_one_pass_over_log_prob": median["one_pass"] / median["log_prob_only"],
        "ratio_micro_batch_over_log_prob": median["micro_batch"] / median["log_prob_only"],
        "target_one_pass": 1.10,
    }


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def memory_child(group_size: int, micro_batch: int | None) -> None:
    """Runs in a subprocess: prints the extra peak RSS (MiB) of one loss backward."""
    actor, td = make_problem(group_size)
    loss = TrajectoryMatchingLoss(actor, beta=1.0, micro_batch=micro_batch)
    before = _status_kib("VmRSS")
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")  # resets the peak RSS (VmHWM) to the current RSS
    loss(td)["loss_tm"].backward()
    print(json.dumps({"extra_peak_mib": (_status_kib("VmHWM") - before) / 1024}))


def memory() -> dict:
    results = {}
    for group_size in (27, 108):
        row = {}
        for label, micro_batch in (("one_pass", None), ("micro_batch_512", 512)):
            command = [sys.executable, __file__, "--memory-child", str(group_size), str(micro_batch or 0)]
            env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
            output = subprocess.run(command, capture_output=True, text=True, check=True, env=env).stdout
            row[label] = json.loads(output.strip().splitlines()[-1])["extra_peak_mib"]
        row["transitions"] = NUM_GROUPS * group_size * STEPS
        row["ratio_micro_over_one_pass"] = row["micro_batch_512"] / max(row["one_pass"], 1e-9)
        results[f"K={group_size}"] = row
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--out", type=str, default=None)
    parser.add_argument("--memory-child", nargs=2, type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_child:
        memory_child(args.memory_child[0], args.memory_child[1] or None)
        return
    report = {
        "torch_threads": torch.get_num_threads(),
        "actor": f"GaussianStepActor(event_dim={EVENT_DIM}, hidden={HIDDEN}), {STEPS} steps per trajectory",
        "time": timing(args.rounds),
        "peak_memory_mib": memory(),
    }
    emit(report, args.out)


if __name__ == "__main__":
    main()
