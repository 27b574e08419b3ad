"""How long `fetalfarm.simulate()` takes from Python, beside the same run timed inside Rust
(`fetalfarm bench --json`'s `latency_ms`, one lone run), measured alternately in one process
run so that both see the same machine load.

    python python/benchmarks/bench_simulate.py [--rounds 5] [--calls 300] [--fetalfarm PATH]

Prints one JSON object: per round, the median and minimum of `simulate()` from Python (ms)
and Rust's lone-run latency; then `simulate_batch` throughput (ms per run, all threads).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import time

import fetalfarm as ff

REPO = pathlib.Path(__file__).resolve().parents[2]


def python_round(calls: int) -> dict:
    ff.simulate()  # warm up
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        ff.simulate()
        times.append((time.perf_counter() - t0) * 1e3)
    return {
        "mean_ms": statistics.fmean(times),
        "median_ms": statistics.median(times),
        "min_ms": min(times),
    }


def rust_round(binary: str) -> float:
    out = subprocess.run(
        [binary, "bench", "--json", "--runs", "400", "--threads", "1"],
        check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(out)["latency_ms"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--fetalfarm", default=str(REPO / "target" / "release" / "fetalfarm"))
    a = ap.parse_args()
    rounds = []
    for _ in range(a.rounds):
        py = python_round(a.calls)
        rounds.append({"python": py, "rust_latency_ms": rust_round(a.fetalfarm)})
    sets = [None] * 64
    ff.simulate_batch(sets)
    t0 = time.perf_counter()
    ff.simulate_batch(sets)
    batch_ms = (time.perf_counter() - t0) * 1e3 / len(sets)
    print(json.dumps({
        "rounds": rounds,
        "python_median_ms": statistics.median(r["python"]["median_ms"] for r in rounds),
        "python_mean_ms": statistics.median(r["python"]["mean_ms"] for r in rounds),
        "rust_latency_median_ms": statistics.median(r["rust_latency_ms"] for r in rounds),
        "simulate_batch_ms_per_run": batch_ms,
    }, indent=1))


if __name__ == "__main__":
    main()
