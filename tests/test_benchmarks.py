"""The benchmark harness (benchmarks/timing.py) and smoke runs of the scripts (no timing asserted).

The harness tests use a fake clock; the script runs (slow: ``make test-slow``) use ``--smoke
--device cpu`` configurations and check only the shape of the JSON they print (and that it
names the device and dtype it ran with). The ``--device`` parsing and the FLUX-size
transformer's shape are checked in-process (cheap: no benchmark runs).
"""

import argparse
import importlib
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import timing


class FakeClock:
    """A clock that moves only when a candidate says how long it took."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def test_rounds_interleave_candidates_after_the_warm_up():
    calls = []
    clock = FakeClock()

    def candidate(name):
        return lambda: (calls.append(name), clock.advance(1.0))

    timing.measure({"a": candidate("a"), "b": candidate("b"), "c": candidate("c")}, 3, warmup=1,
                   min_seconds=0.0, clock=clock)
    assert calls == ["a", "b", "c"] * 4  # one warm-up round, then 3 timed rounds A, B, C, A, B, C, ...


def test_ratios_are_computed_within_each_round():
    clock = FakeClock()
    load = iter([1, 1] + [1, 1, 5, 5, 1, 1, 9, 9, 1, 1])  # warm-up, then a load that drifts round by round
    a = lambda: clock.advance(1.0 * next(load))
    b = lambda: clock.advance(2.0 * next(load))
    report = timing.measure({"a": a, "b": b}, 5, ratios={"b_over_a": ("b", "a"), "sum": (("a", "b"), "a")},
                            min_seconds=0.0, clock=clock)
    assert report["seconds_per_call"]["a"] == {"median": 1.0, "q1": 1.0, "q3": 5.0, "iqr": 4.0}
    ratio = report["ratios"]["b_over_a"]
    assert ratio["per_round"] == [2.0] * 5 and ratio["median"] == 2.0 and ratio["iqr"] == 0.0
    assert report["ratios"]["sum"]["median"] == 3.0 and report["ratios"]["sum"]["of"] == "(a + b) / (a)"


def test_differences_are_computed_within_each_round_in_milliseconds():
    clock = FakeClock()
    load = iter([1, 1] + [1, 1, 3, 3, 1, 1])  # warm-up, then a round three times as slow
    full = lambda: clock.advance(0.004 * next(load))
    part = lambda: clock.advance(0.003 * next(load))
    report = timing.measure({"full": full, "part": part}, 3, differences={"saved": ("full", "part")},
                            min_seconds=0.0, clock=clock)
    saved = report["differences_ms"]["saved"]
    assert saved["of"] == "full - part"
    assert saved["per_round"] == pytest.approx([1.0, 3.0, 1.0]) and saved["median"] == pytest.approx(1.0)
    assert "differences_ms" not in timing.measure({"a": lambda: clock.advance(1.0)}, 1, min_seconds=0.0, clock=clock)


def test_short_candidates_are_repeated_per_sample_and_timed_per_call():
    clock = FakeClock()
    report = timing.measure({"fast": lambda: clock.advance(0.0625), "slow": lambda: clock.advance(1.0)}, 2,
                            min_seconds=0.25, clock=clock)
    assert report["calls_per_sample"] == {"fast": 4, "slow": 1}
    assert report["seconds_per_call"]["fast"]["median"] == 0.0625


def test_setup_runs_untimed_before_every_call():
    clock = FakeClock()
    setups = []
    report = timing.measure({"a": lambda: clock.advance(1.0)}, 3, setup={"a": lambda: (setups.append(1),
                                                                                       clock.advance(100.0))},
                            min_seconds=0.0, clock=clock)
    assert len(setups) == 4 and report["seconds_per_call"]["a"]["median"] == 1.0


def test_targets_judge_the_median_and_say_whether_the_iqr_is_clear():
    ratio = timing.summarize([1.0, 1.05, 1.08, 1.2, 1.3])
    assert timing.target(ratio, "<=", 1.10) == {"target": "<= 1.1", "measured_median": 1.08,
                                                 "measured_iqr": [1.05, 1.2], "met": True, "iqr_clear": False}
    assert timing.target(ratio, ">=", 1.0)["iqr_clear"] is True
    assert timing.summarize([3.0]) == {"median": 3.0, "q1": 3.0, "q3": 3.0, "iqr": 0.0}


@pytest.mark.slow
@pytest.mark.parametrize("script, ratio_path", [
    ("bench_loss.py", ("chunk_small", "ratios", "anchored_over_log_prob_plus_reference")),
    ("bench_tree.py", ("mlp", "ratios", "speedup_tree_over_independent")),
    ("bench_grouped.py", ("worker_scaling", "ratios", "collector_scaling_over_raw_gym_scaling")),
    ("bench_collector_workers.py", ("ratios", "end_to_end_update_speedup")),
    ("bench_collector_workers.py --task metaworld", ("ratios", "end_to_end_update_speedup")),
    ("bench_collector_workers.py --task robosuite", ("ratios", "end_to_end_update_speedup")),
])
def test_benchmark_prints_one_json_document_with_its_ratios(script, ratio_path, tmp_path):
    script, *options = script.split()
    if script in ("bench_grouped.py", "bench_collector_workers.py"):
        task = options[-1] if options else "fetch"  # bench_grouped runs gymnasium-robotics too
        pytest.importorskip("gymnasium_robotics" if task == "fetch" else task)
    report = _smoke(script, tmp_path, "--rounds", "2", "--threads", "1", *options)
    if options == ["--task", "metaworld"]:
        assert report["settings"]["task"] == "metaworld" and report["settings"]["groups_per_worker"] == 10
    if options == ["--task", "robosuite"]:  # the smoke run's G = 2: one group per worker, at the task's noise
        assert report["settings"]["groups_per_worker"] == 1 and report["settings"]["noise_level"] == 0.3
    assert report["machine"]["torch_threads"] == 1 and report["machine"]["rounds"] == 2
    ratio = report
    for key in ratio_path:
        ratio = ratio[key]
    assert {"median", "q1", "q3", "iqr", "per_round"} <= set(ratio) and len(ratio["per_round"]) == 2
    for value in report["targets"].values():
        if isinstance(value, dict):
            assert isinstance(value["met"], bool) and isinstance(value["measured_median"], float)
    assert all(isinstance(met, bool) for met in report["targets_met"].values()) and report["targets_met"]


def _smoke(script: str, tmp_path: Path, *options: str) -> dict:
    """``script --smoke --device cpu --out ... options``: its JSON, checked to name the device and dtype."""
    out = tmp_path / "report.json"
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--smoke", "--device", "cpu",
                             "--out", str(out), *options], capture_output=True, text=True, check=True)
    report = json.loads(result.stdout)
    assert json.loads(out.read_text()) == report
    assert report["machine"]["device"] == "cpu" and report["machine"]["device_name"]
    assert report["machine"]["dtype"] in ("float32", "bfloat16", "float16")
    return report


def test_the_stage_benchmark_reports_each_first_epoch_stage_over_its_rounds(tmp_path):
    # The script itself refuses to time a variant whose loss differs from the full loss's.
    report = _smoke("bench_loss_stages.py", tmp_path, "--rounds", "2", "--threads", "1")
    assert set(report["stage_cost_ms"]) == {"read", "target", "record", "all"}
    assert report["stage_cost_ms"]["target"]["of"] == "full - without_target"
    assert all(len(cost["per_round"]) == 2 for cost in report["stage_cost_ms"].values())
    assert set(report["ratios"]) == {f"{name}_over_log_prob_plus_reference" for name in
                                     ("full", "without_read", "without_target", "without_record", "without_all")}


@pytest.mark.slow
def test_the_flux_size_smoke_runs_the_flux_size_path_under_bf16_autocast(tmp_path):
    pytest.importorskip("diffusers")
    report = _smoke("bench_tree.py", tmp_path, "--rounds", "2", "--config", "flux_size", "--dtype", "bfloat16")
    assert report["config"] == ["flux_size"] and "mlp" not in report and "flux_tiny" not in report
    model = report["flux_size"]["model"]
    assert model["class"] == "FluxTransformer2DModel" and model["autocast_dtype"] == "bfloat16"
    assert report["machine"]["dtype"] == "bfloat16"
    assert set(report["targets_met"]) == {f"flux_size.{key}" for key in
                                          ("speedup_tree_over_independent", "collector_over_bare_model",
                                           "speedup_unique_over_per_leaf_scoring")}


@pytest.mark.slow
def test_bench_lora_prints_one_json_document_naming_the_device(tmp_path):
    pytest.importorskip("diffusers")
    report = _smoke("bench_lora.py", tmp_path)
    assert [(row["model"], row["mode"]) for row in report["rows"]] == [("flux", "full"), ("flux", "lora"),
                                                                      ("sd3", "full"), ("sd3", "lora")]
    for row in report["rows"]:
        assert row["device"] == "cpu" and row["peak_device_memory_mib"] is None
        assert {"median", "q1", "q3", "iqr"} <= set(row["seconds_per_update"])


# Every script of ours takes --device (bench_loss.py and bench_loss_stages.py parse their own: their smoke runs
# above check it).
PARSERS = {"bench_tree": None, "bench_grouped": "gymnasium", "bench_collector_workers": "gymnasium",
           "bench_lora": None}


def _parser(name: str) -> argparse.ArgumentParser:
    if PARSERS[name]:
        pytest.importorskip(PARSERS[name])
    return importlib.import_module(name).make_parser()


@pytest.mark.parametrize("name", list(PARSERS))
@pytest.mark.parametrize("device", ["no-such-device", "cuda:99"])
def test_a_bad_device_is_refused_naming_the_flag_and_the_value(name, device, capsys):
    with pytest.raises(SystemExit) as error:
        _parser(name).parse_args(["--device", device])
    assert error.value.code == 2
    message = capsys.readouterr().err
    assert "--device" in message and repr(device) in message


@pytest.mark.parametrize("name", list(PARSERS))
def test_the_device_defaults_to_cuda_when_there_is_one(name):
    args = _parser(name).parse_args([])
    assert args.device == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert _parser(name).parse_args(["--device", "cpu"]).device == torch.device("cpu")


def test_the_flux_size_config_builds_the_documented_transformer():
    diffusers = pytest.importorskip("diffusers")
    import bench_tree

    full = bench_tree.MODELS["flux_size"]
    with torch.device("meta"):  # its shape, without 0.6 GB of weights
        transformer = bench_tree.flux_transformer(full)
    config = transformer.config
    assert isinstance(transformer, diffusers.FluxTransformer2DModel)
    assert (config.attention_head_dim, config.num_attention_heads, config.num_layers, config.num_single_layers) \
        == (128, 8, 2, 4)
    assert (config.in_channels, config.joint_attention_dim, config.pooled_projection_dim) == (64, 4096, 768)
    assert tuple(config.axes_dims_rope) == (16, 56, 56) and full["latent"] == [16, 32, 32]
    parameters = sum(p.numel() for p in transformer.parameters())
    assert parameters == bench_tree.FLUX_SIZE_PARAMETERS and f"{parameters:,}" in bench_tree.__doc__
    # The smoke model: the same builder, shrunk (1 + 2 blocks, width 32), cheap on a CPU.
    smoke_spec = bench_tree.SMOKE_MODELS["flux_size"]
    smoke = bench_tree.flux_transformer(smoke_spec)
    assert isinstance(smoke, diffusers.FluxTransformer2DModel)
    assert smoke.config.in_channels == 4 * smoke_spec["latent"][0]
    assert {key: smoke.config[key] for key in smoke_spec["transformer"]} == \
        {**smoke_spec["transformer"], "axes_dims_rope": tuple(smoke_spec["transformer"]["axes_dims_rope"])}
    assert sum(p.numel() for p in smoke.parameters()) < 200_000


def test_machine_records_the_device_and_dtype():
    args = argparse.Namespace(rounds=7, warmup=1, smoke=False, device=torch.device("cpu"), dtype="bfloat16")
    info = timing.machine(args)
    assert (info["device"], info["dtype"], info["verdict"]) == ("cpu", "bfloat16", "full") and info["device_name"]
    plain = timing.machine(argparse.Namespace(rounds=7, warmup=1, smoke=False))  # a script without --device
    assert (plain["device"], plain["dtype"]) == ("cpu", "float32")


def test_the_clock_synchronizes_only_on_cuda():
    assert timing.device_clock("cpu") is time.perf_counter and timing.device_clock(None) is time.perf_counter
    if torch.cuda.is_available():
        clock = timing.device_clock("cuda")
        assert clock is not time.perf_counter and isinstance(clock(), float)
