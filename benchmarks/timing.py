"""The timing harness shared by the benchmark scripts.

Why each piece is there (a verdict must not flip with the thread count or the machine load):

* ``--threads`` pins torch's intra-op threads (``torch.set_num_threads``; default 1) and the
  report records it: two threads on a 2-core machine that runs anything else turn every small
  kernel into a contention test.
* Warm-up calls (untimed) build what is built lazily and calibrate how many calls make one
  timed sample (at least ``min_seconds``, so that millisecond candidates are not timer noise).
* Rounds interleave the candidates, ``A, B, C, A, B, C, ...``: a load drift hits every
  candidate alike. ``--rounds`` defaults to at least 7.
* Each candidate gets the median and the inter-quartile range of its time per call; each ratio
  is computed WITHIN each round (``A_r / B_r``) and summarized by the median and IQR of those
  per-round ratios, which cancels the drifts that hit a round as a whole.
* A target is ``met`` when the median per-round ratio is on the right side of its threshold;
  ``iqr_clear`` says whether the whole IQR is (a verdict the noise cannot flip).
* Devices: every script takes ``--device`` (``torchrl_tmpo.experiments.device``; cuda when
  there is one, else cpu) and the report's ``machine`` records it (the CUDA device's name, or
  the CPU's) with the ``--dtype`` of the run (``float32`` for scripts without one). CUDA runs
  asynchronously: :func:`device_clock` synchronizes the device before every clock reading, so
  a timed call includes the kernels it queued. A policy on the device beside simulators that
  stay on the CPU is ``torchrl_tmpo.experiments.device.act_on_device`` (the examples' own).

Not a script: ``from timing import ...`` in the scripts next to it.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial

import torch

MIN_ROUNDS = 7  # fewer rounds give a smoke run, not a verdict

Names = str | Sequence[str]


def add_arguments(parser: argparse.ArgumentParser, *, rounds: int = MIN_ROUNDS) -> None:
    """The options every benchmark script takes: ``--rounds --warmup --threads --out --smoke``."""
    parser.add_argument("--rounds", type=int, default=max(rounds, MIN_ROUNDS),
                        help=f"timed rounds, each running every candidate once in turn (>= {MIN_ROUNDS} for a verdict)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed calls of each candidate before the rounds")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (torch.set_num_threads)")
    parser.add_argument("--out", type=str, default=None, help="also write the JSON report to this file")
    parser.add_argument("--smoke", action="store_true",
                        help="tiny configuration: checks that the script runs (its numbers mean nothing)")


def pin_threads(threads: int) -> int:
    """Sets torch's intra-op threads; returns what torch reports back."""
    if threads < 1:
        raise SystemExit(f"--threads must be >= 1, got {threads}.")
    torch.set_num_threads(threads)
    return torch.get_num_threads()


def machine(args: argparse.Namespace) -> dict:
    """Where and how the numbers were taken (load average: others' work on the machine).

    Reads ``args.device`` and ``args.dtype`` when the script has them (``--device`` /
    ``--dtype`` of ``torchrl_tmpo.experiments.device``); a script without them ran on the CPU
    in float32.
    """
    return {"torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
            "load_average_1_5_15_min_at_start": [round(x, 2) for x in os.getloadavg()],
            "rounds": args.rounds, "warmup": args.warmup, "smoke": args.smoke,
            "verdict": "smoke run: numbers mean nothing" if args.smoke or args.rounds < MIN_ROUNDS else "full",
            **device_info(getattr(args, "device", None), getattr(args, "dtype", None)),
            "torch": torch.__version__, "python": platform.python_version(), "platform": platform.platform()}


def device_info(device: torch.device | str | None, dtype: str | None = None) -> dict:
    """``{"device", "device_name", "dtype", ...}`` of a run: the CUDA device's name, memory and
    capability (and torch's CUDA version), or the CPU's model name.

    Args:
        device: where the networks ran (``None``: the CPU).
        dtype: the ``--dtype`` of the run (``None``: ``"float32"``, no autocast).
    """
    device = torch.device("cpu" if device is None else device)
    info = {"device": str(device), "dtype": dtype or "float32"}
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        properties = torch.cuda.get_device_properties(index)
        info.update({"device_name": torch.cuda.get_device_name(index),
                     "device_memory_gib": round(properties.total_memory / 2**30, 1),
                     "cuda_capability": f"{properties.major}.{properties.minor}", "cuda": torch.version.cuda,
                     "device_count": torch.cuda.device_count()})
    else:
        info["device_name"] = _cpu_name()
    return info


def _cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "cpu"


def synchronize(device: torch.device | str | None) -> None:
    """Waits for the kernels queued on a CUDA device (nothing on the CPU)."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def _synchronized_clock(device: torch.device) -> float:
    torch.cuda.synchronize(device)
    return time.perf_counter()


def device_clock(device: torch.device | str | None) -> Callable[[], float]:
    """The clock to time work on ``device``: ``time.perf_counter``, after a synchronize on CUDA.

    CUDA kernels run asynchronously, so without the synchronize a timed call would measure
    the launches, not the work. Pass it as :func:`measure`'s ``clock``.

    Examples:
        >>> device_clock("cpu") is time.perf_counter
        True
    """
    if device is None or torch.device(device).type != "cuda":
        return time.perf_counter
    return partial(_synchronized_clock, torch.device(device))


def summarize(values: Sequence[float]) -> dict:
    """Median, quartiles (inclusive method) and IQR of a sample, to 4 significant digits."""
    values = list(values)
    if len(values) == 1:
        q1 = median = q3 = values[0]
    else:
        q1, median, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return {"median": _round(median), "q1": _round(q1), "q3": _round(q3), "iqr": _round(q3 - q1)}


def _round(value: float, digits: int = 4) -> float:
    """``value`` to ``digits`` significant digits (the JSON stays readable; timings are noisier than that)."""
    return float(f"{value:.{digits}g}")


def _names(names: Names) -> tuple[str, ...]:
    return (names,) if isinstance(names, str) else tuple(names)


def measure(
    candidates: Mapping[str, Callable[[], object]],
    rounds: int,
    *,
    ratios: Mapping[str, tuple[Names, Names]] | None = None,
    differences: Mapping[str, tuple[str, str]] | None = None,
    setup: Mapping[str, Callable[[], object]] | None = None,
    warmup: int = 1,
    min_seconds: float = 0.05,
    clock: Callable[[], float] = time.perf_counter,
) -> dict:
    """Times interleaved candidates and the per-round ratios between them.

    Args:
        candidates: name -> zero-argument callable (one call = one unit of work).
        rounds: timed rounds; round r runs every candidate in the given order.
        ratios: name -> (numerator, denominator); each side a candidate name or a tuple of names
            whose times add up (e.g. "actor forward+backward + one reference forward").
        setup: name -> untimed callable run before each call of that candidate.
        warmup: untimed calls of each candidate first (>= 1: it also calibrates ``number``).
        min_seconds: a timed sample repeats a candidate ``number`` times, chosen from the last
            warm-up call so that a sample lasts about this long; times are per call.
        clock: the timer (tests pass a fake one).

    Returns:
        ``{"seconds_per_call": {name: summary}, "calls_per_sample": {name: number},
        "ratios": {name: summary of the per-round ratios + "of"}}``, summaries as in
        :func:`summarize` (plus ``"per_round"`` for ratios).
    """
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}.")
    setup = setup or {}
    number = {}
    for name, fn in candidates.items():
        for _ in range(max(warmup, 1)):
            setup.get(name, lambda: None)()
            start = clock()
            fn()
            elapsed = clock() - start
        number[name] = max(1, math.ceil(min_seconds / elapsed)) if elapsed > 0 else 1
    times: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(rounds):
        gc.collect()
        for name, fn in candidates.items():
            total = 0.0
            for _ in range(number[name]):
                setup.get(name, lambda: None)()
                gc.disable()
                try:
                    start = clock()
                    fn()
                    total += clock() - start
                finally:
                    gc.enable()
            times[name].append(total / number[name])
    report = {"seconds_per_call": {name: summarize(values) for name, values in times.items()},
              "calls_per_sample": number, "ratios": {}}
    for ratio, (numerator, denominator) in (ratios or {}).items():
        top, bottom = _names(numerator), _names(denominator)
        per_round = [sum(times[n][r] for n in top) / sum(times[d][r] for d in bottom) for r in range(rounds)]
        report["ratios"][ratio] = {"of": f"({' + '.join(top)}) / ({' + '.join(bottom)})", **summarize(per_round),
                                   "per_round": [_round(value) for value in per_round]}
    if differences:
        report["differences_ms"] = {}
        for difference, (minuend, subtrahend) in differences.items():
            per_round = [1e3 * (times[minuend][r] - times[subtrahend][r]) for r in range(rounds)]
            report["differences_ms"][difference] = {"of": f"{minuend} - {subtrahend}", **summarize(per_round),
                                                    "per_round": [_round(value) for value in per_round]}
    return report


def target(ratio: dict, op: str, threshold: float) -> dict:
    """A target on a per-round ratio summary: met on its median; ``iqr_clear`` if the whole IQR is."""
    if op == "<=":
        met, clear = ratio["median"] <= threshold, ratio["q3"] <= threshold
    elif op == ">=":
        met, clear = ratio["median"] >= threshold, ratio["q1"] >= threshold
    else:
        raise ValueError(f"op must be '<=' or '>=', got {op!r}.")
    return {"target": f"{op} {threshold}", "measured_median": ratio["median"], "measured_iqr": [ratio["q1"], ratio["q3"]],
            "met": bool(met), "iqr_clear": bool(clear)}


def emit(report: dict, out: str | None) -> None:
    """Prints the report as one JSON document on stdout, and writes it to ``out`` if given."""
    report.setdefault("machine", {})["load_average_1_5_15_min_at_end"] = [round(x, 2) for x in os.getloadavg()]
    text = json.dumps(report, indent=2)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
    if out:
        with open(out, "w") as handle:
            handle.write(text + "\n")
