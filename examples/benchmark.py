"""One default, five tasks: the comparison a user can trust without running a sweep.

Every task the library ships, the same rows, the same budget per task (each example's defaults):

* ``start``: the SFT / base / pre-trained policy;
* ``reward_max``: reward maximization (Flow-GRPO; PPO on HalfCheetah);
* ``reward_max_kl_tuned``: Flow-GRPO with its KL term to the start, the coefficient swept on the
  tuning seed (``TUNING_SEED``) over ``TASKS[task]["kl_sweep"]`` and chosen by ``SELECTION_RULE``
  before any reported seed runs: the baseline as strong as a careful user makes it;
* ``reward_max_adaptive_kl``: Flow-GRPO with an adaptive KL coefficient at ``kl_target =
  DEFAULT_KL_BUDGET`` on every task;
* ``matching_kl_budget``: ``TrajectoryMatchingLoss.recommended(kl_budget=DEFAULT_KL_BUDGET)``, one step
  per batch, ONE setting for every task (frozen before the benchmark: chosen on WallDetour's tuning
  seed, docs/findings.md section 9.1);
* ``matching_kl_budget_trust_region``: the same with ``trust_region=DEFAULT_TRUST_REGION`` and 4
  epochs per batch (PPO's reuse);
* ``trajectory_balance_replay``: ``TrajectoryBalanceLoss(kl_budget=DEFAULT_KL_BUDGET)`` with a replay
  buffer of the last 64 groups, 8 replayed per batch;
* ``paper``: Uni-TMPO as the paper sets it (paper target, standardized rewards, beta 1).

Each task's example runs once per seed as a child process (``--workers`` at a time, one thread
each) with the whole grid of that seed, into ``<out>/<task>/seed<S>``; the tuning seed's sweep into
``<out>/<task>/tuning_seed<S>``. A finished child (its outputs hold every row) is read, not rerun;
``--resume`` continues unfinished children from their checkpoints; ``--merge-from`` first copies the
children other ``--out`` folders finished (seeds run as separate processes, then aggregated).

    python examples/benchmark.py --tasks wall_detour --out runs/benchmark              # seeds 0-4, 2 children at a time
    # seeds as separate processes: the first also tunes, the others reuse its tuning child, then one call aggregates
    python examples/benchmark.py --tasks wall_detour --seeds 0 --workers 1 --out runs/benchmark_seed0
    for s in 1 2 3 4; do python examples/benchmark.py --tasks wall_detour --seeds $s --workers 1 \\
        --out runs/benchmark_seed$s --merge-from runs/benchmark_seed0 & done; wait
    python examples/benchmark.py --tasks wall_detour --out runs/benchmark --merge-from runs/benchmark_seed*
    # the table and figure over what finished so far, running nothing (missing seeds are named)
    python examples/benchmark.py --out runs/benchmark_all --merge-only --merge-from runs/benchmark_seed*
    python examples/benchmark.py --quick --out runs/benchmark_quick                    # every task, a smoke run
    python examples/benchmark.py --tasks t2i_digits --device cuda --dtype bfloat16 --logger tensorboard

``--device``, ``--logger`` and (to the T2I children) ``--dtype`` are passed to every child: each
child logs its curves under its own ``--out`` (``<out>/<task>/seed<S>``).

Wall time on 2 cores (2 children at a time unless said): WallDetour 32 min; T2I digits 39 min (cores
shared with another run); HalfCheetah 15 min of tuning, then ~10 min per reported seed with one worker;
the five-mode toy and Fetch about 70 and 110 min (estimated from their examples' run times).

Writes ``metrics.json`` (one record per run: task, row, split, seed, setting, reward, diversity,
Block-Left success where it applies, KL to the start, seconds per update, the saved policy's
folder; per task the reported ``seeds`` and ``missing_seeds`` (non-empty only under ``--merge-only``), the
tuning sweep, the chosen coefficient, mean and spread per row and each goal as met or not; ``left_out_tasks``,
the tasks ``--merge-only`` found no tuning child or reported seed for), ``table.md`` (one table per task, mean ± std over the reported seeds) and
``summary.png`` (per task, reward against diversity: the tuning sweep as the baseline's frontier,
each row with its seed spread). Each run's final policy is saved by its example under
``<out>/<task>/seed<S>/policies/<row>_seed<S>``; load it with one line::

    from torchrl_tmpo.trainers import load_policy
    policy = load_policy("runs/benchmark/wall_detour/seed0/policies/matching_kl_budget_seed0")
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from torchrl_tmpo.experiments import add_device_arguments, add_logger_argument  # noqa: E402
from torchrl_tmpo.experiments import save_figure, script_config, seed_statistics, write_json  # noqa: E402
from torchrl_tmpo.experiments.benchmark_goals import frontier_goal, ratio_goal  # noqa: E402
from torchrl_tmpo.experiments.child_process import run_child_script  # noqa: E402
from torchrl_tmpo.experiments.selection_rule import SELECTION_RULE, reward_floor, select_setting  # noqa: E402
from torchrl_tmpo.objectives import DEFAULT_KL_BUDGET, DEFAULT_TRUST_REGION  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent
TUNING_SEED, REPORT_SEEDS = 100, (0, 1, 2, 3, 4)
ROWS = ("start", "reward_max", "reward_max_kl_tuned", "reward_max_adaptive_kl", "matching_kl_budget",
        "matching_kl_budget_trust_region", "trajectory_balance_replay", "paper")
ONE_DEFAULT_ROWS = ("matching_kl_budget", "matching_kl_budget_trust_region")
REPLAY = {"capacity": 64, "groups": 8}
# What each example calls its start (the policy before post-training) in its outputs.
START_NAMES = {"five_modes": "start", "wall_detour": "sft", "fetch": "sft", "t2i_digits": "base",
               "halfcheetah": "pretrained"}

# The loss part of each trained row, the same on every task (the tasks add their script keys).
ROW_SETTINGS = {
    "reward_max": {"loss": "reward_max"},
    "reward_max_adaptive_kl": {"loss": "reward_max", "kl_target": DEFAULT_KL_BUDGET},
    "matching_kl_budget": {"loss": "tmpo_recommended", "kl_budget": DEFAULT_KL_BUDGET},
    "matching_kl_budget_trust_region": {"loss": "tmpo_recommended", "kl_budget": DEFAULT_KL_BUDGET,
                                        "trust_region": DEFAULT_TRUST_REGION, "num_epochs": 4},
    "trajectory_balance_replay": {"loss": "trajectory_balance", "kl_budget": DEFAULT_KL_BUDGET, "replay": REPLAY},
    "paper": {"loss": "tmpo", "beta": 1.0, "standardize": True},
}

# Per task: the example, what its reward and diversity are, the tolerance of the selection rule, the
# swept KL coefficients (x the epochs per batch), the goal, and the script keys each row adds.
TASKS = {
    "five_modes": {"script": "five_modes_flow.py", "reward": "mean reward", "diversity": "mode entropy",
                   "tolerance": ("times", 0.9), "kl_sweep": {"values": [0.1, 0.3, 1.0, 3.0], "epochs": [1, 4]},
                   "row_keys": {}},
    "wall_detour": {"script": "wall_detour.py", "reward": "ID success", "diversity": "route entropy",
                    "tolerance": ("minus", 0.01), "kl_sweep": {"values": [0.3, 1.0, 3.0, 10.0], "epochs": [1, 4]},
                    "row_keys": {"kernel": "flow_sde"}},
    "t2i_digits": {"script": "t2i_digits.py", "reward": "task reward", "diversity": "feature diversity",
                   "tolerance": ("times", 0.95), "kl_sweep": {"values": [0.01, 0.1, 1.0, 10.0], "epochs": [1, 4]},
                   "row_keys": {}, "goal": ("t2i", 0.95)},
    "fetch": {"script": "dual_target.py", "reward": "ID success", "diversity": "target entropy",
              "tolerance": ("minus", 0.01), "kl_sweep": {"values": [0.3, 1.0, 3.0, 10.0], "epochs": [4]},
              "row_keys": {"kernel": "flow_sde"}},
    "halfcheetah": {"script": "torchrl_agent.py", "reward": "return", "diversity": "policy entropy",
                    "tolerance": ("times", 0.9), "kl_sweep": {"values": [0.01, 0.1, 1.0, 10.0], "epochs": [4]},
                    "row_keys": {}, "goal": ("ratio_to_reward_max", 0.9)},
}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/benchmark"))
    parser.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=None,
                        help=f"reported seeds (default {list(REPORT_SEEDS)}; --quick: 0)")
    parser.add_argument("--workers", type=int, default=2, help="child processes at a time (one thread each)")
    parser.add_argument("--resume", action="store_true", help="continue unfinished children from their checkpoints")
    parser.add_argument("--merge-from", nargs="+", type=Path, default=[], metavar="DIR",
                        help="first copy the children these --out folders finished (seeds run as separate processes)")
    parser.add_argument("--merge-only", action="store_true",
                        help="with --merge-from: run no child; report each task over the seeds the folders "
                             "finished and name the missing ones (a task without its tuning child is left out)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run: seed 0, two swept coefficients at the first swept epoch count, each "
                             "example's --quick budget")
    add_device_arguments(parser, dtype=True)  # passed to the children (--dtype: to the T2I children only)
    add_logger_argument(parser)  # the children's logger
    args = parser.parse_args()
    args.seeds = args.seeds if args.seeds is not None else ([0] if args.quick else list(REPORT_SEEDS))
    if TUNING_SEED in args.seeds:
        parser.error(f"seed {TUNING_SEED} is the tuning seed: it cannot be reported.")
    if args.merge_only and not args.merge_from:
        parser.error("--merge-only aggregates what --merge-from folders finished: give --merge-from DIR [DIR ...].")
    return args


# ----------------------------------------------------------------------------- the grid


def sweep_settings(task: str, quick: bool) -> dict[str, dict]:
    """The tuning seed's grid: reward-max and the KL coefficients x epochs of the tuned baseline."""
    spec = TASKS[task]
    values = spec["kl_sweep"]["values"][:2] if quick else spec["kl_sweep"]["values"]
    epoch_counts = spec["kl_sweep"]["epochs"][:1] if quick else spec["kl_sweep"]["epochs"]
    settings = {"reward_max": task_setting(task, "reward_max")}
    for epochs in epoch_counts:
        for value in values:
            settings[f"reward_max_kl_coef{value:g}_e{epochs}"] = {
                **task_setting(task, "reward_max"), "kl_to_ref_coeff": value, "num_epochs": epochs}
    return settings


def task_setting(task: str, row: str) -> dict:
    """A row's setting in the task's example: the shared loss part plus the task's own keys."""
    setting = {**ROW_SETTINGS[row], **TASKS[task]["row_keys"]}
    if task == "t2i_digits":  # reward-max samples independent images; the matching losses the tree
        setting["collector"] = "independent" if setting["loss"] == "reward_max" else "coarse_to_fine"
    if task == "halfcheetah":
        if row == "reward_max":
            return {"loss": "ppo"}
        # The example's epochs x minibatches: one step per batch unless the row reuses (then PPO's 4 x 4).
        epochs = setting.pop("num_epochs", 1)
        setting.update(epochs=epochs, minibatches=4 if epochs > 1 else 1)
    return setting


def halfcheetah_sweep(settings: dict[str, dict]) -> dict[str, dict]:
    """On HalfCheetah the swept baseline is FlowGRPOLoss (PPO has no KL anchor) at PPO's 4 x 4 reuse."""
    out = {}
    for name, setting in settings.items():
        if name == "reward_max":
            out[name] = {"loss": "ppo"}
        else:
            out[name] = {"loss": "reward_max", "kl_to_ref_coeff": setting["kl_to_ref_coeff"],
                         "epochs": setting["num_epochs"], "minibatches": 4}
    return out


def report_settings(task: str, chosen: dict) -> dict[str, dict]:
    """The reported rows of a task (``start`` comes with every child)."""
    settings = {row: task_setting(task, row) for row in ROW_SETTINGS}
    settings["reward_max_kl_tuned"] = chosen
    return settings


# ----------------------------------------------------------------------------- children: commands and outputs


def child_command(task: str, seed: int, settings: dict[str, dict], out: Path, args) -> list[str]:
    script = [sys.executable, str(EXAMPLES / TASKS[task]["script"]), "--out", str(out),
              "--device", str(args.device), "--logger", args.logger]
    if task == "t2i_digits":
        script += ["--dtype", args.dtype]
    resume = ["--resume"] if args.resume else []
    names, settings_json = list(settings), json.dumps(settings)
    if task == "five_modes":
        command = script + ["--seed", str(seed), "--settings", settings_json]
        if args.quick:
            command += ["--updates", "3", "--pretrain-updates", "20", "--eval-samples", "200", "--eval-every", "1",
                        "--reference-noises", "4", "--completions-per-noise", "100"]
        return command + resume
    if task in ("wall_detour", "fetch"):
        command = script + ["--seeds", "1", "--first-seed", str(seed), "--methods", *names, "--settings", settings_json]
        if task == "fetch":
            command += ["--sim", "fetch"]
    elif task == "t2i_digits":
        # one pre-trained base for every child (it does not depend on the seed)
        command = script + ["--seeds", "1", "--first-seed", str(seed), "--rows", "base", *names,
                            "--settings", settings_json, "--cache", str(out.parent / "cache")]
    else:  # halfcheetah
        command = script + ["--seeds", "1", "--first-seed", str(seed), "--losses", *names, "--settings", settings_json]
    return command + (["--quick"] if args.quick else []) + resume


def read_child(task: str, out: Path, names: list[str], seed: int) -> dict[str, dict]:
    """row name -> {reward, diversity, block_left_success, kl_to_start, seconds_per_update, policy}; and "start"."""
    metrics = None if task == "five_modes" else json.loads((out / "metrics.json").read_text())

    def first(entry):  # a child runs one seed: its per-seed lists have one value
        if entry is None:
            return None
        values = entry.get("per_seed") if isinstance(entry, dict) else entry
        return values[0] if isinstance(values, list) else values

    records = {}
    if task in ("wall_detour", "fetch"):
        entropy = "route_entropy" if task == "wall_detour" else "target_entropy"
        for name in ["sft", *names]:
            summary = metrics["methods"][name]
            seconds = metrics["seconds_per_update"].get(name, [None])
            records["start" if name == "sft" else name] = {
                "reward": first(summary["id_success"]), "diversity": first(summary[entropy]),
                "block_left_success": first(summary["block_left_success"]),
                "kl_to_start": first(summary["kl_to_start"]), "seconds_per_update": first(seconds)}
            if task == "fetch":  # the shifted scene (block starts within 5 cm), where the child evaluated it
                records["start" if name == "sft" else name]["shifted_success"] = first(summary.get("shifted_success"))
    elif task == "five_modes":  # --settings runs write sweep.json; its first evaluation is the start
        rows = {row["name"]: row for row in json.loads((out / "sweep.json").read_text())["rows"]}
        for name in names:
            row = rows[name]
            records[name] = {"reward": row["reward"], "diversity": row["mode_entropy"], "modes_kept": row["modes_kept"],
                             "kl_to_start": row.get("kl_to_start"), "seconds_per_update": row.get("seconds_per_update")}
        history = rows[names[0]]["history"]
        records["start"] = {"reward": history["reward"][0], "diversity": history["mode_entropy"][0],
                            "kl_to_start": 0.0, "seconds_per_update": None}
    elif task == "t2i_digits":
        for name in ["base", *names]:
            row = metrics["rows"][name]
            records["start" if name == "base" else name] = {
                "reward": first(row["task_reward"]), "diversity": first(row["feature_diversity"]),
                "near_duplicate_rate": first(row["near_duplicate_rate"]),
                "kl_to_start": first(row.get("kl_to_start")) if name != "base" else 0.0,
                "seconds_per_update": first(row.get("time_per_iteration_s"))}
    else:  # halfcheetah
        for name in names:
            per_seed = metrics["losses"][name]["per_seed"]
            records[name] = {"reward": per_seed["stochastic_return_after"][0],
                             "diversity": per_seed["policy_entropy"][0], "kl_to_start": per_seed["kl_to_start"][0],
                             "seconds_per_update": per_seed["seconds_per_iteration"][0]}
        start = metrics["pretrained"]["per_seed"]
        records["start"] = {"reward": start["stochastic_return"][0], "diversity": start["policy_entropy"][0],
                            "kl_to_start": 0.0, "seconds_per_update": None}
    for name, record in records.items():
        folder = out / "policies" / f"{START_NAMES[task] if name == 'start' else name}_seed{seed}"
        record["policy"] = str(folder) if folder.is_dir() else None
    return records


def child_finished(task: str, out: Path, names: list[str], seed: int) -> bool:
    try:
        records = read_child(task, out, names, seed)
    except (FileNotFoundError, KeyError, json.JSONDecodeError, IndexError, TypeError):
        return False
    return all(name in records for name in names)


def merge_children(args, children: list[tuple[str, int, dict, Path]]) -> None:
    """Copies each child that a --merge-from folder finished and --out lacks."""
    for task, seed, settings, out in children:
        if child_finished(task, out, list(settings), seed):
            continue
        relative = out.relative_to(args.out)
        for source in args.merge_from:
            if child_finished(task, source / relative, list(settings), seed):
                shutil.rmtree(out, ignore_errors=True)
                shutil.copytree(source / relative, out)
                break


def run_children(args, pool: ThreadPoolExecutor, children: list[tuple[str, int, dict, Path]]) -> list[int]:
    """Merges, then runs the children still unfinished; returns the seeds left unfinished (only under
    --merge-only, which runs none: a child that fails raises)."""
    merge_children(args, children)
    pending = [child for child in children if not child_finished(child[0], child[3], list(child[2]), child[1])]
    if args.merge_only:
        return [seed for _, seed, _, _ in pending]
    jobs = [pool.submit(run_child_script, child_command(task, seed, settings, out, args), out.with_suffix(".log"))
            for task, seed, settings, out in pending]
    for (task, seed, _, out), job in zip(pending, jobs):
        job.result()
        print(f"finished {task} seed {seed} ({out})", flush=True)
    return []


# ----------------------------------------------------------------------------- per task: tune, report, judge


def run_task(args, task: str, pool: ThreadPoolExecutor) -> dict | None:
    folder, spec = args.out / task, TASKS[task]
    sweep = sweep_settings(task, args.quick)
    if task == "halfcheetah":
        sweep = halfcheetah_sweep(sweep)
    tuning_out = folder / f"tuning_seed{TUNING_SEED}"
    if run_children(args, pool, [(task, TUNING_SEED, sweep, tuning_out)]):  # --merge-only, and no folder tuned it
        return None
    tuning = read_child(task, tuning_out, list(sweep), TUNING_SEED)
    floor = reward_floor(tuning["reward_max"]["reward"], spec["tolerance"])
    candidates = {name: tuning[name] for name in sweep if name != "reward_max"}
    chosen_name = select_setting(candidates, floor)

    settings = report_settings(task, sweep[chosen_name])
    children = [(task, seed, settings, folder / f"seed{seed}") for seed in args.seeds]
    missing = run_children(args, pool, children)
    children = [child for child in children if child[1] not in missing]
    if not children:
        return None
    records = [{"task": task, "split": "tuning", "seed": TUNING_SEED, "row": name, "setting": sweep.get(name),
                **record} for name, record in tuning.items()]
    for _, seed, _, out in children:
        for name, record in read_child(task, out, list(settings), seed).items():
            records.append({"task": task, "split": "report", "seed": seed, "row": name,
                            "setting": settings.get(name), **record})

    summaries = {}
    for row in ROWS:
        rows = [r for r in records if r["split"] == "report" and r["row"] == row]
        summaries[row] = {key: seed_statistics([r.get(key) for r in rows])
                          for key in ("reward", "diversity", "block_left_success", "kl_to_start",
                                      "seconds_per_update", "modes_kept", "near_duplicate_rate")
                          if any(key in r for r in rows)}
    goals = {}
    for row in ONE_DEFAULT_ROWS:
        goals[row] = {"against_tuned_baseline": frontier_goal(summaries[row], summaries["reward_max_kl_tuned"])}
        kind, ratio = spec.get("goal", (None, None))
        if kind == "ratio_to_reward_max":
            goals[row]["ratio_to_reward_max"] = ratio_goal(summaries[row]["reward"]["mean"],
                                                           summaries["reward_max"]["reward"]["mean"], ratio)
        if kind == "t2i":
            goals[row]["reward_within_5_percent_of_flow_grpo"] = ratio_goal(
                summaries[row]["reward"]["mean"], summaries["reward_max"]["reward"]["mean"], ratio)
            diversity, base = summaries[row]["diversity"]["mean"], summaries["start"]["diversity"]["mean"]
            goals[row]["feature_diversity_at_least_base"] = None if None in (diversity, base) else diversity >= base
    return {"seeds": [child[1] for child in children], "missing_seeds": missing,
            "tuning": {"floor": floor, "chosen": chosen_name, "chosen_setting": sweep[chosen_name],
                       "sweep": {name: {k: tuning[name].get(k) for k in ("reward", "diversity")} for name in sweep}},
            "records": records, "summaries": summaries, "goals": goals}


def cell(summary: dict, key: str, digits: int) -> str:
    entry = summary.get(key)
    if not entry or entry.get("mean") is None:
        return "-"
    if abs(entry["mean"]) >= 1e4:  # a diverged run's KL: the magnitude is what matters
        return f"{entry['mean']:.2e} ± {entry['std']:.2e}"
    return f"{entry['mean']:.{digits}f} ± {entry['std']:.{digits}f}"


def describe_goal(goal: dict) -> str:
    """One line per one-default row: each goal met or missed, and by how much."""
    def answer(value):
        return "n/a" if value is None else ("met" if value else "missed")

    parts = []
    for name, value in goal.items():
        if name == "against_tuned_baseline":
            gaps = ", ".join(f"{key} {value[key + '_gap']:+.3g}" for key in ("reward", "diversity")
                             if value[key + "_gap"] is not None)
            parts.append(f"on or above the tuned baseline's frontier {answer(value['on_or_above_frontier'])}, beats it "
                         f"by more than its spread {answer(value['beats_by_more_than_spread'])} ({gaps})")
        elif isinstance(value, dict):
            ratio = "-" if value["ratio"] is None else f"{value['ratio']:.3f}"
            parts.append(f"{name.replace('_', ' ')} {answer(value['met'])} (ratio {ratio}, needs "
                         f"{value['required_ratio']})")
        else:
            parts.append(f"{name.replace('_', ' ')} {answer(value)}")
    return "; ".join(parts)


def write_table(results: dict, path: Path) -> None:
    lines = ["# Benchmark: one default, five tasks", "",
             f"Mean ± std over the reported seeds; the tuned baseline's coefficient chosen on seed {TUNING_SEED}.", ""]
    for task, result in results.items():
        spec = TASKS[task]
        digits = 1 if task == "halfcheetah" else 3
        seeds = ", ".join(map(str, result["seeds"]))
        if result["missing_seeds"]:
            seeds += f" (missing: {', '.join(map(str, result['missing_seeds']))})"
        lines += [f"## {task}", "", f"Tuned baseline: `{result['tuning']['chosen']}` (reward floor "
                  f"{result['tuning']['floor']:.3g}). Reported seeds: {seeds}.", "",
                  f"| row | {spec['reward']} | {spec['diversity']} | Block-Left | KL to start | s / update |",
                  "|---|---|---|---|---|---|"]
        for row in ROWS:
            summary = result["summaries"][row]
            lines.append(f"| {row} | {cell(summary, 'reward', digits)} | {cell(summary, 'diversity', 3)} | "
                         f"{cell(summary, 'block_left_success', 2)} | {cell(summary, 'kl_to_start', 2)} | "
                         f"{cell(summary, 'seconds_per_update', 2)} |")
        lines.append("")
        for row, goal in result["goals"].items():
            lines.append(f"- goal, `{row}`: {describe_goal(goal)}")
        lines.append("")
    path.write_text("\n".join(lines))


def plot_summary(results: dict, path: Path) -> None:
    """Per task, reward against diversity: the tuning seed's KL sweep as the baseline's frontier, every row
    with its spread over the reported seeds; the last panel holds the legend."""
    columns = min(3, len(results) + 1)
    rows = -(-(len(results) + 1) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.6 * columns, 4.0 * rows), squeeze=False)
    axes = axes.flatten()
    colors = dict(zip(ROWS, ["green", "k", "tab:red", "tab:orange", "tab:blue", "tab:cyan", "tab:purple",
                             "tab:gray"]))
    handles = {}
    for axis, (task, result) in zip(axes, results.items()):
        sweep = {n: e for n, e in result["tuning"]["sweep"].items() if n != "reward_max" and e["reward"] is not None}
        points = sorted((e["reward"], e["diversity"] or 0.0) for e in sweep.values())
        handles["KL sweep, tuning seed"] = axis.plot([p[0] for p in points], [p[1] for p in points], "--", marker=".",
                                                     color="tab:red", alpha=0.5)[0]
        for row in ROWS:
            summary = result["summaries"][row]
            if summary.get("reward", {}).get("mean") is None:
                continue
            diversity = summary.get("diversity", {})
            handles[row] = axis.errorbar(summary["reward"]["mean"], diversity.get("mean") or 0.0,
                                         xerr=summary["reward"]["std"], yerr=diversity.get("std") or 0.0,
                                         marker="*" if row == "start" else "o", ms=9 if row == "start" else 6,
                                         capsize=3, color=colors[row])
        axis.set(xlabel=TASKS[task]["reward"], ylabel=TASKS[task]["diversity"], title=task)
    for axis in axes[len(results):]:
        axis.axis("off")
    axes[len(results)].legend(list(handles.values()), list(handles), loc="center", fontsize=9,
                              title="mean ± std over the reported seeds")
    save_figure(fig, path, dpi=120)


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    # Children share --workers slots; each task's pipeline (tune, then report) waits in a thread of its own,
    # so one task's reported seeds run while another is still tuning.
    with ThreadPoolExecutor(max_workers=args.workers) as pool, ThreadPoolExecutor(len(args.tasks)) as pipelines:
        futures = {task: pipelines.submit(run_task, args, task, pool) for task in args.tasks}
        results = {task: futures[task].result() for task in args.tasks}
    left_out = [task for task, result in results.items() if result is None]
    results = {task: result for task, result in results.items() if result is not None}
    if left_out:
        print(f"left out (no finished tuning child or reported seed in the --merge-from folders): "
              f"{', '.join(left_out)}")
    if not results:
        raise SystemExit("nothing to report: no task has a finished tuning child and a finished reported seed.")
    metrics = {"config": script_config(args), "tuning_seed": TUNING_SEED, "report_seeds": args.seeds,
               "selection_rule": SELECTION_RULE, "one_default": {row: ROW_SETTINGS[row] for row in ONE_DEFAULT_ROWS},
               "seconds": time.perf_counter() - started, "left_out_tasks": left_out,
               "records": [record for result in results.values() for record in result["records"]],
               "tasks": {task: {k: v for k, v in result.items() if k != "records"} for task, result in results.items()}}
    write_json(args.out / "metrics.json", metrics, indent=1)
    write_table(results, args.out / "table.md")
    plot_summary(results, args.out / "summary.png")
    print(f"benchmark: {', '.join(args.tasks)}; seeds {args.seeds}, tuned on seed {TUNING_SEED}; "
          f"{metrics['seconds']:.0f} s")
    for task, result in results.items():
        missing = f"; seeds {result['missing_seeds']} missing" if result["missing_seeds"] else ""
        print(f"{task}: tuned baseline {result['tuning']['chosen']}{missing}")
        for row in ROWS:
            summary = result["summaries"][row]
            print(f"  {row:34s} {cell(summary, 'reward', 3):>16s}  {cell(summary, 'diversity', 2):>12s}")
    print(f"wrote {args.out / 'metrics.json'}, table.md and summary.png")


if __name__ == "__main__":
    main()
