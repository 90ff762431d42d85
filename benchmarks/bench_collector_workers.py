"""Do TorchRL ``MultiSyncCollector`` workers speed up RL post-training on the grouped-rollout tasks?

``--task fetch`` (default): the Fetch configuration of ``examples/dual_target.py`` (G = 8 groups x
K = 8 slots, step budget L = 24). ``--task metaworld``: MetaWorld ML10's training types as
``examples/metaworld_ood.py`` collects them (each group one of the 10 types, its slots sharing a
cloned reset; L = 150), with G = 20 groups x K = 4 slots (80 episodes, the example's G x K): two
workers of 10 groups each, one group of every type per worker. ``--task robosuite``: the robosuite
configuration of ``examples/dual_target.py`` (G = 4 x K = 8, L = 70, H' = 2, noise 0.3: the task's
defaults; two workers of 2 groups each). All with an ``ActionChunkPolicy``
with H = 8, H' = the task's, 4 Flow-SDE steps at the task's noise (0.5 on Fetch and MetaWorld) over a
``ChunkVelocity`` of width 128,
``TrajectoryMatchingLoss.recommended``, one optimizer step per batch; everything built before
timing, three candidates interleaved in the same rounds (benchmarks/timing.py):

* ``collect_one_process``: one in-process ``GroupedCollector`` over the task's G x K envs
  (what the examples run with ``--workers 1``), one batch per call;
* ``collect_2_workers``: ``MultiSyncGroupedCollector`` (TorchRL's ``MultiSyncCollector``) over
  2 ``GroupedCollector`` workers of G/2 groups x K slots each (the same episodes per batch;
  what ``--workers 2`` runs), one batch per call, the weight sync to the workers before each
  batch included;
* ``update_only``: one ``train_step(loss, optimizer, batch, num_epochs=1)`` on a batch
  collected once beforehand: the part of an update that workers cannot speed up.

The three share one policy, as training does: the loss trains the weights that the
in-process collector reads and that the workers read from shared memory
(the collector's ``SharedMemWeightSyncScheme(atomic=False)``). The policy is randomly initialized with a fixed
seed (no SFT): its episodes rarely succeed, so nearly all run the full L steps, the worst
case for collection (an SFT policy's Fetch episodes end at success, after 15-20 steps). Env steps
per batch are counted from each batch (``("trajectories", "env_steps")``) to check that both
collectors do the same work.

The end-to-end estimate assumes an update is collection then optimization, one after the
other (as in the example's loop); it is computed within each round from that round's times,
``(collect_one_process + update_only) / (collect_2_workers + update_only)``, like every
per-round ratio of the harness.

    python benchmarks/bench_collector_workers.py [--task fetch|metaworld|robosuite] [--device cuda] [--rounds 7] [--threads 1]
                                                 [--out results.json] [--smoke]

``--device`` (default: cuda when there is one, else cpu) is where the trained policy, its
reference and the update run, and where the in-process collector queries the policy (each
query moves the observations there and the chunk back, ``experiments.device.act_on_device``; the batch is
moved to the device inside each timed update). The simulators stay on the CPU, and so do the
workers' policies: on a GPU device the two workers collect with a CPU copy of the policy,
whose shared weights are refreshed from the device weights before each 2-worker batch (that
device-to-host copy is timed with the batch; on the CPU the workers read the trained weights
themselves, as before). On CUDA the clock synchronizes the device (benchmarks/timing.py).

``--threads`` pins torch's intra-op threads of this process and of each worker (default 1;
the example trains with one). ``--smoke`` runs K = 2, L = 8 (Fetch and robosuite: G = 2; MetaWorld: G = 20, one
group of each type per worker) and one round unless ``--rounds`` is given: it checks that the script runs, its numbers
mean nothing.

Target / verdict: workers speed up post-training when the median end-to-end update speedup
is at least 1.1 and its whole IQR lies above 1.0 (a verdict the noise cannot flip); "no" when
the whole IQR lies at or below 1.0; "not clearly" otherwise. Prints one JSON document.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import GroupedCollector, MultiSyncGroupedCollector
from torchrl_tmpo.envs import HAS_GYMNASIUM_ROBOTICS, HAS_METAWORLD, HAS_ROBOSUITE
from torchrl_tmpo.experiments.device import act_on_device, add_device_arguments
from torchrl_tmpo.tasks import dual_target_task, metaworld_held_out_tasks
from torchrl_tmpo.tasks.dual_target.fetch import dual_target_fetch_env
from torchrl_tmpo.tasks.dual_target.robosuite import dual_target_robosuite_env
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
from torchrl_tmpo.trainers import train_step
from timing import (  # ./timing.py
    MIN_ROUNDS,
    add_arguments,
    device_clock,
    emit,
    machine,
    measure,
    pin_threads,
    summarize,
    target,
)


# The examples' policy defaults (--flow-steps, --noise-level: the task's, --lr, hidden=128) and, per task, G, K
# and L: examples/dual_target.py's Fetch and robosuite budgets; examples/metaworld_ood.py's 80 episodes as
# 2 workers x 10 types x K = 4.
POLICY = {"flow_steps": 4, "hidden": 128, "lr": 3e-4}
TASKS = {"fetch": {"groups": 8, "group_size": 8, "max_steps": 24},
         "metaworld": {"groups": 20, "group_size": 4, "max_steps": 150},
         "robosuite": {"groups": 4, "group_size": 8, "max_steps": 70}}
SMOKE = {"fetch": {"groups": 2, "group_size": 2, "max_steps": 8},
         "metaworld": {"groups": 20, "group_size": 2, "max_steps": 8},
         "robosuite": {"groups": 2, "group_size": 2, "max_steps": 8}}
WORKERS = 2
POLICY_SEED, COLLECTOR_SEED = 0, 17  # the example's collector seed for seed 0: 1000 * seed + 17
SPEEDUP_TARGET, IQR_FLOOR = 1.1, 1.0


def get_task(name: str):
    """The task object ``--task`` names (it builds the envs and knows the policy's sizes)."""
    return metaworld_held_out_tasks("ml10") if name == "metaworld" else dual_target_task(name)


def make_policy(settings: dict) -> ActionChunkPolicy:
    """The example's chunk policy, randomly initialized (fixed seed), drawing noise from torch's global RNG.

    ``generator=None``: every process draws from its own global RNG (a generator would cost the same).
    """
    task = get_task(settings["task"])
    torch.manual_seed(POLICY_SEED)
    net = ChunkVelocity(task.horizon, task.action_dim, observation_dim=task.observation_dim, hidden=settings["hidden"])
    sampler = FlowSampler(net, FlowSDE(settings["noise_level"]), event_shape=(task.horizon, task.action_dim),
                          num_steps=settings["flow_steps"])
    return ActionChunkPolicy(sampler, execute_horizon=task.execute, observation_key=task.observation_key,
                             generator=None)


def metaworld_env(num_envs: int, max_steps: int, group_size: int):
    """ML10's training types as ``examples/metaworld_ood.py`` collects them (importable: picklable)."""
    return metaworld_held_out_tasks("ml10").make_env(num_envs, max_steps=max_steps, group_size=group_size)


def env_factory(task: str, num_envs: int, max_steps: int, group_size: int) -> functools.partial:
    """A picklable factory of the env ``task.make_env(num_envs, max_steps=max_steps)`` builds.

    (``make_env`` is a bound method of a frozen dataclass; pickling the importable function it
    calls keeps the workers' envs identical to the example's.)
    """
    if task == "fetch":
        return functools.partial(dual_target_fetch_env, num_envs, max_episode_steps=max_steps)
    if task == "robosuite":
        return functools.partial(dual_target_robosuite_env, num_envs, max_episode_steps=max_steps,
                                 group_size=group_size)
    return functools.partial(metaworld_env, num_envs, max_steps, group_size)


def collector_options(settings: dict, groups: int) -> dict:
    """The example's ``GroupedCollector`` arguments for ``groups`` groups (endless: ``total_groups=-1``)."""
    task = get_task(settings["task"])
    return {"groups_per_batch": groups, "group_size": settings["group_size"], "max_steps": settings["max_steps"],
            "seed": COLLECTOR_SEED, "record_keys": list(task.record_keys), "episode_reward": task.episode_reward()}


def _count(batch: TensorDictBase, record: dict) -> None:
    """Adds a batch's env steps (executed, summed over its trajectories) and shape to ``record``."""
    record["env_steps"] += int(batch["trajectories", "env_steps"].sum())
    record["calls"] += 1
    record["batch_size"] = list(batch.batch_size)
    record["episodes"] = int(batch["trajectories", "env_steps"].numel())


def one_process_call(batches: Iterator[TensorDictBase], record: dict) -> None:
    """One batch of the in-process collector."""
    _count(next(batches), record)


def workers_call(batches: Iterator[TensorDictBase], record: dict,
                 refresh: Callable[[], object] | None = None) -> None:
    """One batch of the multi-process collector (its weight sync to the workers included).

    ``refresh``: first copies the trained (device) weights into the workers' CPU policy.
    """
    if refresh is not None:
        refresh()
    _count(next(batches), record)


@torch.no_grad()
def copy_weights(source: torch.nn.Module, target: torch.nn.Module) -> None:
    """Copies ``source``'s parameters and buffers into ``target``'s, in place (across devices)."""
    for mine, theirs in zip(target.state_dict().values(), source.state_dict().values()):
        mine.copy_(theirs)


def update_call(loss, optimizer, batch: TensorDictBase, device: torch.device) -> None:
    """One update on ``batch``, moved to the device first (no copy on the batch's own device)."""
    train_step(loss, optimizer, batch.to(device), num_epochs=1)


def shares_parameters(policy: torch.nn.Module, parameters: list[torch.nn.Parameter]) -> bool:
    """Whether the optimizer's parameters include the policy's (the workers read what the update writes)."""
    pointers = {p.data_ptr() for p in parameters}
    return all(p.data_ptr() in pointers for p in policy.parameters())


def verdict(speedup: dict, collection: dict, share: dict, valid: bool) -> str:
    """The answer, computed from the per-round summaries (see the module docstring for the rule)."""
    def summary(ratio: dict) -> str:
        return f"{ratio['median']:.3g}x (IQR [{ratio['q1']:.3g}, {ratio['q3']:.3g}])"

    numbers = (f"end-to-end update speedup {summary(speedup)}; collection speedup {summary(collection)}; "
               f"collection is {share['median']:.0%} of a one-process update")
    if speedup["median"] >= SPEEDUP_TARGET and speedup["q1"] > IQR_FLOOR:
        answer = f"yes: {WORKERS} workers speed up post-training on this machine"
    elif speedup["q3"] <= IQR_FLOOR:
        answer = f"no: {WORKERS} workers do not speed up post-training on this machine"
    else:
        answer = (f"not clearly: {WORKERS} workers do not give >= {SPEEDUP_TARGET}x with the whole IQR above "
                  f"{IQR_FLOOR} on this machine")
    prefix = "" if valid else f"NOT A VERDICT (smoke run or fewer than {MIN_ROUNDS} rounds), would read: "
    return f"{prefix}{answer} ({numbers})"


def run(args: argparse.Namespace, settings: dict) -> dict:
    """Builds everything, times the interleaved candidates, and shuts every process down (even on error)."""
    task = get_task(settings["task"])
    groups, slots = settings["groups"], settings["group_size"]
    if groups % WORKERS:
        raise SystemExit(f"G = {groups} groups must split evenly over {WORKERS} workers.")
    device = args.device
    policy = make_policy(settings)
    # The workers' policy: the trained one on the CPU; a CPU copy refreshed before each batch on a GPU.
    worker_policy, refresh = policy, None
    if device.type != "cpu":
        worker_policy = copy.deepcopy(policy)
        policy.to(device)
        refresh = functools.partial(copy_weights, policy, worker_policy)
    records = {name: {"env_steps": 0, "calls": 0} for name in ("collect_one_process", "collect_2_workers")}
    with contextlib.ExitStack() as cleanup:  # callbacks run in reverse order, each even if another raised
        # 1. One process: the example's env (task.make_env) and collector.
        env = task.make_env(groups * slots, max_steps=settings["max_steps"], group_size=slots)
        cleanup.callback(env.close, raise_if_closed=False)  # the collector may have closed it
        single = GroupedCollector(env, act_on_device(policy, device), **collector_options(settings, groups))
        cleanup.callback(single.shutdown)
        single_batches = iter(single)

        # 2. Two workers of G/2 groups each: what `dual_target.py --workers 2` runs. The collector
        # syncs the policy's weights to the workers before every batch (update_at_each_batch) and
        # shuts its weight-sync scheme down with itself.
        options = collector_options(settings, groups)
        workers = MultiSyncGroupedCollector(
            env_factory(settings["task"], (groups // WORKERS) * slots, settings["max_steps"], slots), worker_policy,
            num_workers=WORKERS,
            num_threads=args.threads, **options,
        )
        cleanup.callback(workers.shutdown)
        worker_batches = iter(workers)

        # 3. The update on one batch collected beforehand (not timed), with the example's loss and optimizer.
        batch = next(single_batches).clone()  # clone: never a buffer a later batch could overwrite
        loss = TrajectoryMatchingLoss.recommended(policy, copy.deepcopy(policy))  # reference: the frozen start
        optimizer = torch.optim.Adam(loss.parameters(), lr=settings["lr"])

        candidates: dict[str, Callable[[], object]] = {
            "collect_one_process": functools.partial(one_process_call, single_batches, records["collect_one_process"]),
            "collect_2_workers": functools.partial(workers_call, worker_batches, records["collect_2_workers"],
                                                   refresh),
            "update_only": functools.partial(update_call, loss, optimizer, batch, device),
        }
        result = measure(candidates, args.rounds, warmup=args.warmup, clock=device_clock(device), ratios={
            "collection_speedup_one_over_2_workers": ("collect_one_process", "collect_2_workers"),
            "end_to_end_update_speedup": (("collect_one_process", "update_only"), ("collect_2_workers", "update_only")),
            "collection_share_one_process": ("collect_one_process", ("collect_one_process", "update_only")),
            "collection_share_2_workers": ("collect_2_workers", ("collect_2_workers", "update_only")),
        })
        shared = shares_parameters(policy, [p for group in optimizer.param_groups for p in group["params"]])
        torch_threads_while_timing = torch.get_num_threads()
    pin_threads(args.threads)  # whatever a shutdown changed
    return {"result": result, "records": records, "update_trains_the_collected_policy": shared,
            "torch_threads_while_timing": torch_threads_while_timing}


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_arguments(parser)
    parser.add_argument("--task", choices=list(TASKS), default="fetch",
                        help="dual-target Fetch or robosuite, or MetaWorld ML10's training types")
    add_device_arguments(parser)
    parser.set_defaults(rounds=None)  # resolved below: --smoke means one round unless --rounds is given
    return parser


def main() -> None:
    args = make_parser().parse_args()
    args.rounds = args.rounds if args.rounds is not None else (1 if args.smoke else MIN_ROUNDS)
    pin_threads(args.threads)
    simulators = {"fetch": (HAS_GYMNASIUM_ROBOTICS, "gymnasium-robotics"), "metaworld": (HAS_METAWORLD, "metaworld"),
                  "robosuite": (HAS_ROBOSUITE, "robosuite")}
    installed, package = simulators[args.task]
    if not installed:
        raise SystemExit(f"bench_collector_workers --task {args.task} needs {package} "
                         "(pip install 'torchrl-tmpo[robotics]').")
    task = get_task(args.task)
    settings = {**POLICY, "noise_level": task.noise_level, **TASKS[args.task], **(SMOKE[args.task] if args.smoke else {}),
                "task": args.task}
    report = {"benchmark": "bench_collector_workers", "machine": machine(args),
              "settings": {**settings, "horizon": task.horizon, "execute": task.execute,
                           "workers": WORKERS, "groups_per_worker": settings["groups"] // WORKERS,
                           "episodes_per_batch": settings["groups"] * settings["group_size"],
                           "policy": f"randomly initialized (torch.manual_seed({POLICY_SEED})), no SFT: its episodes "
                                     "rarely succeed, so nearly all run the full max_steps (the worst case for "
                                     "collection)",
                           "weight_sync": "MultiSyncGroupedCollector: SharedMemWeightSyncScheme(atomic=False), "
                                          "synced before every 2-worker batch (update_at_each_batch)"
                                          + ("" if args.device.type == "cpu" else
                                             f", from a CPU copy refreshed from the {args.device} weights first"),
                           "policy_device": {"update_and_one_process": str(args.device), "workers": "cpu"},
                           "end_to_end": "per round: (collect_one_process + update_only) / (collect_2_workers + "
                                         "update_only), collection and update run one after the other"}}
    measured = run(args, settings)
    result, records = measured["result"], measured["records"]
    ratios = result["ratios"]
    steps = {name: record["env_steps"] / record["calls"] for name, record in records.items()}
    # Env steps/s, 2 workers over one process: the per-round time ratio times the work ratio (equal
    # work, a factor of 1, unless early successes differ between the two collectors' resets).
    work = steps["collect_2_workers"] / steps["collect_one_process"]
    rate = [value * work for value in ratios["collection_speedup_one_over_2_workers"]["per_round"]]
    ratios["env_steps_per_second_2_workers_over_one_process"] = {
        "of": f"collection_speedup_one_over_2_workers x {work:.4g} (env steps per batch)", **summarize(rate),
        "per_round": [float(f"{value:.4g}") for value in rate]}
    report.update({
        "seconds_per_call": result["seconds_per_call"], "calls_per_sample": result["calls_per_sample"],
        "env_steps_per_batch": steps,
        "episodes_per_batch": {name: record["episodes"] for name, record in records.items()},
        "batch_size": {name: record["batch_size"] for name, record in records.items()},
        "env_steps_per_batch_if_all_run_max_steps": settings["groups"] * settings["group_size"] * settings["max_steps"],
        "update_trains_the_collected_policy": measured["update_trains_the_collected_policy"],
        "torch_threads_while_timing": measured["torch_threads_while_timing"],
        "ratios": ratios,
    })
    speedup = ratios["end_to_end_update_speedup"]
    report["targets"] = {"end_to_end_update_speedup": target(speedup, ">=", SPEEDUP_TARGET)}
    report["targets"]["end_to_end_update_speedup"]["iqr_above_1"] = bool(speedup["q1"] > IQR_FLOOR)
    report["targets_met"] = {name: value["met"] for name, value in report["targets"].items()}
    report["verdict"] = verdict(speedup, ratios["collection_speedup_one_over_2_workers"],
                                ratios["collection_share_one_process"],
                                valid=not args.smoke and args.rounds >= MIN_ROUNDS)
    emit(report, args.out)


if __name__ == "__main__":
    main()
