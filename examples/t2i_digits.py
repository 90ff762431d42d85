"""Text-to-image post-training at laptop scale: the paper's T2I table on 8x8 digits, through diffusers.

The "prompt" is a digit (0-9). A class-conditional flow model (default: a tiny diffusers Flux
transformer, ``DiffusersVelocity`` + ``ClassPromptEmbedding``, ~0.3 M parameters) is pre-trained
by flow matching on scikit-learn's bundled digits at first use (cached under ``--cache``), then
post-trained with a reward under each method, from the same start, with the same prompts (all
ten digits every iteration), seeds, group size K, denoising steps and images per iteration:

* ``base``: the pre-trained model, no RL;
* ``flow_grpo``: K independent samples per prompt (``IndependentGroupCollector``), ``FlowGRPOLoss``;
* ``flow_grpo_kl``: the same plus ``kl_to_ref_coeff = KL_COEFF`` to the pre-trained model, ``KL_EPOCHS``
  optimizer epochs per batch (the frontier's WallDetour choice);
* ``tree_grpo``: a random-window tree (``TreeCollector`` + ``RandomWindowScheduler``), ``FlowGRPOLoss``;
* ``tmpo``: Uni-TMPO as in the paper: coarse-to-fine tree, ``TrajectoryMatchingLoss`` (paper
  target, beta 1, standardized rewards);
* ``tmpo_recommended``: coarse-to-fine tree, ``TrajectoryMatchingLoss.recommended(policy, reference)``;
* ``matching_random_window`` / ``matching_fixed_levels``: the scheduler ablation (matching with
  ``RandomWindowScheduler`` / ``FixedScheduler``);
* ``tmpo_score_mean``: ``tmpo`` with ``score_reduction="mean"`` (the paper's sum over 64 pixel
  dims makes the policy distribution over a group one-hot: compare ``policy_entropy``).

Reward protocols (``--reward``): ``correctness`` (``DigitCorrectnessReward``: a classifier's
probability of the prompted digit, GenEval's role), ``preference`` (``StrokeReward``: stroke
thickness, PickScore's role) and ``mix`` (``ScheduledRewardMix``, 3:1 -> 1:3). ``task_reward`` is
the trained reward (for ``mix``, the mix at its final 1:3 weights), ``other_reward`` the other one
(stroke for ``correctness``; correctness for ``preference`` and ``mix``). ``--lora RANK``
trains peft adapters only, with the adapter-disabled model as the reference.

    python examples/t2i_digits.py --out runs/t2i_digits                     # 3 seeds, ~12 min (one thread)
    python examples/t2i_digits.py --quick --out runs/t2i_digits_quick       # < 2 min
    python examples/t2i_digits.py --model sd3-tiny --lora 4 --reward mix --out runs/t2i_sd3_lora

Writes ``metrics.json`` (per row: wall-clock and CPU time per iteration, task and other reward, latent and feature
diversity, near-duplicate rate, policy entropy; mean, spread and per-seed values), ``table.md``,
``samples.png`` (3 prompts x rows x 3 samples), ``curves.png``, TorchRL CSV logs and
``checkpoint.pt`` (``--resume`` continues a killed run).
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.record.loggers.csv import CSVLogger  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss  # noqa: E402
from torchrl_tmpo.collectors import CoarseToFineScheduler, FixedScheduler, IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.collectors import RandomWindowScheduler, TreeCollector  # noqa: E402
from torchrl_tmpo.rewards import DIGIT_IMAGE_SHAPE, DIGIT_NUM_CLASSES, DigitCorrectnessReward  # noqa: E402
from torchrl_tmpo.rewards import ScheduledRewardMix, StrokeReward, load_digits_images  # noqa: E402
from torchrl_tmpo.rewards import load_or_train_digit_classifier  # noqa: E402
from torchrl_tmpo.metrics import diversity_summary  # noqa: E402
from torchrl_tmpo.modules import AdapterDisabledReference, ClassConditionalMLPVelocity  # noqa: E402
from torchrl_tmpo.modules import ClassPromptEmbedding, DiffusersVelocity, FlowSampler, FlowSDE  # noqa: E402
from torchrl_tmpo.modules import add_lora_adapters  # noqa: E402
from torchrl_tmpo.objectives import fit_flow_matching  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, save_figure  # noqa: E402
from torchrl_tmpo.experiments import script_config, seed_statistics, write_json  # noqa: E402
from torchrl_tmpo.trainers import atomic_file, train_step  # noqa: E402

# Flow-GRPO + KL: the setting examples/frontier.py chose on WallDetour's tuning seeds (KL coefficient 10,
# 4 optimizer epochs per batch; docs/findings.md, section 7). Not re-tuned for images.
KL_COEFF = 10.0
KL_EPOCHS = 4
# Two samples closer than this (L2 over the 64 pixels in [-1, 1]) are near-duplicates: about half
# the mean distance between two real digits of the same class (3.9).
DUPLICATE_THRESHOLD = 2.0
SAMPLE_PROMPTS = (2, 5, 8)  # the prompts shown in samples.png
ROWS = {
    "base": None,
    "flow_grpo": {"collector": "independent", "loss": "flow_grpo"},
    "flow_grpo_kl": {"collector": "independent", "loss": "flow_grpo", "kl_to_ref_coeff": KL_COEFF,
                     "num_epochs": KL_EPOCHS},
    "tree_grpo": {"collector": "random_window", "loss": "flow_grpo"},
    "tmpo": {"collector": "coarse_to_fine", "loss": "tmpo"},
    "tmpo_recommended": {"collector": "coarse_to_fine", "loss": "tmpo_recommended"},
    "matching_random_window": {"collector": "random_window", "loss": "tmpo"},
    "matching_fixed_levels": {"collector": "fixed", "loss": "tmpo"},
    "tmpo_score_mean": {"collector": "coarse_to_fine", "loss": "tmpo", "score_reduction": "mean"},
}
COLUMNS = ("time_per_iteration_s", "time_per_iteration_cpu_s", "task_reward", "other_reward", "latent_diversity",
           "feature_diversity", "near_duplicate_rate", "correctness", "stroke", "policy_entropy", "policy_max_prob")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/t2i_digits"))
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder of the pre-trained model and the classifier (default: OUT/cache)")
    parser.add_argument("--model", choices=["flux-tiny", "sd3-tiny", "mlp"], default="flux-tiny")
    parser.add_argument("--reward", choices=["correctness", "preference", "mix"], default="correctness")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--lora", type=int, default=None, metavar="RANK", help="train LoRA adapters of this rank only")
    add_script_arguments(parser, seeds=3, first_seed=0, iterations=(40, "RL updates (one collected batch each)"),
                         steps=(10, "denoising steps"), branch_factor=2,
                         levels=(3, "tree branch levels: K = branch_factor ** levels"),
                         noise_level=(0.7, "Flow-SDE a"), lr=3e-4, pretrain_updates=400, pretrain_batch=128,
                         eval_samples=(16, "evaluation samples per prompt"),
                         threads=(1, "torch threads (small models: 1 is fastest)"))
    parser.add_argument("--quick", action="store_true", help="a smoke run: 1 seed, 2 updates, short pre-training")
    ExperimentCheckpoint.add_arguments(parser, every=5)
    args = parser.parse_args()
    if args.lora is not None and args.model == "mlp":
        parser.error("--lora adapts a diffusers transformer: use --model flux-tiny or sd3-tiny.")
    if args.quick:
        args.seeds, args.iterations, args.pretrain_updates, args.eval_samples = 1, 2, 30, 4
    args.group_size = args.branch_factor**args.levels
    return args


def cache_dir(args) -> Path:
    """``--cache``, or ``OUT/cache`` (kept out of the recorded config: it names this run's folder)."""
    return args.cache if args.cache is not None else args.out / "cache"


def make_velocity(model: str) -> torch.nn.Module:
    """A fresh class-conditional velocity network (initialized from torch's global RNG)."""
    import diffusers

    if model == "mlp":
        return ClassConditionalMLPVelocity(DIGIT_IMAGE_SHAPE, DIGIT_NUM_CLASSES, hidden=256)
    if model == "flux-tiny":  # 8x8x1 latents packed into 16 tokens of 4 channels, as FluxPipeline packs
        transformer = diffusers.FluxTransformer2DModel(
            patch_size=1, in_channels=4, num_layers=1, num_single_layers=2, attention_head_dim=16,
            num_attention_heads=4, joint_attention_dim=32, pooled_projection_dim=32, axes_dims_rope=(4, 6, 6))
    else:  # SD3 patchifies 2x2 itself: 16 tokens
        transformer = diffusers.SD3Transformer2DModel(
            sample_size=8, patch_size=2, in_channels=1, num_layers=3, attention_head_dim=16, num_attention_heads=4,
            joint_attention_dim=32, caption_projection_dim=64, pooled_projection_dim=32, out_channels=1,
            pos_embed_max_size=4)
    return DiffusersVelocity(transformer, cond_encoder=ClassPromptEmbedding.for_transformer(transformer,
                                                                                            DIGIT_NUM_CLASSES))


def pretrained_velocity(args) -> torch.nn.Module:
    """Flow matching on the digits (label -> image) at first use, then read from ``--cache``."""
    name = f"t2i_digits_{args.model}_updates{args.pretrain_updates}_batch{args.pretrain_batch}_v1.pt"
    path = cache_dir(args) / name
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        velocity = make_velocity(args.model)
        if path.exists():
            velocity.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
            return velocity
        data = load_digits_images()
        generator = torch.Generator().manual_seed(0)

        def batch(size: int) -> TensorDict:
            index = torch.randint(len(data.labels), (size,), generator=generator)
            return TensorDict({"x": data.images[index], "cond": data.labels[index]}, [size])

        fit_flow_matching(velocity, batch, updates=args.pretrain_updates, batch_size=args.pretrain_batch,
                          lr=2e-3, progress=True)
    with atomic_file(path) as file:
        torch.save(velocity.state_dict(), file)
    return velocity


def make_rewards(args, classifier, total_iterations: int) -> dict:
    """The training reward of the protocol, and the two rewards the evaluation reads."""
    correctness = DigitCorrectnessReward(classifier, label_key="label", out_key="correctness")
    stroke = StrokeReward("thickness", out_key="stroke")
    training = {"correctness": correctness, "preference": stroke}.get(args.reward)
    if args.reward == "mix":
        training = ScheduledRewardMix([correctness, stroke], start_weights=(3.0, 1.0), end_weights=(1.0, 3.0),
                                      total_iterations=total_iterations, out_key="reward")
    return {"training": training, "correctness": correctness, "stroke": stroke}


def make_policy(args, velocity: torch.nn.Module, seed: int, reduction: str = "sum"):
    """The policy (a copy of the pre-trained model), its trainable parameters and its reference."""
    torch.manual_seed(seed)
    policy = FlowSampler(copy.deepcopy(velocity), FlowSDE(args.noise_level), event_shape=DIGIT_IMAGE_SHAPE,
                         num_steps=args.steps, reduction=reduction)
    if args.lora is not None:
        trainable = add_lora_adapters(policy, rank=args.lora)
        return policy, trainable, AdapterDisabledReference(policy)
    return policy, list(policy.parameters()), copy.deepcopy(policy).requires_grad_(False)


def make_loss(setting: dict, policy, reference):
    reduction = setting.get("score_reduction", "sum")
    if setting["loss"] == "tmpo_recommended":
        return TrajectoryMatchingLoss.recommended(policy, reference, score_reduction=reduction)
    if setting["loss"] == "flow_grpo":
        coeff = setting.get("kl_to_ref_coeff")
        return FlowGRPOLoss(policy, clip_epsilon=0.2, score_reduction=reduction,
                            reference_actor=reference if coeff is not None else None, kl_to_ref_coeff=coeff)
    return TrajectoryMatchingLoss(policy, beta=1.0, standardize_rewards=True, score_reduction=reduction)


def make_collector(args, setting: dict, policy, reward, seed: int):
    """All ten prompts every iteration (groups in order), K images per prompt."""
    prompts = torch.arange(DIGIT_NUM_CLASSES)
    generator = torch.Generator().manual_seed(1000 * seed + 17)
    if setting["collector"] == "independent":
        collector = IndependentGroupCollector(policy, reward, group_size=args.group_size, contexts=prompts,
                                              total_groups=args.iterations * len(prompts), generator=generator)
    else:
        steps, levels = args.steps, args.levels
        scheduler = {
            "coarse_to_fine": lambda: CoarseToFineScheduler(steps, levels, seed=seed),
            "random_window": lambda: RandomWindowScheduler(steps, levels, success=0.3, seed=seed),
            "fixed": lambda: FixedScheduler([round(i * steps / levels) for i in range(levels)], steps),
        }[setting["collector"]]()
        collector = TreeCollector(policy, prompts, reward_fn=reward, branch_factor=args.branch_factor,
                                  scheduler=scheduler, total_groups=args.iterations * len(prompts),
                                  generator=generator)
    return collector.set_keys(reward_context="label")  # the rewards read the prompt at "label"


@torch.no_grad()
def evaluate(args, policy, rewards: dict, seed: int) -> dict:
    """``eval_samples`` images per prompt from the same noise for every row of a seed."""
    prompts = torch.arange(DIGIT_NUM_CLASSES).repeat_interleave(args.eval_samples)
    images, _ = policy.sample(prompts, generator=torch.Generator().manual_seed(10_000 + seed))
    correctness = rewards["correctness"].score(images, prompts)
    stroke = rewards["stroke"].score(images)
    task, other = {"correctness": (correctness, stroke), "preference": (stroke, correctness),
                   "mix": (0.25 * correctness + 0.75 * stroke, correctness)}[args.reward]
    groups = images.reshape(DIGIT_NUM_CLASSES, args.eval_samples, *DIGIT_IMAGE_SHAPE)
    diversity = diversity_summary(groups, rewards["correctness"].features(groups),
                                  duplicate_threshold=DUPLICATE_THRESHOLD)
    shown = groups[list(SAMPLE_PROMPTS), :3]
    return {"task_reward": task.mean().item(), "other_reward": other.mean().item(),
            "correctness": correctness.mean().item(), "stroke": stroke.mean().item(), **diversity,
            "samples": shown.tolist()}


def train(args, name: str, setting: dict, velocity, classifier, seed: int, logger: CSVLogger,
          checkpoint: ExperimentCheckpoint) -> dict:
    run = f"{name}/seed{seed}"
    policy, trainable, reference = make_policy(args, velocity, seed)
    loss_module = make_loss(setting, policy, reference)
    optimizer = torch.optim.Adam(trainable, lr=args.lr)
    rewards = make_rewards(args, classifier, args.iterations)
    data = make_collector(args, setting, policy, rewards["training"], seed)
    curve, times, start = [], [], 0
    if (saved := checkpoint.progress(run)) is not None:
        state, start = saved["state"], saved["iteration"]
        loss_module.load_state_dict(state["loss"]), optimizer.load_state_dict(state["optimizer"])
        data.load_state_dict(state["collector"])
        curve, times = state["curve"], state["times"]
        checkpoint.restore_random_state(run)
    mix = rewards["training"] if isinstance(rewards["training"], ScheduledRewardMix) else None
    if mix is not None:
        mix.set_iteration(data.iteration)  # the reward schedule follows the collector's iteration
    progress = tqdm(data, total=args.iterations, initial=start, desc=f"{name} seed {seed}", leave=False,
                    disable=None)
    tick = (time.perf_counter(), time.process_time())
    for iteration, batch in enumerate(progress, start):
        out = train_step(loss_module, optimizer, batch, num_epochs=setting.get("num_epochs", 1))
        # collection + update (checkpointing excluded): wall-clock and CPU seconds of this process
        times.append([time.perf_counter() - tick[0], time.process_time() - tick[1]])
        row = {"reward": batch["trajectories", "episode_reward"].mean().item(), "loss": out["loss"].item()}
        for key in ("policy_entropy", "policy_max_prob", "kl_to_ref"):
            if key in out.keys():
                row[key] = out[key].item()
        curve.append(row)
        for key, value in row.items():
            logger.log_scalar(f"{name}/seed{seed}/{key}", value, step=iteration)
        if mix is not None:
            mix.set_iteration(iteration + 1)
        checkpoint.save_progress(run, iteration + 1, lambda: {"loss": loss_module.state_dict(),
                                                              "optimizer": optimizer.state_dict(),
                                                              "collector": data.state_dict(), "curve": curve,
                                                              "times": times})
        tick = (time.perf_counter(), time.process_time())
    result = evaluate(args, policy, rewards, seed)
    # Medians over iterations (robust to the first iteration's warm-up); on a shared machine the CPU
    # time is the measure to compare (the wall-clock time includes waiting for a core).
    result["time_per_iteration_s"] = sorted(wall for wall, _ in times)[len(times) // 2]
    result["time_per_iteration_cpu_s"] = sorted(cpu for _, cpu in times)[len(times) // 2]
    for key in ("policy_entropy", "policy_max_prob"):
        values = [row[key] for row in curve if key in row]
        result[key] = sum(values) / len(values) if values else None
    result["curve"] = curve
    return result


stats = seed_statistics  # None where a row has no such value


def relative_times(rows: dict, column: str) -> dict:
    """Each trained row's mean time per iteration over Flow-GRPO's (the paper: tree rows 0.57x)."""
    reference = rows.get("flow_grpo", {}).get(column, {}).get("mean")
    return {name: row[column]["mean"] / reference for name, row in rows.items()
            if reference and row[column]["mean"] is not None}


def write_table(args, rows: dict, relative: dict) -> None:
    def cell(summary, digits=3):
        if summary["mean"] is None:
            return "-"
        return f"{summary['mean']:.{digits}f} ± {summary['std']:.{digits}f}"

    lines = [f"T2I digits ({args.model}{f', LoRA r={args.lora}' if args.lora else ''}), reward `{args.reward}`, "
             f"{args.seeds} seed(s), {args.iterations} iterations, K={args.group_size}, {args.steps} steps", "",
             "| Method | CPU time / iter (s) | vs Flow-GRPO | Task reward ↑ | Other reward ↑ | Latent div. ↑ | "
             "Feature div. ↑ | Near-dup. ↓ | Policy entropy |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, row in rows.items():
        ratio = relative.get(name)
        lines.append(f"| {name} | {cell(row['time_per_iteration_cpu_s'], 2)} "
                     f"| {'-' if ratio is None else f'{ratio:.2f}x'} "
                     f"| {cell(row['task_reward'])} | {cell(row['other_reward'])} | {cell(row['latent_diversity'])} "
                     f"| {cell(row['feature_diversity'])} | {cell(row['near_duplicate_rate'])} "
                     f"| {cell(row['policy_entropy'], 2)} |")
    (args.out / "table.md").write_text("\n".join(lines) + "\n")


def plot(args, results: dict) -> None:
    names = list(results)
    prompts, shown = len(SAMPLE_PROMPTS), 3
    fig, axes = plt.subplots(len(names), prompts * shown, figsize=(0.7 * prompts * shown + 1.5, 0.75 * len(names)),
                             squeeze=False)
    for row, name in enumerate(names):
        images = torch.tensor(results[name]["runs"][0]["samples"])  # [prompts, 3, 1, 8, 8], first seed
        for column in range(prompts * shown):
            axis = axes[row, column]
            axis.imshow(images[column // shown, column % shown, 0].clamp(-1, 1), cmap="gray_r", vmin=-1, vmax=1)
            axis.set_xticks([]), axis.set_yticks([])
            if row == 0 and column % shown == 1:
                axis.set_title(f'"{SAMPLE_PROMPTS[column // shown]}"', fontsize=8)
        axes[row, 0].set_ylabel(name, rotation=0, ha="right", va="center", fontsize=7)
    save_figure(fig, args.out / "samples.png", dpi=120)
    fig, axis = plt.subplots(figsize=(6, 3.2))
    for name in (n for n in names if results[n]["runs"][0]["curve"]):
        rewards = torch.tensor([[row["reward"] for row in run["curve"]] for run in results[name]["runs"]])
        axis.plot(rewards.mean(0), label=name)
    axis.set(xlabel="iteration", ylabel="training reward (batch mean)")
    axis.legend(fontsize=6)
    save_figure(fig, args.out / "curves.png", dpi=120)


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    logger = CSVLogger(exp_name="t2i_digits", log_dir=str(args.out))
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()
    classifier = load_or_train_digit_classifier(cache_dir(args))
    velocity = pretrained_velocity(args)
    results = {name: {"setting": ROWS[name], "runs": []} for name in args.rows}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for name in args.rows:
            if (run := checkpoint.finished(f"{name}/seed{seed}")) is None:
                if ROWS[name] is None:  # base: the pre-trained model
                    policy, _, _ = make_policy(args, velocity, seed)
                    run = {**evaluate(args, policy, make_rewards(args, classifier, 1), seed), "curve": [],
                           "time_per_iteration_s": None, "time_per_iteration_cpu_s": None, "policy_entropy": None,
                           "policy_max_prob": None}
                else:
                    run = train(args, name, ROWS[name], velocity, classifier, seed, logger, checkpoint)
                checkpoint.finish(f"{name}/seed{seed}", run)
            results[name]["runs"].append(run)
    rows = {name: {"setting": result["setting"], **{column: stats([run[column] for run in result["runs"]])
                                                    for column in COLUMNS}}
            for name, result in results.items()}
    relative = relative_times(rows, "time_per_iteration_s")
    relative_cpu = relative_times(rows, "time_per_iteration_cpu_s")
    plot(args, results)
    write_table(args, rows, relative_cpu)
    metrics = {"config": script_config(args), "seconds": time.perf_counter() - started,
               "classifier_heldout_accuracy": classifier.heldout_accuracy,
               "duplicate_threshold": DUPLICATE_THRESHOLD, "rows": rows,
               "time_per_iteration_vs_flow_grpo": relative, "time_per_iteration_cpu_vs_flow_grpo": relative_cpu}
    write_json(args.out / "metrics.json", metrics, indent=2)
    print(f"T2I digits ({args.model}), reward {args.reward}, {args.seeds} seed(s), {args.iterations} iterations, "
          f"{metrics['seconds']:.0f} s")
    print(f"{'row':24s} {'cpu s/it':>8s} {'vs GRPO':>7s} {'wall s/it':>9s} {'task':>6s} {'other':>6s} {'latent':>7s} "
          f"{'feature':>7s} "
          f"{'dup':>5s} {'p-ent':>6s}")
    for name, row in rows.items():
        def value(column, digits=3):
            mean = row[column]["mean"]
            return "-" if mean is None else f"{mean:.{digits}f}"
        ratio = relative_cpu.get(name)
        print(f"{name:24s} {value('time_per_iteration_cpu_s', 2):>8s} {'-' if ratio is None else f'{ratio:.2f}x':>7s} "
              f"{value('time_per_iteration_s', 2):>9s} "
              f"{value('task_reward'):>6s} {value('other_reward'):>6s} {value('latent_diversity'):>7s} "
              f"{value('feature_diversity'):>7s} {value('near_duplicate_rate'):>5s} "
              f"{value('policy_entropy', 2):>6s}")
    print(f"wrote {args.out / 'metrics.json'}, table.md, samples.png, curves.png")


if __name__ == "__main__":
    main()
