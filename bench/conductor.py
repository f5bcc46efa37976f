"""Robots' requests against the optimizer's work (issue 25: the conductor), before and after, in one run.

Robots (threads of this process) lease and post a result back to back, with
no trial work between, against a real `evohil server` process, for:

* a steady-state ``biped-walk`` run at population 40 and 400 (the seed's),
  measured once breeding runs (its first population is queued at creation);
* a bit-string GA ``rcx-wallfollower`` run at population 10 and 1,000, over
  whole generations;

on a fresh SQLite file and on a fresh PostgreSQL database.  Reported per
level: results per second (results landed over the wall time, so a robot's
wait for the next candidate counts), a result request's p50 and p99, and the
conductor's time per advance (the median of the server's
``evohil_conducting_seconds`` histogram over the level, interpolated within
its bucket as Prometheus's ``histogram_quantile`` does).  With ``--before
REV`` each level also runs on that revision's server (``git archive``), where
the result request itself breeds and no conductor exists.

Then a deliberately slow optimizer: ``bench/_slow_tell_server.py`` starts a
server with a test-only GA whose ``tell`` sleeps 2 s; 4 robots work on a run
of it and 4 on an ordinary GA run with trials queued for the whole
measurement.  Reported: the ordinary run's robots' lease p99 while the slow
run is told again and again.

    python bench/conductor.py --json out/conductor.json [--before df5ea26] [--robots 8] [--no-postgres]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OPERATOR_TOKEN, machine, percentile, summary_ms, write_json  # noqa: E402
from api_roundtrip import fresh_postgres  # noqa: E402
from robot_path_before_after import REPOSITORY, checkout  # noqa: E402

from evohil.demo import free_port, wait_until_healthy  # noqa: E402
from evohil.operator_client import OperatorClient  # noqa: E402

SLOW_TELL_SECONDS = 2.0
CONDUCTING_METRIC = "evohil_conducting_seconds"


@dataclass(frozen=True)
class Level:
    optimizer: str
    population: int

    @property
    def kind(self) -> str:
        return {"steady-state": "biped-walk", "gp-bo": "function-nd"}.get(self.optimizer, "rcx-wallfollower")

    def run_config(self, name: str, offspring: int, generations: int) -> dict:
        if self.optimizer == "steady-state":
            return {"name": name, "optimizer": "steady-state", "robot_kind": self.kind,
                    "steady_state": {"population_size": self.population, "max_evaluations": self.population + offspring}}
        if self.optimizer == "gp-bo":  # population: the evaluations; a GP's fit grows as their cube
            return {"name": name, "optimizer": "gp-bo", "robot_kind": self.kind, "kind_options": {"function": "sphere", "dimension": 7},
                    "gp_bo": {"max_evaluations": self.population}}
        return {"name": name, "robot_kind": self.kind, "ga": {"population_size": self.population, "generations": generations}, "noise": "off"}

    def fitness(self, genome) -> float:
        if self.optimizer == "steady-state":  # inside biped-walk's range, and depending on the genome so that selection has work
            return float(len(genome["states"])) + genome["states"][0]["variables"][17]
        return float(sum(genome)) if isinstance(genome, list) else 1.0


@contextlib.contextmanager
def served(tree: Path, database_url: str, launcher: list[str] | None = None) -> Iterator[str]:
    """A server process from ``tree`` (this repository or an earlier revision's archive) on ``database_url``."""
    port = free_port()
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN, "EVOHIL_DATABASE_URL": database_url, "EVOHIL_LEASE_SECONDS": "120",
           "PYTHONPATH": str(tree)}
    command = launcher or [sys.executable, "-m", "evohil", "server"]
    process = subprocess.Popen([*command, "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                               cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until_healthy(url, process)
        yield url
    finally:
        process.terminate()
        process.wait(timeout=30)


def conducting_histogram(url: str) -> dict[float, float]:
    """The server's conducting histogram as {bucket upper bound: cumulative count}; empty on a server without a conductor."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    buckets = {}
    for match in re.finditer(rf'^{CONDUCTING_METRIC}_bucket{{le="([^"]+)"}} ([0-9.e+]+)$', text, re.MULTILINE):
        buckets[float(match.group(1))] = float(match.group(2))
    return buckets


def histogram_median_ms(before: dict[float, float], after: dict[float, float]) -> tuple[float | None, int]:
    """The median of the observations between two scrapes, interpolated within its bucket; and their count."""
    counts = sorted((bound, after[bound] - before.get(bound, 0.0)) for bound in after)
    total = counts[-1][1] if counts else 0
    if total <= 0:
        return None, 0
    lower, below = 0.0, 0.0
    for bound, cumulative in counts:
        if cumulative >= total / 2:
            if bound == float("inf"):
                return round(lower * 1000, 2), int(total)
            share = (total / 2 - below) / max(cumulative - below, 1e-12)
            return round((lower + (bound - lower) * share) * 1000, 2), int(total)
        lower, below = bound, cumulative
    return None, int(total)


@dataclass
class Tally:
    lock: threading.Lock = field(default_factory=threading.Lock)
    results: list[tuple[float, float]] = field(default_factory=list)  # (end, seconds) of each result request
    leases: list[tuple[float, float]] = field(default_factory=list)  # (start, seconds) of each lease that got a trial
    empty_leases: int = 0


def robot(url: str, token: str, level: Level, stop: threading.Event, tally: Tally) -> None:
    """Lease, then post the result at once, until told to stop or the run has no more work."""
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=120) as http:
        idle_since = None
        while not stop.is_set():
            started = time.perf_counter()
            lease = http.post("/api/v1/leases")
            took = time.perf_counter() - started
            if lease.status_code == 204:
                with tally.lock:
                    tally.empty_leases += 1
                # No Retry-After: nothing is being bred for this robot; after a while the run is over.
                if "retry-after" not in lease.headers:
                    idle_since = idle_since or time.perf_counter()
                    if time.perf_counter() - idle_since > 3.0:
                        return
                time.sleep(0.02)
                continue
            idle_since = None
            lease.raise_for_status()
            body = lease.json()
            sent = time.perf_counter()
            answer = http.post(f"/api/v1/leases/{body['lease_id']}/result", json={"fitness": level.fitness(body["genome"]), "raw": {}})
            ended = time.perf_counter()
            if answer.status_code == 409:  # the run ended meanwhile (its budget): not a result
                continue
            answer.raise_for_status()
            with tally.lock:
                tally.leases.append((started, took))
                tally.results.append((ended, ended - sent))


def measure_level(url: str, level: Level, robots: int, offspring: int, generations: int, label: str) -> dict:
    client = OperatorClient(url, OPERATOR_TOKEN)
    tokens = [client.register_robot(f"{label}-{i}", level.kind)["token"] for i in range(robots)]
    run = client.create_run(level.run_config(label, offspring, generations))
    tally, stop = Tally(), threading.Event()
    histogram_before = conducting_histogram(url)
    threads = [threading.Thread(target=robot, args=(url, token, level, stop, tally)) for token in tokens]
    started = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    histogram_after = conducting_histogram(url)
    state = client.run(run["id"])["state"]
    client.close()
    results = sorted(tally.results)
    if level.optimizer == "steady-state":  # the bred phase: the first population was queued at creation
        counted = results[level.population:]
        window_start = results[level.population - 1][0]
    else:
        counted, window_start = results, started
    window = counted[-1][0] - window_start
    advance_median_ms, advances = histogram_median_ms(histogram_before, histogram_after)
    seconds = [took for _, took in counted]
    return {
        "optimizer": level.optimizer,
        "kind": level.kind,
        "population": level.population,
        "robots": robots,
        "run_state": state,
        "results_counted": len(counted),
        "results_per_s": round(len(counted) / window, 1),
        "result_p50_ms": round(percentile(seconds, 0.5) * 1000, 2),
        "result_p99_ms": round(percentile(seconds, 0.99) * 1000, 2),
        "result": summary_ms(seconds),
        "lease": summary_ms([took for _, took in tally.leases]),
        "empty_leases": tally.empty_leases,
        "advances": advances,
        "advance_ms_median": advance_median_ms,
    }


def slow_optimizer(tree: Path, database_url: str, robots_per_run: int) -> dict:
    """The ordinary run's lease latencies while the other run's optimizer takes SLOW_TELL_SECONDS a tell."""
    launcher = [sys.executable, str(REPOSITORY / "bench" / "_slow_tell_server.py"), str(SLOW_TELL_SECONDS)]
    with served(tree, database_url, launcher) as url:
        client = OperatorClient(url, OPERATOR_TOKEN)
        slow_tokens = [client.register_robot(f"slow-{i}", "rcx-wallfollower")["token"] for i in range(robots_per_run)]
        other_tokens = [client.register_robot(f"other-{i}", "rcx-wallfollower")["token"] for i in range(robots_per_run)]
        slow_run = client.create_run({"name": "slow tell", "optimizer": "slow-tell-ga", "ga": {"population_size": 4, "generations": 50}, "noise": "off",
                                      "robots": {"names": [f"slow-{i}" for i in range(robots_per_run)]}})
        # Trials queued for the whole measurement: its robots wait for nothing but the server.
        client.create_run({"name": "ordinary", "ga": {"population_size": 5000, "generations": 1}, "noise": "off",
                           "robots": {"names": [f"other-{i}" for i in range(robots_per_run)]}})
        level = Level("bitstring-ga", 4)
        stop, slow_tally, other_tally = threading.Event(), Tally(), Tally()
        threads = [threading.Thread(target=robot, args=(url, t, level, stop, slow_tally)) for t in slow_tokens]
        threads += [threading.Thread(target=robot, args=(url, t, level, stop, other_tally)) for t in other_tokens]
        for thread in threads:
            thread.start()
        time.sleep(4 * SLOW_TELL_SECONDS + 1)  # four slow tells at least
        stop.set()
        for thread in threads:
            thread.join()
        generation = client.run(slow_run["id"])["generation"]
        client.close()
    leases = [took for _, took in other_tally.leases]
    return {
        "tell_seconds": SLOW_TELL_SECONDS,
        "robots_per_run": robots_per_run,
        "slow_run_generations_bred": generation,
        "slow_run_results": len(slow_tally.results),
        "other_run_leases": len(leases),
        "other_run_lease_p99_ms": round(percentile(leases, 0.99) * 1000, 2),
        "other_run_lease": summary_ms(leases),
        "other_run_result": summary_ms([took for _, took in other_tally.results]),
    }


def gp_bo_beside(tree: Path, database_url: str, robots_per_run: int, evaluations: int) -> dict:
    """The ordinary run's lease latencies while a gp-bo run (issue 27) fits its GP after every result, robots on both."""
    with served(tree, database_url) as url:
        client = OperatorClient(url, OPERATOR_TOKEN)
        gp = Level("gp-bo", evaluations)
        gp_tokens = [client.register_robot(f"gp-{i}", gp.kind)["token"] for i in range(robots_per_run)]
        other_tokens = [client.register_robot(f"other-{i}", "rcx-wallfollower")["token"] for i in range(robots_per_run)]
        gp_run = client.create_run({**gp.run_config("gp-bo", 0, 0), "robots": {"names": [f"gp-{i}" for i in range(robots_per_run)]}})
        client.create_run({"name": "ordinary", "ga": {"population_size": 5000, "generations": 1}, "noise": "off",
                           "robots": {"names": [f"other-{i}" for i in range(robots_per_run)]}})
        stop, gp_tally, other_tally = threading.Event(), Tally(), Tally()
        threads = [threading.Thread(target=robot, args=(url, t, gp, stop, gp_tally)) for t in gp_tokens]
        others = [threading.Thread(target=robot, args=(url, t, Level("bitstring-ga", 4), stop, other_tally)) for t in other_tokens]
        started = time.perf_counter()
        for thread in threads + others:
            thread.start()
        for thread in threads:  # the gp-bo robots stop by themselves once its run is over
            thread.join(timeout=600)
        took = time.perf_counter() - started
        stop.set()
        for thread in others:
            thread.join()
        shown = client.run(gp_run["id"])
        client.close()
    leases = [seconds for _, seconds in other_tally.leases]
    return {
        "gp_bo_evaluations": evaluations,
        "robots_per_run": robots_per_run,
        "gp_bo_state": shown["state"],
        "gp_bo_real_trials": shown["real_trials"],
        "gp_bo_seconds_per_result": round(took / max(len(gp_tally.results), 1), 3),
        "other_run_leases": len(leases),
        "other_run_lease_p99_ms": round(percentile(leases, 0.99) * 1000, 2),
        "other_run_lease": summary_ms(leases),
        "gp_bo_run_lease": summary_ms([seconds for _, seconds in gp_tally.leases]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--before", help="also measure this earlier revision's server (any git revision)")
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--offspring", type=int, default=400, help="steady-state results measured after the first population")
    parser.add_argument("--generations", type=int, default=3, help="GA generations")
    parser.add_argument("--no-postgres", action="store_true")
    parser.add_argument("--levels", default="steady-state:40,steady-state:400,bitstring-ga:10,bitstring-ga:1000", help="OPTIMIZER:POPULATION,... ('' for none)")
    parser.add_argument("--no-slow-optimizer", action="store_true")
    parser.add_argument("--gp-bo-evaluations", type=int, default=200, help="the gp-bo run beside an ordinary one (0: leave it out)")
    args = parser.parse_args()
    levels = [Level(name, int(population)) for name, population in (level.split(":") for level in args.levels.split(",") if level)]
    stores = ["sqlite"] + ([] if args.no_postgres else ["postgresql"])
    figures, slow = [], None
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"after": REPOSITORY}
        if args.before:
            trees["before"] = checkout(args.before, Path(tmp) / "before")
        for store in stores:
            for level in levels:
                for name, tree in trees.items():
                    with contextlib.ExitStack() as stack:
                        if store == "sqlite":
                            database_url = f"sqlite:///{tmp}/{name}-{level.optimizer}-{level.population}.db"
                        else:
                            database_url = stack.enter_context(fresh_postgres())
                        url = stack.enter_context(served(tree, database_url))
                        measured = measure_level(url, level, args.robots, args.offspring, args.generations, f"{level.optimizer}-{level.population}")
                    figure = {"store": store, "server": name, **measured}
                    figures.append(figure)
                    print(f"{store:10} {name:6} {level.optimizer:12} {level.population:>5}: {figure['results_per_s']:>7} results/s, "
                          f"result p50 {figure['result_p50_ms']} p99 {figure['result_p99_ms']} ms, advance {figure['advance_ms_median']} ms",
                          file=sys.stderr)
        if not args.no_slow_optimizer:
            slow = slow_optimizer(REPOSITORY, f"sqlite:///{tmp}/slow.db", 4)
            print(f"slow optimizer: the other run's lease p99 {slow['other_run_lease_p99_ms']} ms", file=sys.stderr)
        gp_bo = None
        if args.gp_bo_evaluations:
            gp_bo = gp_bo_beside(REPOSITORY, f"sqlite:///{tmp}/gp.db", 4, args.gp_bo_evaluations)
            print(f"gp-bo beside: the other run's lease p99 {gp_bo['other_run_lease_p99_ms']} ms, "
                  f"{gp_bo['gp_bo_seconds_per_result']} s a gp-bo result", file=sys.stderr)
    after = [f for f in figures if f["server"] == "after"]
    comparisons = []
    for f in after:
        before = next((b for b in figures if b["server"] == "before" and (b["store"], b["optimizer"], b["population"]) == (f["store"], f["optimizer"], f["population"])), None)
        if before:
            comparisons.append({"store": f["store"], "optimizer": f["optimizer"], "population": f["population"],
                                "results_per_s_after_over_before": round(f["results_per_s"] / before["results_per_s"], 2),
                                "result_p99_before_over_after": round(before["result_p99_ms"] / f["result_p99_ms"], 1)})
    write_json(args.json, {
        "benchmark": "conductor",
        "command": " ".join(["python", "bench/conductor.py", *sys.argv[1:]]),
        "revision": subprocess.run(["git", "-C", str(REPOSITORY), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "before": args.before,
        "goals": {"results_per_s_at_400_sqlite": ">= 100", "result_p99_ms": "< 20 at every population", "slow_optimizer_other_run_lease_p99_ms": "< 100",
                  "gp_bo_other_run_lease_p99_ms": "< 100 (issue 27)"},
        "levels": after,
        "levels_before": [f for f in figures if f["server"] == "before"],
        "after_against_before": comparisons,
        "slow_optimizer": slow,
        "gp_bo_beside": gp_bo,
        "machine": machine(),
    })


if __name__ == "__main__":
    main()
