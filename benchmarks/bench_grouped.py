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
G x K slots).

    python benchmarks/bench_grouped.py [--rounds 3] [--scaling-batches 5] [--threads 1] [--out results.json]

``--threads`` sets torch's intra-op threads of this process (default 1: the policy is a small
MLP on a batch of G x K, and two threads on a 2-core machine that runs anything else slow
every policy query ~50x through contention); the scaling workers use one thread each.

Targets: grouped >= 1.0x stock; grouped >= 0.85x raw on the simulator-bound env (FetchReach);
near-linear worker scaling. Prints JSON.
"""

from __future__ import annotations

import argparse
import functools

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, GymWrapper, SerialEnv, TransformedEnv
from torchrl.envs.transforms import MultiAction
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.envs import HAS_GYMNASIUM_ROBOTICS
from torchrl_tmpo.envs.gymnasium_group_env import GymnasiumGroupEnv
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
from timing import emit, median_times  # benchmarks/timing.py

GROUPS, SLOTS, HORIZON, EXECUTE, MAX_STEPS = 2, 4, 4, 4, 40
ENVS = {"pointmaze": ("PointMaze_UMaze-v3", "observation"), "fetch_reach": ("FetchReach-v4", "observation")}
SCALING_ENV, SCALING_WORKERS = "fetch_reach", (1, 2)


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


def make_counted(env_id: str) -> gymnasium.Env:
    return StepCounter(gymnasium.make(env_id))


def serial_env(env_id: str) -> SerialEnv:
    return SerialEnv(GROUPS * SLOTS, lambda: GymWrapper(make_counted(env_id)))


def group_env_factory(env_id: str, counted: bool = True) -> functools.partial:
    """Builds the G x K gymnasium envs as one TorchRL env (picklable: importable callables only)."""
    make_env = functools.partial(make_counted if counted else gymnasium.make, env_id)
    return functools.partial(GymnasiumGroupEnv, make_env, GROUPS * SLOTS)


def counted_call(run):
    """``run`` plus the env steps it executed (accumulated in the returned record)."""
    record = {"steps": 0, "calls": 0}

    def call() -> None:
        before = StepCounter.total
        run()
        record["steps"] += StepCounter.total - before
        record["calls"] += 1

    return call, record


def grouped_runner(env: EnvBase, policy):
    """One batch of GroupedCollector per call (env and collector built once)."""
    collector = GroupedCollector(env, policy, num_groups=GROUPS, group_size=SLOTS, max_steps=MAX_STEPS)
    batches = iter(collector)
    return (lambda: next(batches)), collector.shutdown


def stock_runner(env: EnvBase, policy):
    """One batch of TorchRL's Collector (with MultiAction) per call."""
    env = TransformedEnv(env, MultiAction())
    queries = MAX_STEPS // EXECUTE
    collector = Collector(env, policy, frames_per_batch=GROUPS * SLOTS * queries, total_frames=-1)
    batches = iter(collector)
    return (lambda: next(batches)), collector.shutdown


def raw_runner(env_id: str, observation_key: str, policy):
    """A Python loop over gymnasium envs (built once), the same policy every H' steps."""
    envs = [make_counted(env_id) for _ in range(GROUPS * SLOTS)]

    def run() -> None:
        observations = [env.reset(seed=i // SLOTS)[0][observation_key] for i, env in enumerate(envs)]
        for _ in range(MAX_STEPS // EXECUTE):
            obs = torch.as_tensor(np.stack(observations), dtype=torch.float32)
            with torch.no_grad():
                chunk = policy(TensorDict({"observation": obs}, [len(envs)]))["action"].numpy()
            for i, env in enumerate(envs):
                for j in range(EXECUTE):
                    observation, *_ = env.step(chunk[i, j])
                observations[i] = observation[observation_key]

    return run, lambda: [env.close() for env in envs]


def bench_env(env_id: str, observation_key: str, rounds: int) -> dict:
    probe = gymnasium.make(env_id)
    observation_dim = probe.observation_space[observation_key].shape[0]
    action_dim = probe.action_space.shape[0]
    probe.close()
    policy = make_policy(observation_dim, action_dim)
    runners = {"grouped": grouped_runner(serial_env(env_id), policy),
               "stock": stock_runner(serial_env(env_id), policy),
               "grouped_group_env": grouped_runner(group_env_factory(env_id)(), policy),
               "stock_group_env": stock_runner(group_env_factory(env_id)(), policy),
               "raw": raw_runner(env_id, observation_key, policy)}
    calls = {name: counted_call(run) for name, (run, _) in runners.items()}
    for call, _ in calls.values():
        call()  # builds what the collectors build lazily
    seconds = median_times({name: call for name, (call, _) in calls.items()}, rounds)
    for _, close in runners.values():
        close()
    # Mean env steps per call (all calls; equal for all but the stock collector, which continues
    # its episodes across batches), over the median seconds per call.
    steps = {name: record["steps"] / record["calls"] for name, (_, record) in calls.items()}
    rate = {name: steps[name] / seconds[name] for name in steps}
    return {"env_steps": steps, "median_seconds": seconds, "env_steps_per_second": rate,
            "grouped_over_stock": rate["grouped"] / rate["stock"], "grouped_over_raw": rate["grouped"] / rate["raw"],
            "group_env": {"grouped_over_stock": rate["grouped_group_env"] / rate["stock_group_env"],
                          "grouped_over_raw": rate["grouped_group_env"] / rate["raw"],
                          "grouped_over_grouped_serial_env": rate["grouped_group_env"] / rate["grouped"]}}


def bench_scaling(env_id: str, observation_key: str, batches: int) -> dict:
    """Env steps/s of MultiSyncCollector over GroupedCollector workers (one GymnasiumGroupEnv each).

    Both collectors are built first and their batches interleaved (median_times): the workers of
    a MultiSyncCollector idle until asked for a batch, so only the timed one runs.
    """
    probe = gymnasium.make(env_id)
    observation_dim, action_dim = probe.observation_space[observation_key].shape[0], probe.action_space.shape[0]
    probe.close()
    policy = make_policy(observation_dim, action_dim)
    policy.generator = None  # a torch.Generator does not pickle to the workers
    collectors, schemes, calls = [], [], {}
    for workers in SCALING_WORKERS:
        # The collector's default weight sync, held here to be shut down explicitly: left to its
        # __del__ at interpreter exit, it starts a queue thread during finalization and the
        # process never exits (torchrl 0.15). atomic=False: the current default, without its warning.
        schemes.append(SharedMemWeightSyncScheme(atomic=False))
        collector = MultiSyncCollector(
            [group_env_factory(env_id, counted=False)] * workers, policy,
            collector_class=functools.partial(GroupedCollector, num_groups=GROUPS, group_size=SLOTS,
                                              max_steps=MAX_STEPS),
            frames_per_batch=workers * GROUPS * SLOTS, total_frames=-1, cat_results=0, use_buffers=True,
            weight_sync_schemes={"policy": schemes[-1]},
        )
        collectors.append(collector)
        record = {"steps": 0, "calls": 0}

        def call(batches=iter(collector), record=record) -> None:
            record["steps"] += int(next(batches)["trajectories", "env_steps"].sum())
            record["calls"] += 1

        calls[f"{workers}_workers"] = (call, record)
    for call, _ in calls.values():
        call()  # starts the workers, builds their envs
    seconds = median_times({name: call for name, (call, _) in calls.items()}, batches)
    for collector, scheme in zip(collectors, schemes):
        collector.shutdown()
        scheme.shutdown()
    rate = {name: record["steps"] / record["calls"] / seconds[name] for name, (_, record) in calls.items()}
    low, high = SCALING_WORKERS
    return {"env": env_id, "batches_timed": batches, "median_seconds_per_batch": seconds,
            "env_steps_per_second": rate,
            f"ratio_{high}_over_{low}_workers": rate[f"{high}_workers"] / rate[f"{low}_workers"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--scaling-batches", type=int, default=5, help="timed batches per worker count")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads of this process")
    parser.add_argument("--out", type=str, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not HAS_GYMNASIUM_ROBOTICS:
        raise SystemExit("bench_grouped needs gymnasium-robotics (pip install 'torchrl-tmpo[robotics]').")
    report = {"settings": {"groups": GROUPS, "slots_per_group": SLOTS, "horizon": HORIZON, "execute": EXECUTE,
                           "max_steps": MAX_STEPS, "torch_threads": args.threads,
                           "note": "envs are built once; each timed call collects one batch; env steps counted at "
                                   "the simulators"},
              "targets": {"grouped_over_stock": ">= 1.0", "grouped_over_raw (simulator-bound)": ">= 0.85",
                          "worker scaling (2 cores)": "near-linear"}}
    for name, (env_id, observation_key) in ENVS.items():
        report[name] = bench_env(env_id, observation_key, args.rounds)
    report["worker_scaling"] = bench_scaling(*ENVS[SCALING_ENV], args.scaling_batches)
    emit(report, args.out)


if __name__ == "__main__":
    main()
