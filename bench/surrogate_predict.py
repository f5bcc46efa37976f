"""Speed of the LWR surrogate on the RCX genome: 1,000 queries against 10,000 real samples.

Times predict() (f^ and e for every query, including encoding the query
strings), building the model from 10,000 samples (the restart path), and
adding one generation's 10 samples to 10,000 (the incremental path).

    python bench/surrogate_predict.py --json out/surrogate_predict.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, summary_ms, write_json  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from evolution.surrogate import HammingDistance, LWRSurrogate  # noqa: E402

GENOME_BITS = 64
SAMPLES = 10_000
QUERIES = 1_000
GOAL_MS = 20


def random_genomes(rng: np.random.Generator, count: int) -> list[str]:
    return ["".join(row) for row in rng.choice(["0", "1"], size=(count, GENOME_BITS))]


def timed(action, repeats: int) -> list[float]:
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        action()
        seconds.append(time.perf_counter() - start)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this file as well as stdout")
    parser.add_argument("--repeats", type=int, default=21)
    args = parser.parse_args()

    rng = np.random.default_rng(20260101)
    genomes, fitness = random_genomes(rng, SAMPLES), rng.normal(250.0, 30.0, SAMPLES)
    queries = random_genomes(rng, QUERIES)
    extra_genomes, extra_fitness = random_genomes(rng, 10), rng.normal(250.0, 30.0, 10)
    distance = HammingDistance(GENOME_BITS)

    fit_seconds = timed(lambda: LWRSurrogate.from_samples(distance, genomes, fitness), 3)
    model = LWRSurrogate.from_samples(distance, genomes, fitness)

    def add_ten() -> None:
        fresh = LWRSurrogate.from_samples(distance, genomes, fitness)
        start = time.perf_counter()
        fresh.add_real_samples(extra_genomes, extra_fitness)
        add_seconds.append(time.perf_counter() - start)

    add_seconds: list[float] = []
    for _ in range(3):
        add_ten()

    model.predict(queries)  # warm-up: caches the prediction columns, faults in buffers
    predict_seconds = timed(lambda: model.predict(queries), args.repeats)
    predict_ms = [s * 1000 for s in predict_seconds]

    write_json(
        args.json,
        {
            "benchmark": "surrogate_predict",
            "genome_bits": GENOME_BITS,
            "queries": QUERIES,
            "samples": SAMPLES,
            "repeats": args.repeats,
            "predict_ms_median": round(statistics.median(predict_ms), 3),
            "predict_ms_min": round(min(predict_ms), 3),
            "predict": summary_ms(predict_seconds),
            "goal_ms": GOAL_MS,
            "meets_goal": statistics.median(predict_ms) <= GOAL_MS,
            "fit_10000_ms": round(statistics.median(fit_seconds) * 1000, 1),
            "add_10_ms": round(statistics.median(add_seconds) * 1000, 3),
            "machine": machine(),
        },
    )


if __name__ == "__main__":
    main()
