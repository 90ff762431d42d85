"""LoRA (adapters + adapter-disabled reference) vs full fine-tuning (deep-copied reference), measured.

Each (model, mode) runs in its own subprocess, so its peak RSS is its own: a class-conditional
tiny Flux or SD3 transformer (random init, offline) on 8x8 one-channel latents, trained with
``TrajectoryMatchingLoss(target="anchored")`` for a few iterations on 4 groups x 8 samples.
Printed per row: trainable parameters, parameters held in memory (actor + reference), bytes of
trainable parameters' gradients and Adam state, peak RSS of the process, and time per update.

    python benchmarks/bench_lora.py [--steps 5] [--rank 4] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import subprocess
import sys
import time


def run_one(model: str, mode: str, steps: int, rank: int, threads: int) -> dict:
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
    if mode == "lora":
        trainable = add_lora_adapters(policy, rank=rank)
        reference = AdapterDisabledReference(policy)
        held = {id(p): p for p in policy.parameters()}
    else:
        trainable = list(policy.parameters())
        reference = copy.deepcopy(policy)
        held = {id(p): p for module in (policy, reference) for p in module.parameters()}
    loss = TrajectoryMatchingLoss(policy, target="anchored", reference_actor=reference, beta=1.0)
    optimizer = torch.optim.Adam(trainable, lr=1e-3)
    collector = IndependentGroupCollector(policy, lambda x: x.mean((-1, -2, -3)), groups_per_batch=4, group_size=8,
                                          contexts=torch.arange(10), total_groups=(steps + 1) * 4,
                                          generator=torch.Generator().manual_seed(0))
    times = []
    for index, batch in enumerate(collector):
        start = time.perf_counter()
        out = loss(batch)
        optimizer.zero_grad()
        out["loss_tm"].backward()
        optimizer.step()
        if index:  # the first update warms up
            times.append(time.perf_counter() - start)
    state_bytes = sum(t.numel() * t.element_size() for s in optimizer.state.values() for t in s.values()
                      if torch.is_tensor(t))
    grad_bytes = sum(p.grad.numel() * p.grad.element_size() for p in trainable if p.grad is not None)
    return {
        "model": model, "mode": mode,
        "trainable_params": sum(p.numel() for p in trainable),
        "params_in_memory": sum(p.numel() for p in held.values()),
        "grad_and_adam_bytes": grad_bytes + state_bytes,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "s_per_update_median": sorted(times)[len(times) // 2],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--rank", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--one", nargs=2, metavar=("MODEL", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(*args.one, args.steps, args.rank, args.threads)))
        return
    rows = []
    for model in ("flux", "sd3"):
        for mode in ("full", "lora"):
            command = [sys.executable, __file__, "--one", model, mode, "--steps", str(args.steps),
                       "--rank", str(args.rank), "--threads", str(args.threads)]
            output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            rows.append(json.loads(output.strip().splitlines()[-1]))
    header = f"{'model':6} {'mode':5} {'trainable':>10} {'in memory':>10} {'grad+Adam B':>12} {'peak RSS MiB':>13} {'s/update':>9}"
    print(header)
    for row in rows:
        print(f"{row['model']:6} {row['mode']:5} {row['trainable_params']:>10} {row['params_in_memory']:>10} "
              f"{row['grad_and_adam_bytes']:>12} {row['peak_rss_mib']:>13.1f} {row['s_per_update_median']:>9.3f}")


if __name__ == "__main__":
    main()
