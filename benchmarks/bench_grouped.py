"""Env steps per second of GroupedCollector vs TorchRL's stock Collector vs a raw gymnasium loop.

Same env, same number of sub-envs (G x K), same chunk policy (an ActionChunkPolicy queried
every H' steps), measured side by side in one run (rounds interleave the candidates):

* ``grouped``: ``GroupedCollector`` on a ``SerialEnv`` of ``GymWrapper`` (shared resets, partial steps);
* ``stock``: TorchRL's ``Collector`` on the same ``SerialEnv`` wrapped in ``MultiAction``;
* ``grouped_group_env`` / ``stock_group_env``: the same two collectors on a
  ``GymnasiumGroupEnv`` (the G x K gymnasium envs inside ONE TorchRL env: TorchRL's per-step
  overhead is paid once per batch step instead of once per sub-env);
* ``raw``: a Python loop over ``gymnasium`` envs calling the same policy every H' steps.

Env steps are counted at the simulators (a ``StepCounter`` wrapper on every candidate's
gymnasium envs), so a chunk cut short by a done counts what it executed.

Then the worker scaling of ``MultiSyncCollector(collector_class=partial(GroupedCollector, ...))``
over ``GymnasiumGroupEnv`` on FetchReach: env steps/s with 1 and 2 workers (each worker owns
G x K slots), beside a raw-process calibration with no collector at all, interleaved in the
same rounds: 1 and 2 processes each running (a) the raw gymnasium loop of one worker's batch
(same envs, same policy, same steps) and (b) a CPU-bound torch loop. Their 2-over-1 throughput
is what the machine gives two processes (about 2 on two idle cores, less on a loaded or
smaller machine); the collector's scaling is judged against it, so that a machine limit is
not read as a collector limit.

    python benchmarks/bench_grouped.py [--device cuda] [--rounds 7] [--threads 1] [--out results.json] [--smoke]

``--device`` (default: cuda when there is one, else cpu) is where the policy of the in-process
candidates runs (all five alike): the simulators stay on the CPU, and every query moves the
observations to the device and the chunk back (``experiments.device.act_on_device``; on CUDA the clock
synchronizes the device). The worker-scaling part keeps every policy on the CPU, beside its
worker's simulators, on any ``--device`` (it measures process scaling, not the device).

``--threads`` sets torch's intra-op threads of this process (default 1: the policy is a small
MLP on a batch of G x K, and two threads on a 2-core machine that runs anything else slow
every policy query ~50x through contention); the scaling workers and the calibration
processes use one thread each. Ratios are per round (benchmarks/timing.py); a ratio of env
steps/s is the per-round time ratio times the ratio of mean env steps per call.

Targets: grouped >= 1.0x stock; grouped >= 0.85x raw on the simulator-bound env (FetchReach);
worker scaling >= 0.9x the raw-process scaling of the same machine. Prints one JSON document.
"""

from __future__ import annotations

import argparse
import functools
import multiprocessing

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, GymWrapper, SerialEnv, TransformedEnv
from torchrl.envs.transforms import MultiAction
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.envs import HAS_GYMNASIUM_ROBOTICS, register_gymnasium_robotics
from torchrl_tmpo.envs.gymnasium_group_env import GymnasiumGroupEnv
from torchrl_tmpo.experiments.device import act_on_device, add_device_arguments
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
from timing import (  # benchmarks/timing.py
    add_arguments,
    device_clock,
    emit,
    machine,
    measure,
    pin_threads,
    summarize,
    target,
)

GROUPS, SLOTS, HORIZON, EXECUTE, MAX_STEPS = 2, 4, 4, 4, 40
SMOKE_MAX_STEPS = 8
ENVS = {"pointmaze": ("PointMaze_UMaze-v3", "observation"), "fetch_reach": ("FetchReach-v4", "observation")}
SCALING_ENV, SCALING_WORKERS = "fetch_reach", (1, 2)
TORCH_LOOP = {"size": 256, "iterations": 300}  # the CPU-bound calibration loop of one call (~0.1 s)


def make_policy(observation_dim: int, action_dim: int) -> ActionChunkPolicy:
    torch.manual_seed(0)
    net = ChunkVelocity(HORIZON, action_dim, observation_dim, hidden=32, num_blocks=1)
    sampler = FlowSampler(net, FlowSDE(0.5), event_shape=(HORIZON, action_dim), num_steps=2)
    return ActionChunkPolicy(sampler, execute_horizon=EXECUTE)


class StepCounter(gymnasium.Wrapper):
    """Counts the steps its env executes: one definition of an env step for every candidate.

    (The stock Collector's ``frames x H'`` over-counts the chunks that a done cuts short, e.g.
    FetchReach's 50-step episodes end 2 steps into a 4-step chunk: a 4% over-count.)
    """

    total = 0  # all counted envs of this process

    def step(self, action):
        StepCounter.total += 1
        return self.env.step(action)


def make_env(env_id: str) -> gymnasium.Env:
    """``gymnasium.make(env_id)`` after registering gymnasium-robotics' envs in this process (workers too)."""
    register_gymnasium_robotics()
    return gymnasium.make(env_id)


def make_counted(env_id: str) -> gymnasium.Env:
    return StepCounter(make_env(env_id))


def serial_env(env_id: str) -> SerialEnv:
    return SerialEnv(GROUPS * SLOTS, lambda: GymWrapper(make_counted(env_id)))


def group_env_factory(env_id: str, counted: bool = True) -> functools.partial:
    """Builds the G x K gymnasium envs as one TorchRL env (picklable: importable callables only)."""
    return functools.partial(GymnasiumGroupEnv, functools.partial(make_counted if counted else make_env, env_id),
                             GROUPS * SLOTS)


def counted_call(run):
    """``run`` plus the env steps it executed (accumulated in the returned record)."""
    record = {"steps": 0, "calls": 0}

    def call() -> None:
        before = StepCounter.total
        run()
        record["steps"] += StepCounter.total - before
        record["calls"] += 1

    return call, record


def grouped_runner(env: EnvBase, policy, max_steps: int):
    """One batch of GroupedCollector per call (env and collector built once)."""
    collector = GroupedCollector(env, policy, groups_per_batch=GROUPS, group_size=SLOTS, max_steps=max_steps)
    batches = iter(collector)
    return (lambda: next(batches)), collector.shutdown


def stock_runner(env: EnvBase, policy, max_steps: int):
    """One batch of TorchRL's Collector (with MultiAction) per call."""
    env = TransformedEnv(env, MultiAction())
    queries = max_steps // EXECUTE
    collector = Collector(env, policy, frames_per_batch=GROUPS * SLOTS * queries, total_frames=-1)
    batches = iter(collector)
    return (lambda: next(batches)), collector.shutdown


def raw_loop(envs: list[gymnasium.Env], observation_key: str, policy, max_steps: int) -> int:
    """A Python loop over gymnasium envs, the same policy every H' steps; returns the env steps."""
    observations = [env.reset(seed=i // SLOTS)[0][observation_key] for i, env in enumerate(envs)]
    for _ in range(max_steps // EXECUTE):
        obs = torch.as_tensor(np.stack(observations), dtype=torch.float32)
        with torch.no_grad():
            chunk = policy(TensorDict({"observation": obs}, [len(envs)]))["action"].numpy()
        for i, env in enumerate(envs):
            for j in range(EXECUTE):
                observation, *_ = env.step(chunk[i, j])
            observations[i] = observation[observation_key]
    return len(envs) * (max_steps // EXECUTE) * EXECUTE


def raw_runner(env_id: str, observation_key: str, policy, max_steps: int):
    """``raw_loop`` over G x K counted gymnasium envs (built once)."""
    envs = [make_counted(env_id) for _ in range(GROUPS * SLOTS)]
    return (lambda: raw_loop(envs, observation_key, policy, max_steps)), lambda: [env.close() for env in envs]


def env_dims(env_id: str, observation_key: str) -> tuple[int, int]:
    probe = make_env(env_id)
    dims = probe.observation_space[observation_key].shape[0], probe.action_space.shape[0]
    probe.close()
    return dims


def rate_ratio(time_ratio: dict, work_factor: float) -> dict:
    """The per-round ratio of throughputs ``rate_a / rate_b`` from the per-round time ratio ``t_b / t_a``
    and the ratio of mean work per call ``work_a / work_b`` (a positive factor keeps the quartiles)."""
    per_round = [value * work_factor for value in time_ratio["per_round"]]
    return {"of": f"{time_ratio['of']} x {work_factor:.4g} (work per call)", **summarize(per_round),
            "per_round": [float(f"{value:.4g}") for value in per_round]}


def bench_env(env_id: str, observation_key: str, args, max_steps: int) -> dict:
    """The five in-process candidates on one env, the policy on ``args.device``."""
    policy = act_on_device(make_policy(*env_dims(env_id, observation_key)), args.device)
    runners = {"grouped": grouped_runner(serial_env(env_id), policy, max_steps),
               "stock": stock_runner(serial_env(env_id), policy, max_steps),
               "grouped_group_env": grouped_runner(group_env_factory(env_id)(), policy, max_steps),
               "stock_group_env": stock_runner(group_env_factory(env_id)(), policy, max_steps),
               "raw": raw_runner(env_id, observation_key, policy, max_steps)}
    try:
        calls = {name: counted_call(run) for name, (run, _) in runners.items()}
        pairs = {"grouped_over_stock": ("grouped", "stock"), "grouped_over_raw": ("grouped", "raw"),
                 "group_env.grouped_over_stock": ("grouped_group_env", "stock_group_env"),
                 "group_env.grouped_over_raw": ("grouped_group_env", "raw"),
                 "group_env.grouped_over_grouped_serial_env": ("grouped_group_env", "grouped")}
        result = measure({name: call for name, (call, _) in calls.items()}, args.rounds, warmup=args.warmup,
                         ratios={name: (b, a) for name, (a, b) in pairs.items()},  # t_b / t_a
                         clock=device_clock(args.device))
    finally:
        for _, close in runners.values():
            close()
    # Mean env steps per call (all calls; equal for all but the stock collector, which continues
    # its episodes across batches), over the median seconds per call.
    steps = {name: record["steps"] / record["calls"] for name, (_, record) in calls.items()}
    seconds = {name: value["median"] for name, value in result["seconds_per_call"].items()}
    ratios = {name: rate_ratio(result["ratios"][name], steps[a] / steps[b]) for name, (a, b) in pairs.items()}
    return {"env_steps_per_call": steps, "seconds_per_call": result["seconds_per_call"],
            "calls_per_sample": result["calls_per_sample"],
            "env_steps_per_second_at_median": {name: steps[name] / seconds[name] for name in steps}, "ratios": ratios}


def _calibration_process(connection, kind: str, env_id: str, observation_key: str, max_steps: int) -> None:
    """A process with no collector: on each "run", one worker batch's raw loop, or the torch loop."""
    torch.set_num_threads(1)
    if kind == "raw_gym":
        envs = [make_env(env_id) for _ in range(GROUPS * SLOTS)]
        policy = make_policy(*env_dims(env_id, observation_key))
        work = functools.partial(raw_loop, envs, observation_key, policy, max_steps)
    else:
        a = torch.randn(TORCH_LOOP["size"], TORCH_LOOP["size"])

        def work() -> int:
            b = a
            for _ in range(TORCH_LOOP["iterations"]):
                b = torch.tanh(a @ b)
            return TORCH_LOOP["iterations"]

    connection.send("ready")
    while connection.recv() == "run":
        connection.send(work())


class CalibrationProcesses:
    """``count`` processes doing the same work at once; a call returns the work done (env steps or loop iterations)."""

    def __init__(self, count: int, kind: str, env_id: str, observation_key: str, max_steps: int) -> None:
        context = multiprocessing.get_context("spawn")
        self.connections, self.processes = [], []
        for _ in range(count):
            parent, child = context.Pipe()
            process = context.Process(target=_calibration_process, daemon=True,
                                      args=(child, kind, env_id, observation_key, max_steps))
            process.start()
            self.connections.append(parent)
            self.processes.append(process)
        for connection in self.connections:
            if connection.recv() != "ready":
                raise RuntimeError("a calibration process failed to start")
        self.work = self.calls = 0

    def __call__(self) -> None:
        for connection in self.connections:
            connection.send("run")
        self.work += sum(connection.recv() for connection in self.connections)
        self.calls += 1

    def close(self) -> None:
        for connection, process in zip(self.connections, self.processes):
            try:
                connection.send("stop")
            except (BrokenPipeError, OSError):
                pass
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()


def _next_batch(batches, record: dict) -> None:
    """Collects one batch of a multi-process collector and counts its env steps."""
    record["work"] += int(next(batches)["trajectories", "env_steps"].sum())
    record["calls"] += 1


def bench_scaling(env_id: str, observation_key: str, args, max_steps: int) -> dict:
    """Env steps/s of MultiSyncCollector over GroupedCollector workers (one GymnasiumGroupEnv each),
    beside 1 and 2 calibration processes with no collector.

    Everything is built first and the calls interleaved: the workers of a MultiSyncCollector and
    the calibration processes idle until asked, so only the timed candidate runs.
    """
    policy = make_policy(*env_dims(env_id, observation_key))
    policy.generator = None  # noise from each worker's global RNG, as in the calibration processes
    collectors, schemes, pools, candidates, records = [], [], [], {}, {}
    try:
        for workers in SCALING_WORKERS:
            # The collector's default weight sync, held here to be shut down explicitly: left to its
            # __del__ at interpreter exit, it starts a queue thread during finalization and the
            # process never exits (torchrl 0.15). atomic=False: the current default, without its warning.
            schemes.append(SharedMemWeightSyncScheme(atomic=False))
            collector = MultiSyncCollector(
                [group_env_factory(env_id, counted=False)] * workers, policy,
                collector_class=functools.partial(GroupedCollector, groups_per_batch=GROUPS, group_size=SLOTS,
                                                  max_steps=max_steps),
                # Frames are trajectory groups: a batch holds workers x G groups.
                frames_per_batch=workers * GROUPS, total_frames=-1, cat_results=0, use_buffers=True,
                weight_sync_schemes={"policy": schemes[-1]},
            )
            collectors.append(collector)
            record = records[f"collector_{workers}_workers"] = {"work": 0, "calls": 0}

            candidates[f"collector_{workers}_workers"] = functools.partial(_next_batch, iter(collector), record)
        for kind in ("raw_gym", "torch_loop"):
            for count in SCALING_WORKERS:
                pool = CalibrationProcesses(count, kind, env_id, observation_key, max_steps)
                pools.append(pool)
                candidates[f"{kind}_{count}_processes"] = pool
        low, high = SCALING_WORKERS
        families = {"collector": "collector_{}_workers", "raw_gym": "raw_gym_{}_processes",
                    "torch_loop": "torch_loop_{}_processes"}
        result = measure(candidates, args.rounds, warmup=args.warmup,
                         ratios={family: (name.format(low), name.format(high)) for family, name in families.items()})
    finally:
        for collector in collectors:
            collector.shutdown()
        for scheme in schemes:
            scheme.shutdown()
        for pool in pools:
            pool.close()
    for pool, name in zip(pools, [n for n in candidates if not n.startswith("collector")]):
        records[name] = {"work": pool.work, "calls": pool.calls}
    work = {name: record["work"] / record["calls"] for name, record in records.items()}
    scaling = {f"{family}_{high}_over_{low}": rate_ratio(result["ratios"][family],
                                                         work[name.format(high)] / work[name.format(low)])
               for family, name in families.items()}
    collector, raw = scaling[f"collector_{high}_over_{low}"], scaling[f"raw_gym_{high}_over_{low}"]
    relative = [c / r for c, r in zip(collector["per_round"], raw["per_round"])]
    scaling["collector_scaling_over_raw_gym_scaling"] = {"of": "per round", **summarize(relative),
                                                         "per_round": [float(f"{v:.4g}") for v in relative]}
    return {"env": env_id, "work_per_call": work, "work_unit": "env steps (torch_loop: loop iterations)",
            "seconds_per_call": result["seconds_per_call"], "calls_per_sample": result["calls_per_sample"],
            "ratios": scaling}


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_arguments(parser)
    add_device_arguments(parser)
    return parser


def main() -> None:
    args = make_parser().parse_args()
    pin_threads(args.threads)
    if not HAS_GYMNASIUM_ROBOTICS:
        raise SystemExit("bench_grouped needs gymnasium-robotics (pip install 'torchrl-tmpo[robotics]').")
    max_steps = SMOKE_MAX_STEPS if args.smoke else MAX_STEPS
    report = {"benchmark": "bench_grouped", "machine": machine(args),
              "settings": {"groups": GROUPS, "slots_per_group": SLOTS, "horizon": HORIZON, "execute": EXECUTE,
                           "max_steps": max_steps, "scaling_workers": list(SCALING_WORKERS),
                           "torch_loop": TORCH_LOOP,
                           "policy_device": {"in_process": str(args.device), "worker_scaling": "cpu"},
                           "note": "envs are built once; each timed call collects one batch; env steps counted at "
                                   "the simulators"}}
    for name, (env_id, observation_key) in ENVS.items():
        report[name] = bench_env(env_id, observation_key, args, max_steps)
    report["worker_scaling"] = bench_scaling(*ENVS[SCALING_ENV], args, max_steps)
    scaling = report["worker_scaling"]["ratios"]
    report["targets"] = {
        **{f"{name}.grouped_over_stock": target(report[name]["ratios"]["grouped_over_stock"], ">=", 1.0)
           for name in ENVS},
        f"{SCALING_ENV}.grouped_over_raw": target(report[SCALING_ENV]["ratios"]["grouped_over_raw"], ">=", 0.85),
        f"{SCALING_ENV}.group_env.grouped_over_raw":
            target(report[SCALING_ENV]["ratios"]["group_env.grouped_over_raw"], ">=", 0.85),
        "worker_scaling.collector_scaling_over_raw_gym_scaling":
            target(scaling["collector_scaling_over_raw_gym_scaling"], ">=", 0.9),
    }
    report["targets_met"] = {name: value["met"] for name, value in report["targets"].items()}
    emit(report, args.out)


if __name__ == "__main__":
    main()
