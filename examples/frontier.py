"""Reward-vs-diversity frontiers: anchored trajectory matching against reward-max with a KL anchor.

The fair test of mode keeping. On each task every method family sweeps the one parameter
that trades reward for diversity, with ``num_epochs`` in {1, 4} (PPO-style reuse of each
collected batch), from the same start, with the same number of collected groups per run:

* ``matching_anchored``: ``TrajectoryMatchingLoss(target="anchored")`` on raw rewards, beta swept
  (fixed point ``pi_ref exp(beta R)``);
* ``reward_max_kl``: ``FlowGRPOLoss`` with Flow-GRPO's reference KL term, its coefficient swept;
* ``reward_max_kl_reward``: ``FlowGRPOLoss`` with the KL folded into the reward,
  ``R - c (s_old - s_ref)``, c swept over 1 / (the matching betas): the same fixed points;
* reference points, not swept: ``reward_max`` (plain ``FlowGRPOLoss``) and ``tmpo`` (the paper's
  settings: paper target, standardized rewards, beta 1).

Hyperparameters are chosen on the tuning seeds (100-102) by a rule fixed before any reported
seed was run (``SELECTION_RULE``): per family, the most diverse setting whose reward is within the
task's tolerance of the best ``reward_max`` setting; the frontier and the chosen settings are
reported on seeds 0-2. Each task runs its example script (``examples/wall_detour.py``,
``examples/five_modes_flow.py``) once per seed with the whole grid, ``--workers`` at a time.

    python examples/frontier.py --out runs/frontier                  # both tasks, ~60 min on 2 cores
    python examples/frontier.py --task five_modes --out runs/frontier
    python examples/frontier.py --quick --out runs/frontier_quick    # a smoke run
    python examples/frontier.py --device cuda --logger tensorboard --out runs/frontier_gpu

``--device`` and ``--logger`` are passed to every child (each logs its curves under its own ``--out``).

Writes ``metrics.json`` (one record per run: task, family, setting, seed, split, reward, diversity,
Block-Left success, wall time; per-setting mean and spread over the reported seeds; the chosen
settings), ``frontier_<task>.png`` (reward on x, diversity on y, one curve per family and
``num_epochs``, the start marked, chosen settings circled), ``group_size_<task>.png`` (the
finite-K check: the chosen matching setting with larger groups) and, for the toy,
``fixed_point_five_modes.png`` (distance of each anchored run to its predicted fixed point). ``--resume`` continues: every child run checkpoints into ``<out>/<task>/seed<S>``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo.experiments import add_device_arguments, add_logger_argument  # noqa: E402
from torchrl_tmpo.experiments import save_figure, script_config, seed_statistics, write_json  # noqa: E402
from torchrl_tmpo.experiments.child_process import run_child_script  # noqa: E402
from torchrl_tmpo.experiments.selection_rule import reward_floor, select_setting  # noqa: E402
from torchrl_tmpo.objectives import DEFAULT_TRUST_REGION  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent
TUNING_SEEDS, REPORT_SEEDS = (100, 101, 102), (0, 1, 2)
EPOCHS = (1, 4)
SELECTION_RULE = (
    "per family, on the tuning seeds: the setting with the highest mean diversity among those whose mean "
    "reward is at least the best reward_max setting's minus the task's tolerance (WallDetour: ID success "
    "- 0.01; five modes: 0.9 x reward); if none qualifies, the family's highest-reward setting. Ties: higher reward."
)

# The nats swept by the scale-free families (the same values on every task).
KL_BUDGETS = [0.01, 0.03, 0.1, 0.3]
BUDGET_BASE = {"loss": "tmpo_recommended", "trust_region": DEFAULT_TRUST_REGION, "loss_kwargs": {"kl_budget_scope": "batch"}}
BALANCE_BASE = {"loss": "trajectory_balance", "loss_kwargs": {"kl_budget_scope": "batch"}}
# family -> (swept parameter, values, base setting). Settings are the example scripts' JSON settings.
TASKS = {
    "wall_detour": {
        "script": "wall_detour.py",
        "reward": "ID success", "diversity": "route entropy",
        "tolerance": ("minus", 0.01),
        "families": {
            "reward_max": (None, [None], {"loss": "reward_max", "kernel": "flow_sde"}),
            "tmpo": (None, [None], {"loss": "tmpo", "kernel": "flow_sde", "beta": 1.0, "standardize": True}),
            "matching_anchored": ("beta", [1.0, 3.0, 10.0, 30.0],
                                  {"loss": "tmpo", "kernel": "flow_sde", "standardize": False, "target": "anchored"}),
            "reward_max_kl": ("kl_to_ref_coeff", [0.3, 1.0, 3.0, 10.0], {"loss": "reward_max", "kernel": "flow_sde"}),
            "reward_max_kl_reward": ("kl_in_reward_coeff", [1.0, 0.3, 0.1, 0.03],
                                     {"loss": "reward_max", "kernel": "flow_sde"}),
            # The scale-free knobs, in nats (one temperature per batch; the trust region acts with 4 epochs).
            "matching_kl_budget": ("kl_budget", KL_BUDGETS, {**BUDGET_BASE, "kernel": "flow_sde"}),
            "reward_max_adaptive_kl": ("kl_target", KL_BUDGETS, {"loss": "reward_max", "kernel": "flow_sde"}),
            "trajectory_balance": ("kl_budget", KL_BUDGETS, {**BALANCE_BASE, "kernel": "flow_sde"}),
        },
        "group_size": 8, "other_group_sizes": (32, 64),
    },
    "five_modes": {
        "script": "five_modes_flow.py",
        "reward": "mean reward", "diversity": "mode entropy",
        "tolerance": ("times", 0.9),
        "families": {
            "reward_max": (None, [None], {"loss": "reward_max"}),
            "tmpo": (None, [None], {"loss": "tmpo"}),
            # Grids placed on tuning seed 100 (beta 10 does not move in 300 updates, beta 30 collapses).
            "matching_anchored": ("beta", [10.0, 15.0, 20.0, 30.0],
                                  {"loss": "tmpo", "standardize": False, "target": "anchored"}),
            "reward_max_kl": ("kl_to_ref_coeff", [0.1, 0.3, 1.0, 3.0], {"loss": "reward_max"}),
            "reward_max_kl_reward": ("kl_in_reward_coeff", [0.1, 0.067, 0.05, 0.033], {"loss": "reward_max"}),
            "matching_kl_budget": ("kl_budget", KL_BUDGETS, BUDGET_BASE),
            "reward_max_adaptive_kl": ("kl_target", KL_BUDGETS, {"loss": "reward_max"}),
            "trajectory_balance": ("kl_budget", KL_BUDGETS, BALANCE_BASE),
        },
        "group_size": 16, "other_group_sizes": (64, 128),
    },
}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/frontier"))
    parser.add_argument("--task", choices=[*TASKS, "all"], default="all")
    parser.add_argument("--families", nargs="+", default=None,
                        help="run these families only (default: all; reward_max is required, the group-size check "
                             "needs matching_anchored)")
    parser.add_argument("--workers", type=int, default=2, help="child runs at a time (one thread each)")
    parser.add_argument("--resume", action="store_true", help="continue from the children's checkpoints")
    parser.add_argument("--quick", action="store_true", help="smoke run: one seed per split, two values per family")
    parser.add_argument("--lr-five-modes", type=float, default=3e-3,
                        help="learning rate of every five-mode run (chosen on the tuning seeds)")
    add_device_arguments(parser)  # passed to the children
    add_logger_argument(parser)  # the children's logger
    args = parser.parse_args()
    args.tasks = list(TASKS) if args.task == "all" else [args.task]
    if args.families is not None:
        known = sorted({family for spec in TASKS.values() for family in spec["families"]})
        if unknown := sorted(set(args.families) - set(known)):
            parser.error(f"unknown families {unknown}; known: {known}")
        if "reward_max" not in args.families:
            parser.error("--families must include reward_max: the selection rule measures against it")
    args.tuning_seeds, args.report_seeds = (TUNING_SEEDS[:1], REPORT_SEEDS[:1]) if args.quick else \
        (TUNING_SEEDS, REPORT_SEEDS)
    return args


def grid(task: str, quick: bool, families: list[str] | None = None) -> dict[str, dict]:
    """Setting name -> {family, parameter, value, num_epochs, setting} for one task."""
    settings = {}
    for family, (parameter, values, base) in TASKS[task]["families"].items():
        if families is not None and family not in families:
            continue
        for value in values[:2] if quick else values:
            for epochs in EPOCHS:
                setting = {**base, "num_epochs": epochs, **({parameter: value} if parameter else {})}
                label = "beta" if parameter == "beta" else "coef"
                name = family + (f"_{label}{value:g}" if parameter else "") + f"_e{epochs}"
                settings[name] = {"family": family, "parameter": parameter, "value": value,
                                  "num_epochs": epochs, "setting": setting}
    return settings


def child_command(args, task: str, seed: int, settings: dict[str, dict], out: Path) -> list[str]:
    command = [sys.executable, str(EXAMPLES / TASKS[task]["script"]), "--out", str(out),
               "--device", str(args.device), "--logger", args.logger]
    if args.resume:
        command.append("--resume")
    if task == "wall_detour":
        command += ["--seeds", "1", "--first-seed", str(seed), "--methods", *settings,
                    "--settings", json.dumps({name: entry["setting"] for name, entry in settings.items()})]
        if args.quick:
            command.append("--quick")
    else:
        command += ["--seed", str(seed), "--lr", str(args.lr_five_modes),
                    "--settings", json.dumps([entry["setting"] for entry in settings.values()])]
        if args.quick:
            command += ["--updates", "3", "--pretrain-updates", "20", "--eval-samples", "200", "--eval-every", "1",
                        "--reference-noises", "4", "--completions-per-noise", "100"]
    return command


def read_child(task: str, out: Path, settings: dict[str, dict]) -> tuple[list[dict], dict]:
    """One record per setting of a finished child, and the start's (SFT / base) numbers."""
    if task == "wall_detour":
        metrics = json.loads((out / "metrics.json").read_text())
        methods, seconds = metrics["methods"], metrics["seconds_per_run"]

        def numbers(name):
            summary = methods[name]
            return {"reward": summary["id_success"]["mean"], "diversity": summary["route_entropy"]["mean"],
                    "left_mass": summary["left_mass"]["mean"],
                    "block_left_success": summary["block_left_success"]["mean"]}

        records = [{"setting_name": name, **numbers(name), "seconds": seconds[name][0]} for name in settings]
        return records, numbers("sft")
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    records = [{"setting_name": name, "reward": row["reward"], "diversity": row["mode_entropy"],
                "modes_kept": row["modes_kept"], "mode_mass": row["mode_mass"], "seconds": row["seconds"],
                "predicted_fixed_point": row.get("predicted_fixed_point"),
                "history": {key: row["history"][key] for key in ("update", "mode_mass", "reward")}}
               for name, row in zip(settings, rows)]
    history = rows[0]["history"]
    return records, {"reward": history["reward"][0], "diversity": history["mode_entropy"][0],
                     "mode_mass": history["mode_mass"][0]}


def summarize(records: list[dict]) -> dict:
    """Mean and spread (population std over seeds) of each numeric field."""
    out = {}
    for key in ("reward", "diversity", "block_left_success", "left_mass", "modes_kept", "seconds"):
        values = [r[key] for r in records if key in r]
        if values:
            out[key] = seed_statistics(values)
    if "mode_mass" in records[0]:
        out["mode_mass"] = torch.tensor([r["mode_mass"] for r in records]).mean(0).tolist()
    predicted = [r["predicted_fixed_point"] for r in records if r.get("predicted_fixed_point")]
    if predicted:  # the population fixed point pi_ref exp(beta R), averaged over seeds
        out["predicted_fixed_point"] = {
            "beta": predicted[0]["beta"],
            "mode_mass": torch.tensor([p["mode_mass"] for p in predicted]).mean(0).tolist(),
            "reward": sum(p["reward"] for p in predicted) / len(predicted),
            "mode_entropy": sum(p["mode_entropy"] for p in predicted) / len(predicted),
        }
    return out


def choose(task: str, tuning: dict[str, dict], settings: dict[str, dict]) -> dict[str, str]:
    """SELECTION_RULE on the tuning seeds' summaries: family -> chosen setting name."""
    best = max(tuning[name]["reward"]["mean"] for name, e in settings.items() if e["family"] == "reward_max")
    floor = reward_floor(best, TASKS[task]["tolerance"])
    chosen = {}
    for family in TASKS[task]["families"]:
        names = [name for name, e in settings.items() if e["family"] == family]
        if names:  # absent: not among --families
            chosen[family] = select_setting({name: {"reward": tuning[name]["reward"]["mean"],
                                                    "diversity": tuning[name]["diversity"]["mean"]}
                                             for name in names}, floor)
    return chosen


def plot_frontier(task: str, report: dict[str, dict], settings: dict[str, dict], start: dict, chosen: dict,
                  path: Path) -> None:
    """Two panels: every setting, and a zoom on the settings that kept at least half the start's diversity."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    colors = dict(zip(TASKS[task]["families"], ["k", "tab:gray", "tab:blue", "tab:red", "tab:orange", "tab:green",
                                                "tab:purple", "tab:brown"]))
    for axis in axes:
        for family in TASKS[task]["families"]:
            for epochs, style in zip(EPOCHS, ("-", "--")):
                names = [n for n, e in settings.items() if e["family"] == family and e["num_epochs"] == epochs]
                x = [report[n]["reward"]["mean"] for n in names]
                y = [report[n]["diversity"]["mean"] for n in names]
                axis.errorbar(x, y, xerr=[report[n]["reward"]["std"] for n in names],
                              yerr=[report[n]["diversity"]["std"] for n in names], ls=style, marker="o", ms=4,
                              color=colors[family], capsize=2, lw=1, label=f"{family}, {epochs} epoch(s)")
                for name in names:
                    if settings[name]["parameter"]:
                        axis.annotate(f"{settings[name]['value']:g}", (report[name]["reward"]["mean"],
                                                                       report[name]["diversity"]["mean"]), fontsize=6)
        for name in chosen.values():
            axis.scatter(report[name]["reward"]["mean"], report[name]["diversity"]["mean"], s=160,
                         facecolors="none", edgecolors="green", lw=1.5)
        axis.scatter([start["reward"]], [start["diversity"]], marker="*", s=180, c="green", label="start (SFT / base)")
        axis.set(xlabel=f"{TASKS[task]['reward']} (seeds {REPORT_SEEDS[0]}-{REPORT_SEEDS[-1]})",
                 ylabel=TASKS[task]["diversity"])
    diverse = [n for n in settings if report[n]["diversity"]["mean"] >= 0.5 * start["diversity"]]
    if diverse:
        rewards = [report[n]["reward"]["mean"] for n in diverse] + [start["reward"]]
        margin = 0.1 * (max(rewards) - min(rewards)) + 1e-3
        axes[1].set(xlim=(min(rewards) - margin, max(rewards) + margin), ylim=(0.45 * start["diversity"], 1.02))
    axes[0].set_title(f"{task}: every setting, mean ± std over the reported seeds; circled: chosen on seeds "
                      f"{TUNING_SEEDS[0]}-{TUNING_SEEDS[-1]}", fontsize=8)
    axes[1].set_title("zoom: settings that kept at least half the start's diversity (labels: swept value)",
                      fontsize=8)
    axes[0].legend(fontsize=6, loc="best")
    save_figure(fig, path, dpi=130)


def fixed_point_convergence(records: list[dict]) -> dict[str, dict]:
    """Per anchored setting (reported seeds): total-variation distance between the measured mode
    masses and the predicted fixed point's, at every evaluation: does reuse get there faster?"""
    out = {}
    for record in records:
        predicted = record.get("predicted_fixed_point")
        if record["split"] != "report" or not predicted:
            continue
        target = torch.tensor(predicted["mode_mass"])
        distance = [0.5 * (torch.tensor(mass) - target).abs().sum().item() for mass in record["history"]["mode_mass"]]
        entry = out.setdefault(record["setting_name"], {"update": record["history"]["update"], "per_seed": []})
        entry["per_seed"].append(distance)
    for entry in out.values():
        entry["mean"] = torch.tensor(entry["per_seed"]).mean(0).tolist()
    return out


def plot_convergence(task: str, convergence: dict, settings: dict, path: Path) -> None:
    fig, axis = plt.subplots(figsize=(6.4, 4))
    for name, entry in convergence.items():
        style = "-" if settings[name]["num_epochs"] == 1 else "--"
        axis.plot(entry["update"], entry["mean"], style, label=name)
    axis.set(xlabel="update", ylabel="TV(measured, predicted) over the five modes",
             title=f"{task}: distance to the predicted fixed point pi_ref exp(beta R) (reported seeds)")
    axis.title.set_fontsize(8)
    axis.legend(fontsize=5)
    save_figure(fig, path, dpi=130)


def plot_group_size(task: str, group_size: dict, path: Path) -> None:
    sizes = [int(name.removeprefix("group_size")) for name in group_size]
    fig, axes = plt.subplots(1, 2, figsize=(7, 3))
    for axis, key in zip(axes, ("reward", "diversity")):
        axis.errorbar(sizes, [e[key]["mean"] for e in group_size.values()],
                      yerr=[e[key]["std"] for e in group_size.values()], marker="o", capsize=3)
        axis.set(xscale="log", xlabel="group size K (same trajectories per batch)",
                 ylabel=TASKS[task][key], title=f"{task}: chosen matching setting")
        axis.title.set_fontsize(8)
    save_figure(fig, path, dpi=130)


def group_size_settings(task: str, chosen_setting: dict) -> dict[str, dict]:
    """The chosen matching setting at larger group sizes (same trajectories per batch): the finite-K check.

    With one context per batch (the five-mode toy) the largest size normalizes the target over every
    trajectory that shares the context.
    """
    return {f"group_size{size}": {"family": "matching_anchored", "parameter": "group_size", "value": size,
                                  "num_epochs": chosen_setting["num_epochs"],
                                  "setting": {**chosen_setting, "group_size": size}}
            for size in TASKS[task]["other_group_sizes"]}


def run_task(args, task: str, pool: ThreadPoolExecutor) -> dict:
    task_dir = args.out / task
    settings = grid(task, args.quick, args.families)
    jobs = {(split, seed): pool.submit(run_child_script, child_command(args, task, seed, settings, task_dir / f"seed{seed}"),
                                       task_dir / f"seed{seed}.log")
            for split, seeds in (("tuning", args.tuning_seeds), ("report", args.report_seeds)) for seed in seeds}
    for future in tqdm(as_completed(jobs.values()), total=len(jobs), desc=f"{task} seeds", disable=None):
        future.result()
    records, starts = [], {}
    for (split, seed) in jobs:
        child_records, starts[seed] = read_child(task, task_dir / f"seed{seed}", settings)
        for record in child_records:
            entry = settings[record["setting_name"]]
            records.append({"task": task, "split": split, "seed": seed, "family": entry["family"],
                            "parameter": entry["parameter"], "value": entry["value"],
                            "num_epochs": entry["num_epochs"], "setting": entry["setting"], **record})

    def per_setting(split):
        return {name: summarize([r for r in records if r["split"] == split and r["setting_name"] == name])
                for name in settings}

    tuning, report = per_setting("tuning"), per_setting("report")
    chosen = choose(task, tuning, settings)
    start = {key: torch.tensor([starts[s][key] for s in args.report_seeds]).mean().item()
             for key in ("reward", "diversity")}
    plot_frontier(task, report, settings, start, chosen, args.out / f"frontier_{task}.png")

    # The finite-K check, after the choice: the chosen matching setting at larger groups (reported seeds).
    if "matching_anchored" not in chosen:  # a --families run without it
        for record in records:
            record.pop("history", None)
        return {"settings": settings, "records": records, "tuning": tuning, "report": report, "chosen": chosen,
                "chosen_report": {family: {"setting": name, **report[name]} for family, name in chosen.items()},
                "start": {"per_seed": {str(s): starts[s] for s in starts}, "report_mean": start}}
    chosen_matching = chosen["matching_anchored"]
    sizes = group_size_settings(task, settings[chosen_matching]["setting"])
    size_jobs = [pool.submit(run_child_script, child_command(args, task, seed, sizes, task_dir / f"group_size_seed{seed}"),
                             task_dir / f"group_size_seed{seed}.log") for seed in args.report_seeds]
    for future in size_jobs:
        future.result()
    size_records = [record for seed in args.report_seeds
                    for record in read_child(task, task_dir / f"group_size_seed{seed}", sizes)[0]]
    group_size = {f"group_size{TASKS[task]['group_size']}": {"setting": chosen_matching, **report[chosen_matching]}}
    for name in sizes:
        group_size[name] = {"setting": chosen_matching, **summarize([r for r in size_records
                                                                      if r["setting_name"] == name])}
    plot_group_size(task, group_size, args.out / f"group_size_{task}.png")
    convergence = fixed_point_convergence(records)
    if convergence:
        plot_convergence(task, convergence, settings, args.out / f"fixed_point_{task}.png")
    for record in records:  # the histories live in the children's files; metrics.json keeps one line per run
        record.pop("history", None)
    return {"settings": settings, "records": records, "fixed_point_convergence": convergence,
            "tuning": tuning, "report": report, "chosen": chosen,
            "chosen_report": {family: {"setting": name, **report[name]} for family, name in chosen.items()},
            "start": {"per_seed": {str(s): starts[s] for s in starts}, "report_mean": start},
            "group_size": group_size}


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results = {}
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        for task in args.tasks:
            results[task] = run_task(args, task, pool)
    metrics = {"config": script_config(args), "tuning_seeds": list(args.tuning_seeds),
               "report_seeds": list(args.report_seeds), "selection_rule": SELECTION_RULE,
               "seconds": time.perf_counter() - started, "tasks": results}
    write_json(args.out / "metrics.json", metrics, indent=1)
    print(f"frontier: {', '.join(args.tasks)}; hyperparameters chosen on seeds {list(args.tuning_seeds)}, "
          f"reported on seeds {list(args.report_seeds)}; {metrics['seconds']:.0f} s")
    for task, result in results.items():
        print(f"{task} ({TASKS[task]['reward']} / {TASKS[task]['diversity']}), start "
              f"{result['start']['report_mean']['reward']:.2f} / {result['start']['report_mean']['diversity']:.2f}")
        for family, entry in result["chosen_report"].items():
            extra = f"  Block-Left {entry['block_left_success']['mean']:.2f}" if "block_left_success" in entry else \
                f"  modes kept {entry['modes_kept']['mean']:.1f}"
            print(f"  {family:22s} {entry['setting']:38s} {entry['reward']['mean']:.3f} ± {entry['reward']['std']:.3f}"
                  f"  {entry['diversity']['mean']:.2f} ± {entry['diversity']['std']:.2f}{extra}")
    print(f"wrote {args.out / 'metrics.json'} and frontier_<task>.png")


if __name__ == "__main__":
    main()
