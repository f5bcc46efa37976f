"""CMA-ES through the evohil server against bare pycma, on the function-nd kind.

For each problem and seed, evaluations until the best real fitness reaches the
target, three ways:

* ``server``  — a CMA-ES run through the run service and trial queue on a
  SQLite file, one simulated robot taking trials in queue order (no HTTP:
  this counts evaluations, it does not time them);
* ``pycma``   — pycma's own ask/tell loop with the same options, x0 and
  source of normal deviates (the ``randn`` option our wrapper sets): what
  the server must match exactly if it never costs the optimizer an evaluation;
* ``fmin2``   — ``cma.fmin2`` with pycma's own seeding, for a statistical
  comparison with an independent random stream.

Then the server's overhead: a real ``evohil server`` process with 8 robots on
loopback (HTTP lease + result, trials answered at once), wall time per
evaluation, against the same search done in-process by bare pycma.  The
evaluation counts over HTTP must equal the in-process server's (the search
does not depend on which robot measured what).

    python bench/cmaes_server.py --json out/cmaes_server.json [--seeds 10] [--robots 8]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import statistics
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OPERATOR_TOKEN, machine, server_process, write_json  # noqa: E402

from evohil.operator_client import OperatorClient  # noqa: E402
from robot_kinds.function_nd import to_point  # noqa: E402
from evolution.cmaes import CMAES, CMAESConfig  # noqa: E402
from evolution.direction import Direction  # noqa: E402
from evolution.genomes import RealVectors  # noqa: E402
from server.schemas import parse_run_config  # noqa: E402
from server.service import run_rows, runs, views  # noqa: E402
from server.service.local_robot import measure_queued_trials  # noqa: E402
from server.service.robots import register_robot  # noqa: E402
from server.store.db import Database  # noqa: E402
from server.store.migrate import upgrade  # noqa: E402
from sim_fallback.functions import evaluate  # noqa: E402

PROBLEMS = {
    "sphere-10d": {"function": "sphere", "dimension": 10, "target": 1e-8},
    "rosenbrock-10d": {"function": "rosenbrock", "dimension": 10, "target": 1e-6},
}
# The seed's tolerances (5e-3) stop long before 1e-8; here only the target and the generation cap end a run.
CMAES_SETTINGS = {"sigma0": 0.5, "tolfun": 1e-13, "tolx": 1e-13, "max_generations": 5000}
FAST_TMP = "/dev/shm" if os.path.isdir("/dev/shm") else None  # fsync on tmpfs: counts evaluations faster


def fitness(problem: dict, genome) -> float:
    return evaluate(problem["function"], to_point(genome, problem["function"]))


def run_config(problem: dict, seed: int) -> dict:
    return {
        "name": f"bench {problem['function']}-{problem['dimension']}d seed {seed}",
        "optimizer": "cmaes",
        "robot_kind": "function-nd",
        "kind_options": {"function": problem["function"], "dimension": problem["dimension"]},
        "cmaes": CMAES_SETTINGS,
        "target_fitness": problem["target"],
        "seed": seed,
    }


def server_evaluations(job: tuple[str, int]) -> dict:
    """One run through the run service and queue, in-process; evaluations until the target."""
    name, seed = job
    problem = PROBLEMS[name]
    with tempfile.TemporaryDirectory(dir=FAST_TMP) as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        db = Database(url)
        with db.write() as s:
            run_id = runs.create_run(s, parse_run_config(run_config(problem, seed)), default_max_attempts=3).id
            robot_id = register_robot(s, "bench-f", "function-nd")[0].id
        measure_queued_trials(db, robot_id, lambda genome, _seed, _seconds: fitness(problem, genome))
        with db.read() as s:
            shown = views.run_view(s, run_rows.get_run(s, run_id))
        db.dispose()
    reached = shown.end_reason.startswith("target fitness")
    return {"problem": name, "seed": seed, "evaluations": shown.real_trials if reached else math.inf, "end_reason": shown.end_reason}


def x0_for(problem: dict, seed: int) -> list[float]:
    return CMAES(CMAESConfig(**CMAES_SETTINGS), RealVectors(problem["dimension"]), Direction.MINIMIZE, seed).x0


def _options(problem: dict, extra: dict) -> dict:
    n = problem["dimension"]
    return {"bounds": [[0.0] * n, [1.0] * n], "tolfun": CMAES_SETTINGS["tolfun"], "tolx": CMAES_SETTINGS["tolx"],
            "maxiter": CMAES_SETTINGS["max_generations"], "verbose": -9, **extra}


def pycma_evaluations(name: str, seed: int) -> tuple[float, float]:
    """Bare ask/tell with our randn; returns (evaluations to target, seconds per evaluation of pycma itself)."""
    import cma

    problem = PROBLEMS[name]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC3A, 1]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        es = cma.CMAEvolutionStrategy(x0_for(problem, seed), CMAES_SETTINGS["sigma0"], _options(problem, {"randn": lambda *shape: rng.standard_normal(shape)}))
    started, spent_in_f = time.perf_counter(), 0.0
    while not es.stop():
        batch = [np.clip(x, 0.0, 1.0) for x in es.ask()]
        t0 = time.perf_counter()
        values = [fitness(problem, list(x)) for x in batch]
        spent_in_f += time.perf_counter() - t0
        es.tell(batch, values)
        if min(values) <= problem["target"]:
            return es.countevals, (time.perf_counter() - started - spent_in_f) / es.countevals
    return math.inf, math.nan


def fmin2_evaluations(name: str, seed: int) -> float:
    import cma

    problem = PROBLEMS[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, es = cma.fmin2(lambda x: fitness(problem, list(x)), x0_for(problem, seed), CMAES_SETTINGS["sigma0"],
                          _options(problem, {"ftarget": problem["target"], "seed": seed + 1}))
    return es.countevals if es.result.fbest <= problem["target"] else math.inf


# ---- overhead over HTTP with several robots -----------------------------------------------


def robot_loop(url: str, token: str, problem: dict, stop: threading.Event, counts: list[int]) -> None:
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as http:
        while not stop.is_set():
            lease = http.post("/api/v1/leases")
            if lease.status_code == 204:
                stop.wait(0.005)  # the batch barrier: others are measuring the batch's last candidates
                continue
            lease.raise_for_status()
            body = lease.json()
            http.post(f"/api/v1/leases/{body['lease_id']}/result", json={"fitness": fitness(problem, body["genome"]), "raw": {}}).raise_for_status()
            counts.append(1)


def http_run(name: str, seed: int, robots: int) -> dict:
    problem = PROBLEMS[name]
    with server_process() as url:
        client = OperatorClient(url, OPERATOR_TOKEN)
        tokens = [client.register_robot(f"bench-f-{i}", "function-nd")["token"] for i in range(robots)]
        stop, counts = threading.Event(), []
        t0 = time.perf_counter()
        run = client.create_run(run_config(problem, seed))
        threads = [threading.Thread(target=robot_loop, args=(url, t, problem, stop, counts)) for t in tokens]
        for t in threads:
            t.start()
        while (shown := client.run(run["id"]))["state"] == "running":
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        stop.set()
        for t in threads:
            t.join()
        client.close()
    return {"problem": name, "seed": seed, "robots": robots, "evaluations": shown["real_trials"], "wall_s": round(wall, 2),
            "wall_ms_per_evaluation": round(1000 * wall / shown["real_trials"], 3), "end_reason": shown["end_reason"]}


def median(values: list[float]) -> float | None:
    m = statistics.median(values)
    return None if math.isinf(m) else m


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--overhead-seeds", type=int, default=2, help="seeds of sphere-10d timed over HTTP")
    args = parser.parse_args()

    jobs = [(name, seed) for name in PROBLEMS for seed in range(1, args.seeds + 1)]
    t0 = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
        through_server = pool.map(server_evaluations, jobs)
    server_seconds = time.perf_counter() - t0
    by_job = {(r["problem"], r["seed"]): r for r in through_server}

    problems, per_seed = {}, []
    pycma_ms = []
    for name in PROBLEMS:
        rows = []
        for seed in range(1, args.seeds + 1):
            bare, per_eval = pycma_evaluations(name, seed)
            pycma_ms.append(per_eval * 1000)
            row = {"problem": name, "seed": seed, "server": by_job[(name, seed)]["evaluations"], "pycma": bare, "fmin2": fmin2_evaluations(name, seed)}
            rows.append(row)
            per_seed.append(row)
        server_median, pycma_median, fmin2_median = (median([r[k] for r in rows]) for k in ("server", "pycma", "fmin2"))
        problems[name] = {
            "target": PROBLEMS[name]["target"],
            "server_evaluations": server_median,
            "pycma_evaluations": pycma_median,
            "fmin2_evaluations": fmin2_median,
            "ratio": round(server_median / pycma_median, 4) if server_median and pycma_median else None,
            "ratio_to_fmin2": round(server_median / fmin2_median, 4) if server_median and fmin2_median else None,
            "identical_to_pycma_seeds": sum(1 for r in rows if r["server"] == r["pycma"]),
            "seeds": args.seeds,
            "reached_target_seeds": sum(1 for r in rows if not math.isinf(r["server"])),
        }

    http_runs = [http_run("sphere-10d", seed, args.robots) for seed in range(1, args.overhead_seeds + 1)]
    pycma_ms_median = statistics.median(pycma_ms)
    wall_ms = statistics.median(r["wall_ms_per_evaluation"] for r in http_runs)
    figures = {
        "benchmark": "cmaes_server",
        "command": " ".join(["python", "bench/cmaes_server.py", *sys.argv[1:]]),
        "machine": machine(),
        "settings": CMAES_SETTINGS,
        "problems": problems,
        "per_seed": [{k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in r.items()} for r in per_seed],
        "overhead": {
            "robots": args.robots,
            "runs": http_runs,
            "same_evaluations_as_in_process": all(r["evaluations"] == by_job[("sphere-10d", r["seed"])]["evaluations"] for r in http_runs),
            "wall_ms_per_evaluation_median": wall_ms,
            "pycma_ms_per_evaluation_median": round(pycma_ms_median, 4),
            "server_overhead_ms_per_evaluation": round(wall_ms - pycma_ms_median, 3),
        },
        "in_process_seconds": round(server_seconds, 1),
    }
    write_json(args.json, figures)


if __name__ == "__main__":
    main()
