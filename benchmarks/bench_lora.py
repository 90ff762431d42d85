"""LoRA (adapters + adapter-disabled reference) vs full fine-tuning (deep-copied reference), measured.

Each (model, mode) runs in its own subprocess, so its peak memory is its own: a class-conditional
tiny Flux or SD3 transformer (random init, offline) on 8x8 one-channel latents, trained with
``TrajectoryMatchingLoss(target="anchored")`` for a few iterations on 4 groups x 8 samples.
Reported per row: trainable parameters, parameters held in memory (actor + reference), bytes of
trainable parameters' gradients and Adam state, peak RSS of the process (and, on CUDA, the peak
memory allocated on the device), and the time per update (median and IQR of ``--steps`` timed
updates, after one that warms up; the rows run one after the other, each in its own process,
so their times are not interleaved: the memory columns are the comparison).

    python benchmarks/bench_lora.py [--device cuda] [--dtype bfloat16] [--steps 7] [--rank 4] [--threads 1]
                                    [--out results.json] [--smoke]

``--device`` (default: cuda when there is one, else cpu) is where the transformer, the sampling
and the update run; ``--dtype bfloat16`` (or ``float16``) runs the transformer's forward
passes (sampling and the loss forward) under ``torch.autocast``, the loss's statistics staying
float32. On CUDA each update is timed between two device synchronizations. ``--smoke`` runs 2
updates per row (one timed, ``--steps 1``): it checks that the script runs, its numbers mean nothing.

Prints one JSON document (``rows``, with the ``machine`` of benchmarks/timing.py) on stdout and
the table on stderr.
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import subprocess
import sys

from torchrl_tmpo.experiments.device import add_device_arguments, autocast
from timing import device_clock, device_info, emit, summarize  # benchmarks/timing.py

MODELS, MODES = ("flux", "sd3"), ("full", "lora")
SMOKE_STEPS = 1  # timed updates of --smoke


def run_one(model: str, mode: str, steps: int, rank: int, threads: int, device, dtype: str) -> dict:
    """One (model, mode) row, measured in this process."""
    import diffusers
    import torch

    from torchrl_tmpo import TrajectoryMatchingLoss
    from torchrl_tmpo.collectors import IndependentGroupCollector
    from torchrl_tmpo.modules import (
        AdapterDisabledReference,
        ClassPromptEmbedding,
        DiffusersVelocity,
        FlowSampler,
        FlowSDE,
        add_lora_adapters,
    )

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    if model == "flux":
        transformer = diffusers.FluxTransformer2DModel(
            patch_size=1, in_channels=4, num_layers=1, num_single_layers=1, attention_head_dim=16,
            num_attention_heads=2, joint_attention_dim=32, pooled_projection_dim=32, axes_dims_rope=(4, 4, 8))
    else:
        transformer = diffusers.SD3Transformer2DModel(
            sample_size=8, patch_size=2, in_channels=1, num_layers=2, attention_head_dim=16, num_attention_heads=2,
            joint_attention_dim=32, caption_projection_dim=32, pooled_projection_dim=32, out_channels=1,
            pos_embed_max_size=8)
    velocity = DiffusersVelocity(transformer, cond_encoder=ClassPromptEmbedding.for_transformer(transformer, 10))
    policy = FlowSampler(velocity, FlowSDE(0.7), event_shape=(1, 8, 8), num_steps=6, grid="shifted")
    adapters = add_lora_adapters(policy, rank=rank) if mode == "lora" else None
    policy.to(device)  # the adapters too (moved in place: the same Parameter objects)
    if mode == "lora":
        trainable = adapters
        reference = AdapterDisabledReference(policy)
        held = {id(p): p for p in policy.parameters()}
    else:
        trainable = list(policy.parameters())
        reference = copy.deepcopy(policy)
        held = {id(p): p for module in (policy, reference) for p in module.parameters()}
    loss = TrajectoryMatchingLoss(policy, target="anchored", reference_actor=reference, beta=1.0)
    optimizer = torch.optim.Adam(trainable, lr=1e-3)
    collector = IndependentGroupCollector(policy, lambda x: x.mean((-1, -2, -3)), groups_per_batch=4, group_size=8,
                                          contexts=torch.arange(10, device=device), total_groups=(steps + 1) * 4,
                                          generator=torch.Generator(device=device).manual_seed(0))
    on_cuda = device.type == "cuda"
    if on_cuda:
        torch.cuda.reset_peak_memory_stats(device)
    clock, times = device_clock(device), []
    batches = iter(collector)
    for index in range(steps + 1):
        with autocast(device, dtype):  # the collector samples with the transformer
            batch = next(batches)
        start = clock()
        with autocast(device, dtype):  # the forward only: backward runs each op in its forward's dtype
            out = loss(batch)
        optimizer.zero_grad()
        out["loss_tm"].backward()
        optimizer.step()
        if index:  # the first update warms up
            times.append(clock() - start)
    state_bytes = sum(t.numel() * t.element_size() for s in optimizer.state.values() for t in s.values()
                      if torch.is_tensor(t))
    grad_bytes = sum(p.grad.numel() * p.grad.element_size() for p in trainable if p.grad is not None)
    return {
        "model": model, "mode": mode, "device": str(device), "dtype": dtype,
        "trainable_params": sum(p.numel() for p in trainable),
        "params_in_memory": sum(p.numel() for p in held.values()),
        "grad_and_adam_bytes": grad_bytes + state_bytes,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_device_memory_mib": torch.cuda.max_memory_allocated(device) / 2**20 if on_cuda else None,
        "timed_updates": len(times),
        "seconds_per_update": summarize(times),
    }


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=7, help="timed updates per row, after one untimed (default 7)")
    parser.add_argument("--rank", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=str, default=None, help="also write the JSON report to this file")
    parser.add_argument("--smoke", action="store_true",
                        help=f"{SMOKE_STEPS} timed update(s) per row (numbers mean nothing)")
    add_device_arguments(parser, dtype=True)
    parser.add_argument("--one", nargs=2, metavar=("MODEL", "MODE"), help=argparse.SUPPRESS)
    return parser


def main() -> None:
    args = make_parser().parse_args()
    steps = SMOKE_STEPS if args.smoke else args.steps
    if steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {steps}.")
    if args.one:
        print(json.dumps(run_one(*args.one, steps, args.rank, args.threads, args.device, args.dtype)))
        return
    rows = []
    for model in MODELS:
        for mode in MODES:
            command = [sys.executable, __file__, "--one", model, mode, "--steps", str(steps),
                       "--rank", str(args.rank), "--threads", str(args.threads),
                       "--device", str(args.device), "--dtype", args.dtype]
            output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            rows.append(json.loads(output.strip().splitlines()[-1]))
    header = (f"{'model':6} {'mode':5} {'trainable':>10} {'in memory':>10} {'grad+Adam B':>12} {'peak RSS MiB':>13} "
              f"{'device MiB':>11} {'s/update':>9}")
    lines = [header]
    for row in rows:
        device_mib = "-" if row["peak_device_memory_mib"] is None else f"{row['peak_device_memory_mib']:.1f}"
        lines.append(f"{row['model']:6} {row['mode']:5} {row['trainable_params']:>10} {row['params_in_memory']:>10} "
                     f"{row['grad_and_adam_bytes']:>12} {row['peak_rss_mib']:>13.1f} {device_mib:>11} "
                     f"{row['seconds_per_update']['median']:>9.3f}")
    sys.stderr.write("\n".join(lines) + "\n")
    report = {"benchmark": "bench_lora",
              "machine": {**device_info(args.device, args.dtype), "torch_threads": args.threads, "smoke": args.smoke,
                          "verdict": "smoke run: numbers mean nothing" if args.smoke else "full"},
              "settings": {"timed_updates": steps, "warmup_updates": 1, "rank": args.rank, "groups": 4, "group_size": 8,
                           "latent": [1, 8, 8], "flow_steps": 6, "models": list(MODELS), "modes": list(MODES)},
              "rows": rows}
    emit(report, args.out)


if __name__ == "__main__":
    main()
