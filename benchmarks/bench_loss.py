"""Time and memory overhead of TrajectoryMatchingLoss over the actor's own scoring.

For two actor sizes, both ``FlowSampler`` s whose transitions come from ``sampler.sample``:

* ``chunk_small``: the README's action expert, ``ChunkVelocity(horizon=8, action_dim=2,
  observation_dim=2, hidden=64)``, ``FlowSDE(0.5)``, 4 steps, G=8 groups of K=8;
* ``mlp_large``: ``MLPVelocity(event_dim=256, hidden=1024)``, ``FlowSDE(0.7)``, 10 steps,
  G=8 groups of K=27,

one timed round runs, in turn: the actor's ``log_prob`` forward+backward on the batch's
transitions; the reference's ``log_prob`` forward (no grad); the one-pass loss forward+backward;
the ``micro_batch`` (two-pass) loss; the anchored loss (``target="anchored"``,
``reference_actor=copy.deepcopy(actor)``) on a batch without its cached reference scores (what
the first epoch over a batch pays); the anchored loss on a batch with them (later epochs). Each
loss runs twice: with the default validation (``validate="always"``: every forward validates its
batch, two host reads) and on the fast path (no host read at all):

* ``one_pass_fast``, ``micro_batch_fast``, ``anchored_cached_fast``: ``validate="once_per_batch"``
  on a batch recorded by ``loss.cache_batch`` (the later epochs over a batch);
* ``anchored_first_epoch_fast``: ``validate="first_batch"`` (its first batch was the warm-up's) on
  a fresh batch per call, which the forward reads without a host read and scores the reference on
  (the first, or only, epoch over a batch).

Ratios are per round (benchmarks/timing.py). Targets, for every actor size:

* one-pass loss <= 1.10 x the actor's ``log_prob`` forward+backward (default and fast path);
* anchored loss <= 1.10 x (actor forward+backward + one reference forward) (default and fast path).

``--device`` (default: cuda when available, else cpu) puts the actors and the batch there; the
clock synchronizes CUDA before each reading. Memory (``mlp_large``, always on the CPU): extra peak
RSS of one pass vs ``micro_batch`` at K=27 and K=108, each in a fresh subprocess (CPU has no
allocator peak counter): peak RSS (VmHWM, reset through /proc/self/clear_refs) minus the RSS
before the loss, with ``MALLOC_MMAP_THRESHOLD_=65536`` so that freed tensors go back to the OS and
the peak RSS follows live memory.

    python benchmarks/bench_loss.py [--rounds 15] [--threads 1] [--device cpu] [--out results.json] [--smoke]

Prints one JSON document.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys

import torch
from tensordict import TensorDict

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.experiments.device import add_device_arguments
from torchrl_tmpo.modules import ChunkVelocity, FlowSampler, FlowSDE, MLPVelocity
from timing import (  # benchmarks/timing.py
    add_arguments,
    device_clock,
    emit,
    machine,
    measure,
    pin_threads,
    target,
)

# name: (groups, group size, steps, micro_batch, velocity-net description)
ACTORS = {
    "chunk_small": {"groups": 8, "group_size": 8, "steps": 4, "micro_batch": 64,
                    "net": "ChunkVelocity(horizon=8, action_dim=2, observation_dim=2, hidden=64), FlowSDE(0.5)"},
    "mlp_large": {"groups": 8, "group_size": 27, "steps": 10, "micro_batch": 512,
                  "net": "MLPVelocity(event_dim=256, hidden=1024), FlowSDE(0.7)"},
}
SMOKE = {"chunk_small": {"groups": 2, "group_size": 3, "steps": 2, "micro_batch": 4},
         "mlp_large": {"groups": 2, "group_size": 3, "steps": 2, "micro_batch": 4, "event_dim": 8, "hidden": 16}}
MEMORY_GROUP_SIZES = (27, 108)


def make_problem(
    name: str, config: dict, seed: int = 0, device: torch.device | str = "cpu"
) -> tuple[FlowSampler, TensorDict]:
    """The actor and one batch of G groups of K independent trajectories, sampled by the actor on the
    CPU (the same batch on every device) and moved to ``device`` with it."""
    torch.manual_seed(seed)
    groups, group_size, steps = config["groups"], config["group_size"], config["steps"]
    rows = groups * group_size
    if name == "chunk_small":
        net = ChunkVelocity(horizon=8, action_dim=2, observation_dim=2, hidden=64)
        actor = FlowSampler(net, FlowSDE(0.5), event_shape=(8, 2), num_steps=steps)
        observation = torch.randn(groups, 2).repeat_interleave(group_size, 0)  # a group shares its reset
        cond = TensorDict({"observation": observation}, [rows])
    else:
        event_dim = config.get("event_dim", 256)
        actor = FlowSampler(MLPVelocity(event_dim, hidden=config.get("hidden", 1024)), FlowSDE(0.7),
                            event_shape=(event_dim,), num_steps=steps)
        cond = None
    x, transitions = actor.sample(cond, batch_size=rows, generator=torch.Generator().manual_seed(seed))
    reward = -x.flatten(1).pow(2).mean(-1)
    td = independent_groups(transitions.reshape(groups, group_size, -1), reward.reshape(groups, group_size))
    return actor.to(device), td.to(device)


def scoring_candidates(actor: FlowSampler, reference: FlowSampler, td: TensorDict) -> dict:
    """The denominators of every ratio: the actor's ``log_prob`` forward+backward on the batch's transitions,
    and the reference's ``log_prob`` forward (no grad)."""

    def log_prob():
        actor.zero_grad()
        actor.log_prob(td["transitions"]).sum().backward()

    def reference_forward():
        with torch.no_grad():
            reference.log_prob(td["transitions"])

    return {"log_prob": log_prob, "reference_forward": reference_forward}


def bench_actor(name: str, config: dict, args) -> dict:
    actor, td = make_problem(name, config, device=args.device)
    reference = copy.deepcopy(actor).requires_grad_(False)
    one_pass = TrajectoryMatchingLoss(actor, beta=1.0)
    micro = TrajectoryMatchingLoss(actor, beta=1.0, micro_batch=config["micro_batch"])
    anchored = TrajectoryMatchingLoss(actor, beta=1.0, target="anchored", reference_actor=copy.deepcopy(actor))
    cached = anchored.cache_reference_log_prob(td.clone())  # a later epoch: reference scores in the batch
    # The fast path: batches recorded by cache_batch (validated once, no host read in the forwards) ...
    one_pass_fast = TrajectoryMatchingLoss(actor, beta=1.0, validate="once_per_batch")
    micro_fast = TrajectoryMatchingLoss(actor, beta=1.0, micro_batch=config["micro_batch"], validate="once_per_batch")
    anchored_cached_fast = TrajectoryMatchingLoss(actor, beta=1.0, target="anchored",
                                                  reference_actor=copy.deepcopy(actor), validate="once_per_batch")
    recorded = {loss: loss.cache_batch(td.clone(False)) for loss in (one_pass_fast, micro_fast, anchored_cached_fast)}
    # ... and a fresh batch per call, read without validation (the warm-up call validated the first one).
    anchored_fast = TrajectoryMatchingLoss(actor, beta=1.0, target="anchored", reference_actor=copy.deepcopy(actor),
                                           validate="first_batch")
    fresh = {}  # the anchored losses write their cache into the batch: each call gets a batch without it

    def with_loss(loss, batch=lambda: td):
        def run():
            actor.zero_grad()
            loss(batch())["loss_tm"].backward()
        return run

    def new_batch():
        fresh.update(td=td.clone(False))  # shallow: no tensor copied

    result = measure(
        {**scoring_candidates(actor, reference, td),
         "one_pass": with_loss(one_pass), "one_pass_fast": with_loss(one_pass_fast, lambda: recorded[one_pass_fast]),
         "micro_batch": with_loss(micro), "micro_batch_fast": with_loss(micro_fast, lambda: recorded[micro_fast]),
         "anchored_first_epoch": with_loss(anchored, lambda: fresh["td"]),
         "anchored_first_epoch_fast": with_loss(anchored_fast, lambda: fresh["td"]),
         "anchored_cached_reference": with_loss(anchored, lambda: cached),
         "anchored_cached_fast": with_loss(anchored_cached_fast, lambda: recorded[anchored_cached_fast])},
        args.rounds, warmup=args.warmup, clock=device_clock(args.device),
        setup={"anchored_first_epoch": new_batch, "anchored_first_epoch_fast": new_batch},
        ratios={"one_pass_over_log_prob": ("one_pass", "log_prob"),
                "one_pass_fast_over_log_prob": ("one_pass_fast", "log_prob"),
                "micro_batch_over_log_prob": ("micro_batch", "log_prob"),
                "micro_batch_fast_over_log_prob": ("micro_batch_fast", "log_prob"),
                "anchored_over_log_prob_plus_reference": ("anchored_first_epoch", ("log_prob", "reference_forward")),
                "anchored_fast_over_log_prob_plus_reference":
                    ("anchored_first_epoch_fast", ("log_prob", "reference_forward")),
                "anchored_cached_over_log_prob": ("anchored_cached_reference", "log_prob"),
                "anchored_cached_fast_over_log_prob": ("anchored_cached_fast", "log_prob")},
    )
    ratios = result["ratios"]
    return {"actor": config["net"], "groups": config["groups"], "group_size": config["group_size"],
            "steps": config["steps"], "transitions": config["groups"] * config["group_size"] * config["steps"],
            "micro_batch": config["micro_batch"], **result,
            "targets": {key: target(ratios[key], "<=", 1.10) for key in
                        ("one_pass_over_log_prob", "one_pass_fast_over_log_prob",
                         "anchored_over_log_prob_plus_reference", "anchored_fast_over_log_prob_plus_reference")}}


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def memory_child(config: dict) -> None:
    """Runs in a subprocess: prints the extra peak RSS (MiB) of one loss backward."""
    actor, td = make_problem("mlp_large", config)
    loss = TrajectoryMatchingLoss(actor, beta=1.0, micro_batch=config["micro_batch"])
    before = _status_kib("VmRSS")
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")  # resets the peak RSS (VmHWM) to the current RSS
    loss(td)["loss_tm"].backward()
    print(json.dumps({"extra_peak_mib": (_status_kib("VmHWM") - before) / 1024}))


def memory(config: dict, group_sizes: tuple[int, ...], threads: int) -> dict:
    results = {}
    for group_size in group_sizes:
        row = {}
        for label, micro_batch in (("one_pass", None), (f"micro_batch_{config['micro_batch']}", config["micro_batch"])):
            child = {**config, "group_size": group_size, "micro_batch": micro_batch}
            command = [sys.executable, __file__, "--threads", str(threads), "--memory-child", json.dumps(child)]
            env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
            output = subprocess.run(command, capture_output=True, text=True, check=True, env=env).stdout
            row[label] = json.loads(output.strip().splitlines()[-1])["extra_peak_mib"]
        row["transitions"] = config["groups"] * group_size * config["steps"]
        row["ratio_micro_over_one_pass"] = row[f"micro_batch_{config['micro_batch']}"] / max(row["one_pass"], 1e-9)
        results[f"K={group_size}"] = row
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_arguments(parser, rounds=15)
    add_device_arguments(parser)
    parser.add_argument("--memory-child", type=str, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    pin_threads(args.threads)
    if args.memory_child:
        memory_child(json.loads(args.memory_child))
        return
    actors = {name: {**config, **(SMOKE[name] if args.smoke else {})} for name, config in ACTORS.items()}
    report = {"benchmark": "bench_loss", "machine": machine(args)}
    for name, config in actors.items():
        report[name] = bench_actor(name, config, args)
    report["peak_memory_mib"] = memory(actors["mlp_large"], (3,) if args.smoke else MEMORY_GROUP_SIZES,
                                       args.threads)
    report["targets"] = {f"{name}.{key}": value for name in actors for key, value in report[name].pop("targets").items()}
    report["targets_met"] = {name: value["met"] for name, value in report["targets"].items()}
    emit(report, args.out)


if __name__ == "__main__":
    main()
