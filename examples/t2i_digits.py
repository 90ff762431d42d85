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

Each row is a method setting in the language of ``torchrl_tmpo.experiments.method_loss`` (``loss`` in
``reward_max`` / ``tmpo`` / ``tmpo_recommended`` / ``trajectory_balance``, ``beta``, ``kl_budget``,
``kl_target``, ``trust_region``, ``kl_to_ref_coeff``, ``loss_kwargs``, ...) plus this script's keys:
``collector`` (``independent``, ``coarse_to_fine``, ``random_window`` or ``fixed``; required),
``num_epochs`` (optimizer epochs per batch, default 1) and ``replay`` (``{"capacity": C, "groups": n}``:
``n`` groups replayed from the last ``C`` beside each fresh batch). ``--settings JSON`` adds rows
(``{"name": setting, ...}``) that ``--rows`` then accepts by name, beside these rows and the
benchmark's named rows, which are not in the default ``--rows``:

* ``matching_kl_budget``: coarse-to-fine tree, ``tmpo_recommended`` with ``kl_budget=DEFAULT_KL_BUDGET``;
* ``matching_kl_budget_trust_region``: the same with ``trust_region=DEFAULT_TRUST_REGION``, 4 epochs per batch;
* ``reward_max_adaptive_kl``: independent samples, ``reward_max`` with ``kl_target=DEFAULT_KL_BUDGET``;
* ``trajectory_balance_replay``: coarse-to-fine tree, ``trajectory_balance`` with ``kl_budget=DEFAULT_KL_BUDGET``
  and replay ``{"capacity": 40, "groups": 10}`` (the last 4 batches' groups, 10 replayed per batch of 10).

Reward protocols (``--reward``): ``correctness`` (``DigitCorrectnessReward``: a classifier's
probability of the prompted digit, GenEval's role), ``preference`` (``StrokeReward``: stroke
thickness, PickScore's role) and ``mix`` (``ScheduledRewardMix``, 3:1 -> 1:3). ``task_reward`` is
the trained reward (for ``mix``, the mix at its final 1:3 weights), ``other_reward`` the other one
(stroke for ``correctness``; correctness for ``preference`` and ``mix``). ``--lora RANK``
trains peft adapters only, with the adapter-disabled model as the reference.

    python examples/t2i_digits.py --out runs/t2i_digits                     # 3 seeds, ~12 min (one thread)
    python examples/t2i_digits.py --quick --out runs/t2i_digits_quick       # < 2 min
    python examples/t2i_digits.py --model sd3-tiny --lora 4 --reward mix --out runs/t2i_sd3_lora
    python examples/t2i_digits.py --device cuda --dtype bfloat16 --logger tensorboard --out runs/t2i_digits_bf16
    python examples/t2i_digits.py --quick --rows base matching_kl_budget mine \
        --settings '{"mine": {"collector": "coarse_to_fine", "loss": "tmpo_recommended", "beta": 3.0}}'

Writes ``metrics.json`` (per row: wall-clock and CPU time per iteration, task and other reward, latent and feature
diversity, near-duplicate rate, policy entropy, ``kl_to_start``; mean, spread and per-seed values), ``table.md``,
``samples.png`` (3 prompts x rows x 3 samples), ``curves.png``, the curves (``--logger``: TorchRL's
CSV logs by default, or TensorBoard, W&B or MLflow, offline; per update ``<row>/seed<seed>/reward``,
``loss`` and, where the loss reports them, ``policy_entropy``, ``policy_max_prob``, ``kl_to_ref``) and
``checkpoint.pt`` (``--resume`` continues a killed run). ``--device`` places the policy, the reference,
the classifier and the batches (default: cuda when available; the pre-training, cached under
``--cache`` and shared by every device, runs on the CPU); ``--dtype bfloat16`` (or ``float16``)
autocasts the diffusers transformer only: the sampler's log-densities and the losses' group
statistics stay float32. ``kl_to_start`` is the path KL (nats per
image) of the trained policy to the pre-trained one, ``mean(s_trained - s_base)`` over the evaluation
samples (``s``: the sum of a sample's transition log-densities; 0 for ``base``).

Each trained run's final policy is saved under ``OUT/policies/<row>_seed<seed>/`` (safetensors weights +
``policy.json``, rebuilt by ``torchrl_tmpo.experiments.t2i_digits:digit_flow_policy``; with ``--lora`` also the
adapters in peft's format under ``adapter/``), with its method, seed, setting and metrics as metadata.
Loading and sampling one is one line::

    policy = load_policy("runs/t2i_digits/policies/tmpo_recommended_seed0"); images, _ = policy.sample(torch.arange(10))

(``from torchrl_tmpo.trainers import load_policy``).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchrl.record.loggers import Logger  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo.collectors import CoarseToFineScheduler, FixedScheduler, IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.collectors import RandomWindowScheduler, TreeCollector  # noqa: E402
from torchrl_tmpo.rewards import DIGIT_IMAGE_SHAPE, DIGIT_NUM_CLASSES, DigitCorrectnessReward  # noqa: E402
from torchrl_tmpo.rewards import ScheduledRewardMix, StrokeReward  # noqa: E402
from torchrl_tmpo.rewards import load_or_train_digit_classifier  # noqa: E402
from torchrl_tmpo.modules import AdapterDisabledReference, DiffusersVelocity, lora_parameters  # noqa: E402
from torchrl_tmpo.objectives import DEFAULT_KL_BUDGET, DEFAULT_TRUST_REGION  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, save_figure  # noqa: E402
from torchrl_tmpo.experiments import method_loss, method_replay_buffer  # noqa: E402
from torchrl_tmpo.experiments import add_device_arguments, add_logger_argument, make_logger  # noqa: E402
from torchrl_tmpo.experiments import script_config, seed_statistics, write_json  # noqa: E402
from torchrl_tmpo.experiments.device import autocast_dtype, seeded_generator  # noqa: E402
from torchrl_tmpo.experiments.t2i_digits import DIGIT_DUPLICATE_THRESHOLD, DIGIT_POLICY_BUILDER  # noqa: E402
from torchrl_tmpo.experiments.t2i_digits import digit_diversity, digit_flow_policy, sample_digit_evaluation  # noqa: E402
from torchrl_tmpo.experiments.t2i_digits import save_lora_adapter  # noqa: E402
from torchrl_tmpo.experiments.digit_base_model import pretrained_digit_velocity  # noqa: E402
from torchrl_tmpo.toys import GaussianStepActor  # noqa: E402
from torchrl_tmpo.trainers import replay_train_step, save_policy, train_step  # noqa: E402

# Flow-GRPO + KL: the setting examples/frontier.py chose on WallDetour's tuning seeds (KL coefficient 10,
# 4 optimizer epochs per batch; docs/findings.md, section 7). Not re-tuned for images.
KL_COEFF = 10.0
KL_EPOCHS = 4
SAMPLE_PROMPTS = (2, 5, 8)  # the prompts shown in samples.png
# The setting keys this script reads itself (method_loss reads the others).
SCRIPT_SETTING_KEYS = ("collector", "num_epochs", "replay")
COLLECTORS = ("independent", "coarse_to_fine", "random_window", "fixed")
PAPER_TMPO = {"loss": "tmpo", "beta": 1.0, "standardize": True}  # Uni-TMPO's paper target, standardized rewards
ROWS = {  # the default --rows (the README's table)
    "base": None,
    "flow_grpo": {"collector": "independent", "loss": "reward_max"},
    "flow_grpo_kl": {"collector": "independent", "loss": "reward_max", "kl_to_ref_coeff": KL_COEFF,
                     "num_epochs": KL_EPOCHS},
    "tree_grpo": {"collector": "random_window", "loss": "reward_max"},
    "tmpo": {"collector": "coarse_to_fine", **PAPER_TMPO},
    "tmpo_recommended": {"collector": "coarse_to_fine", "loss": "tmpo_recommended"},
    "matching_random_window": {"collector": "random_window", **PAPER_TMPO},
    "matching_fixed_levels": {"collector": "fixed", **PAPER_TMPO},
    "tmpo_score_mean": {"collector": "coarse_to_fine", **PAPER_TMPO, "loss_kwargs": {"score_reduction": "mean"}},
}
# Replay for trajectory balance: the groups of the last 4 batches (10 prompts each), 10 of them replayed
# beside each fresh batch of 10 (half of every update replayed).
REPLAY = {"capacity": 40, "groups": 10}
BENCHMARK_ROWS = {  # the benchmark's named rows (examples/benchmark.py): run them with --rows
    "matching_kl_budget": {"collector": "coarse_to_fine", "loss": "tmpo_recommended", "kl_budget": DEFAULT_KL_BUDGET},
    "matching_kl_budget_trust_region": {"collector": "coarse_to_fine", "loss": "tmpo_recommended",
                                        "kl_budget": DEFAULT_KL_BUDGET, "trust_region": DEFAULT_TRUST_REGION,
                                        "num_epochs": 4},
    "reward_max_adaptive_kl": {"collector": "independent", "loss": "reward_max", "kl_target": DEFAULT_KL_BUDGET},
    "trajectory_balance_replay": {"collector": "coarse_to_fine", "loss": "trajectory_balance",
                                  "kl_budget": DEFAULT_KL_BUDGET, "replay": REPLAY},
}
COLUMNS = ("time_per_iteration_s", "time_per_iteration_cpu_s", "task_reward", "other_reward", "latent_diversity",
           "feature_diversity", "near_duplicate_rate", "correctness", "stroke", "policy_entropy", "policy_max_prob",
           "kl_to_start")


def check_setting(setting) -> None:
    """Refuses a setting this script cannot run, naming the key: its script keys here, the rest via method_loss."""
    if not isinstance(setting, dict):
        raise ValueError(f"a setting is a JSON object (dict), got {setting!r}.")
    if setting.get("collector") not in COLLECTORS:
        described = f"setting key 'collector' is {setting['collector']!r}" if "collector" in setting else \
            "the setting has no 'collector' key"
        raise ValueError(f"{described}; it must be one of {list(COLLECTORS)}.")
    epochs = setting.get("num_epochs", 1)
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise ValueError(f"setting key 'num_epochs' must be an integer >= 1, got {epochs!r}.")
    method_replay_buffer(setting, 0)
    # The loss's keys and values, on a toy actor (its own RNG: the run's random states stay untouched).
    with torch.random.fork_rng(devices=[]):
        method_loss(setting, GaussianStepActor(event_dim=2), script_keys=SCRIPT_SETTING_KEYS)


def row_setting(args, name: str):
    """The setting of a row: one of ROWS or BENCHMARK_ROWS, or given with --settings (None: base)."""
    return {**ROWS, **BENCHMARK_ROWS, **args.settings}[name]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/t2i_digits"))
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder of the pre-trained model and the classifier (default: OUT/cache)")
    parser.add_argument("--model", choices=["flux-tiny", "sd3-tiny", "mlp"], default="flux-tiny")
    parser.add_argument("--reward", choices=["correctness", "preference", "mix"], default="correctness")
    parser.add_argument("--rows", nargs="+", default=None,
                        help=f"rows to run, by name: of {list(ROWS)} (the default, followed by the --settings "
                             f"rows), {list(BENCHMARK_ROWS)} or --settings")
    parser.add_argument("--settings", default=None, metavar="JSON",
                        help='more rows, a JSON object name -> setting, e.g. \'{"mine": {"collector": '
                             '"coarse_to_fine", "loss": "tmpo_recommended", "beta": 3.0}}\'')
    parser.add_argument("--lora", type=int, default=None, metavar="RANK", help="train LoRA adapters of this rank only")
    add_script_arguments(parser, seeds=3, first_seed=0, iterations=(40, "RL updates (one collected batch each)"),
                         steps=(10, "denoising steps"), branch_factor=2,
                         levels=(3, "tree branch levels: K = branch_factor ** levels"),
                         noise_level=(0.7, "Flow-SDE a"), lr=3e-4, pretrain_updates=400, pretrain_batch=128,
                         eval_samples=(16, "evaluation samples per prompt"),
                         threads=(1, "torch threads (small models: 1 is fastest)"))
    parser.add_argument("--quick", action="store_true", help="a smoke run: 1 seed, 2 updates, short pre-training")
    add_device_arguments(parser, dtype=True)
    add_logger_argument(parser)
    ExperimentCheckpoint.add_arguments(parser, every=5)
    args = parser.parse_args()
    if args.lora is not None and args.model == "mlp":
        parser.error("--lora adapts a diffusers transformer: use --model flux-tiny or sd3-tiny.")
    if autocast_dtype(args.dtype) is not None and args.model == "mlp":
        parser.error(f"--dtype {args.dtype} autocasts the diffusers transformer: use --model flux-tiny or sd3-tiny "
                     "(the MLP runs in float32).")
    try:
        args.settings = {} if args.settings is None else json.loads(args.settings)
    except json.JSONDecodeError as error:
        parser.error(f"--settings is not valid JSON: {error}")
    if not isinstance(args.settings, dict):
        parser.error(f"--settings must be a JSON object of name -> setting, got {args.settings!r}.")
    for name, setting in args.settings.items():
        if name in ROWS:  # the README's rows keep their meaning; the benchmark rows may be redefined
            parser.error(f"--settings row {name!r} is already a row of this script: give it another name.")
        if setting is None:
            parser.error(f"--settings row {name!r}: a setting cannot be null (the base row is 'base').")
    if args.rows is None:
        args.rows = [*ROWS, *args.settings]
    known = [*ROWS, *BENCHMARK_ROWS, *args.settings]
    unknown = [name for name in args.rows if name not in known]
    if unknown:
        parser.error(f"--rows: unknown row(s) {unknown}; known rows: {known}.")
    if len(set(args.rows)) != len(args.rows):
        parser.error(f"--rows names a row twice: {args.rows}.")
    for name in args.rows:
        if (setting := row_setting(args, name)) is not None:
            try:
                check_setting(setting)
            except (TypeError, ValueError) as error:
                parser.error(f"row {name!r}: {error}")
    if args.quick:
        args.seeds, args.iterations, args.pretrain_updates, args.eval_samples = 1, 2, 30, 4
    args.group_size = args.branch_factor**args.levels
    return args


def cache_dir(args) -> Path:
    """``--cache``, or ``OUT/cache`` (kept out of the recorded config: it names this run's folder)."""
    return args.cache if args.cache is not None else args.out / "cache"


def pretrained_velocity(args) -> torch.nn.Module:
    """Flow matching on the digits (label -> image) at first use, then read from ``--cache``.

    On the CPU whatever ``--device``: the cache is shared by every run of the model (and device).
    """
    return pretrained_digit_velocity(cache_dir(args), args.model, updates=args.pretrain_updates,
                                     batch_size=args.pretrain_batch)


def make_rewards(args, classifier, total_iterations: int) -> dict:
    """The training reward of the protocol, and the two rewards the evaluation reads."""
    correctness = DigitCorrectnessReward(classifier, label_key="label", out_key="correctness")
    stroke = StrokeReward("thickness", out_key="stroke")
    training = {"correctness": correctness, "preference": stroke}.get(args.reward)
    if args.reward == "mix":
        training = ScheduledRewardMix([correctness, stroke], start_weights=(3.0, 1.0), end_weights=(1.0, 3.0),
                                      total_iterations=total_iterations, out_key="reward")
    return {"training": training, "correctness": correctness, "stroke": stroke}


def policy_config(args) -> dict:
    """The plain-data arguments of ``digit_flow_policy`` that rebuild this script's policy (saved with it)."""
    return {"model": args.model, "num_steps": args.steps, "noise_level": args.noise_level, "lora_rank": args.lora}


def make_policy(args, velocity: torch.nn.Module, seed: int):
    """The policy (a copy of the pre-trained model), its trainable parameters and its reference.

    The reference is the policy before post-training: a frozen copy, or with LoRA the policy with its
    adapters disabled. The losses that anchor read it, and ``kl_to_start`` is measured against it.
    """
    torch.manual_seed(seed)
    # Built on the CPU (the same initial adapters on every device), then moved to --device.
    policy = digit_flow_policy(**policy_config(args), velocity=copy.deepcopy(velocity)).to(args.device)
    for module in policy.modules():  # --dtype: the transformer under autocast (not saved with the policy)
        if isinstance(module, DiffusersVelocity):
            module.autocast_dtype = args.dtype
    if args.lora is not None:
        return policy, lora_parameters(policy), AdapterDisabledReference(policy)
    return policy, list(policy.parameters()), copy.deepcopy(policy).requires_grad_(False)


def make_loss(setting: dict, policy, reference):
    """The setting's loss (``method_loss``), anchored at ``reference`` where the setting anchors."""
    return method_loss(setting, policy, reference, script_keys=SCRIPT_SETTING_KEYS)


def policy_folder(args, name: str, seed: int) -> Path:
    return args.out / "policies" / f"{name}_seed{seed}"


def save_trained_policy(args, name: str, setting: dict, seed: int, policy, result: dict) -> Path:
    """``OUT/policies/<row>_seed<seed>/``: the weights and policy.json (and the peft adapter with --lora)."""
    metrics = {key: value for key, value in result.items()
               if value is None or (isinstance(value, (int, float)) and not isinstance(value, bool))}
    folder = save_policy(policy_folder(args, name, seed), policy, builder=DIGIT_POLICY_BUILDER,
                         config=policy_config(args),
                         metadata={"method": name, "seed": seed, "setting": setting, "metrics": metrics})
    if args.lora is not None:
        save_lora_adapter(policy, folder / "adapter")
    return folder


def restore_policy_folder(args, checkpoint: ExperimentCheckpoint, name: str, seed: int) -> None:
    """A finished run read from the checkpoint keeps its policy folder: a merged run's is copied here."""
    folder = policy_folder(args, name, seed)
    if (folder / "policy.json").is_file():
        return
    if checkpoint.copy_merged(folder.relative_to(args.out)) is None:
        print(f"warning: finished run {name}/seed{seed} has no saved policy in {folder} (finished by an older "
              "version of this script?)", file=sys.stderr)


def make_collector(args, setting: dict, policy, reward, seed: int):
    """All ten prompts every iteration (groups in order), K images per prompt."""
    prompts = torch.arange(DIGIT_NUM_CLASSES, device=args.device)
    # The tree draws its noise on its generator's device, then moves it: a CPU generator gives the same noise on
    # every device. Independent samples are drawn by the policy itself, from a generator on its device.
    generator = torch.Generator().manual_seed(1000 * seed + 17)
    if setting["collector"] == "independent":
        generator = seeded_generator(1000 * seed + 17, args.device)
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
def kl_to_start(policy, transitions, start_policy) -> float:
    """Mean ``s_policy - s_start`` over the samples: the path KL to the starting policy, nats per image.

    ``transitions`` were sampled by ``policy`` (their recorded log-densities are its own), so the mean
    of the path-score difference (each path's transition log-densities summed) is its Monte Carlo estimate.
    """
    recorded = transitions[policy.keys.log_prob]
    return (recorded - start_policy.log_prob(transitions)).sum(-1).mean().item()


@torch.no_grad()
def evaluate(args, policy, rewards: dict, seed: int, start_policy=None) -> dict:
    """``eval_samples`` images per prompt from the same noise for every row of a seed.

    ``kl_to_start``: the path KL to ``start_policy`` on these samples (None: the policy is the start, 0).
    """
    prompts, images, transitions = sample_digit_evaluation(policy, args.eval_samples, seed, args.device)
    kl = 0.0 if start_policy is None else kl_to_start(policy, transitions, start_policy)
    correctness = rewards["correctness"].score(images, prompts)
    stroke = rewards["stroke"].score(images)
    task, other = {"correctness": (correctness, stroke), "preference": (stroke, correctness),
                   "mix": (0.25 * correctness + 0.75 * stroke, correctness)}[args.reward]
    diversity = digit_diversity(images, rewards["correctness"], args.eval_samples)
    shown = images.reshape(DIGIT_NUM_CLASSES, args.eval_samples, *DIGIT_IMAGE_SHAPE)[list(SAMPLE_PROMPTS), :3]
    return {"task_reward": task.mean().item(), "other_reward": other.mean().item(),
            "correctness": correctness.mean().item(), "stroke": stroke.mean().item(), **diversity,
            "kl_to_start": kl, "samples": shown.tolist()}


def train(args, name: str, setting: dict, velocity, classifier, seed: int, logger: Logger,
          checkpoint: ExperimentCheckpoint) -> dict:
    run = f"{name}/seed{seed}"
    policy, trainable, reference = make_policy(args, velocity, seed)
    loss_module = make_loss(setting, policy, reference)
    optimizer = torch.optim.Adam(trainable, lr=args.lr)
    rewards = make_rewards(args, classifier, args.iterations)
    data = make_collector(args, setting, policy, rewards["training"], seed)
    replay = method_replay_buffer(setting, seed, device=args.device)
    trust_region = getattr(loss_module, "trust_region", None) is not None
    num_epochs = setting.get("num_epochs", 1)
    curve, times, start = [], [], 0
    if (saved := checkpoint.progress(run)) is not None:
        state, start = saved["state"], saved["iteration"]
        loss_module.load_state_dict(state["loss"]), optimizer.load_state_dict(state["optimizer"])
        data.load_state_dict(state["collector"])
        if replay is not None:
            replay.load_state_dict(state["replay"])
        curve, times = state["curve"], state["times"]
        checkpoint.restore_random_state(run)
    mix = rewards["training"] if isinstance(rewards["training"], ScheduledRewardMix) else None
    if mix is not None:
        mix.set_iteration(data.iteration)  # the reward schedule follows the collector's iteration
    progress = tqdm(data, total=args.iterations, initial=start, desc=f"{name} seed {seed}", leave=False,
                    disable=None)
    tick = (time.perf_counter(), time.process_time())
    for iteration, batch in enumerate(progress, start):
        if trust_region:  # the collecting policy's moments (and reference log-densities), before any update
            loss_module.cache_batch(batch)
        if replay is None:
            out = train_step(loss_module, optimizer, batch, num_epochs=num_epochs)  # then loss.after_batch()
        else:
            out = replay_train_step(loss_module, optimizer, batch, replay, num_epochs=num_epochs)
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
                                                              "times": times,
                                                              **({} if replay is None else
                                                                 {"replay": replay.state_dict()})})
        tick = (time.perf_counter(), time.process_time())
    result = evaluate(args, policy, rewards, seed, start_policy=reference)
    # Medians over iterations (robust to the first iteration's warm-up); on a shared machine the CPU
    # time is the measure to compare (the wall-clock time includes waiting for a core).
    result["time_per_iteration_s"] = sorted(wall for wall, _ in times)[len(times) // 2]
    result["time_per_iteration_cpu_s"] = sorted(cpu for _, cpu in times)[len(times) // 2]
    for key in ("policy_entropy", "policy_max_prob"):
        values = [row[key] for row in curve if key in row]
        result[key] = sum(values) / len(values) if values else None
    result["curve"] = curve
    save_trained_policy(args, name, setting, seed, policy, result)  # before the run is recorded as finished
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
    logger = make_logger(args, args.out, "t2i_digits")
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()
    classifier = load_or_train_digit_classifier(cache_dir(args)).to(args.device)  # the rewards score on --device
    velocity = pretrained_velocity(args)
    results = {name: {"setting": row_setting(args, name), "runs": []} for name in args.rows}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for name in args.rows:
            setting = row_setting(args, name)
            if (run := checkpoint.finished(f"{name}/seed{seed}")) is None:
                if setting is None:  # base: the pre-trained model
                    policy, _, _ = make_policy(args, velocity, seed)
                    run = {**evaluate(args, policy, make_rewards(args, classifier, 1), seed), "curve": [],
                           "time_per_iteration_s": None, "time_per_iteration_cpu_s": None, "policy_entropy": None,
                           "policy_max_prob": None}
                else:
                    run = train(args, name, setting, velocity, classifier, seed, logger, checkpoint)
                checkpoint.finish(f"{name}/seed{seed}", run)
            elif setting is not None:
                restore_policy_folder(args, checkpoint, name, seed)
            results[name]["runs"].append(run)
    rows = {name: {"setting": result["setting"], **{column: stats([run.get(column) for run in result["runs"]])
                                                    for column in COLUMNS}}
            for name, result in results.items()}
    relative = relative_times(rows, "time_per_iteration_s")
    relative_cpu = relative_times(rows, "time_per_iteration_cpu_s")
    plot(args, results)
    write_table(args, rows, relative_cpu)
    metrics = {"config": script_config(args), "seconds": time.perf_counter() - started,
               "classifier_heldout_accuracy": classifier.heldout_accuracy,
               "duplicate_threshold": DIGIT_DUPLICATE_THRESHOLD, "rows": rows,
               "time_per_iteration_vs_flow_grpo": relative, "time_per_iteration_cpu_vs_flow_grpo": relative_cpu}
    write_json(args.out / "metrics.json", metrics, indent=2)
    logger.shutdown()
    print(f"T2I digits ({args.model}), reward {args.reward}, {args.seeds} seed(s), {args.iterations} iterations, "
          f"{metrics['seconds']:.0f} s")
    print(f"{'row':24s} {'cpu s/it':>8s} {'vs GRPO':>7s} {'wall s/it':>9s} {'task':>6s} {'other':>6s} {'latent':>7s} "
          f"{'feature':>7s} "
          f"{'dup':>5s} {'p-ent':>6s} {'kl0':>6s}")
    for name, row in rows.items():
        def value(column, digits=3):
            mean = row[column]["mean"]
            return "-" if mean is None else f"{mean:.{digits}f}"
        ratio = relative_cpu.get(name)
        print(f"{name:24s} {value('time_per_iteration_cpu_s', 2):>8s} {'-' if ratio is None else f'{ratio:.2f}x':>7s} "
              f"{value('time_per_iteration_s', 2):>9s} "
              f"{value('task_reward'):>6s} {value('other_reward'):>6s} {value('latent_diversity'):>7s} "
              f"{value('feature_diversity'):>7s} {value('near_duplicate_rate'):>5s} "
              f"{value('policy_entropy', 2):>6s} {value('kl_to_start'):>6s}")
    print(f"wrote {args.out / 'metrics.json'}, table.md, samples.png, curves.png")


if __name__ == "__main__":
    main()
