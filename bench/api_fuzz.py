"""Schema fuzzing of the real server with schemathesis (issue 12: no 500 on any input, an OpenAPI that tells the truth).

A real ``evohil server`` on a fresh SQLite file (or PostgreSQL with
``--database-url``) holds one run of each optimizer, with queued trials, one
trial leased and one measured, so that the ids schemathesis is given lead
into the code behind them.  schemathesis (``st run``) then generates requests
from the server's own OpenAPI document with a fixed seed, once with the
operator's token and once with a robot's, each in two passes:

* every phase (examples, coverage, fuzzing, stateful), valid and invalid
  data, with ids as the schema allows (most are 404s);
* fuzzing and stateful, valid data only, with the seeded run, individual and
  lease ids, so that the requests reach the code behind them.  (schemathesis
  puts a fixed id over a generated invalid one after generating it, so a
  negative case would pass a valid id and be reported as accepted.)

Every check runs but one: ``positive_data_acceptance`` expects every
schema-valid request to succeed, and a genome's validity depends on the run's
robot kind and its options, which JSON Schema cannot relate to the field (a
bit string for the RCX, seven numbers for a gait).  Those are refused with a
422 that names the field; the check is left out, not counted as passed.

Reported: the cases generated, the requests the server answered by status
class (its own /metrics), and the failures by schemathesis code, of which
``server_errors`` (ST101) and ``schema_violations`` (ST108) are the figures of
issue 12.  The test ``tests/test_api_fuzz.py`` runs this and requires no
failure at all.

    python bench/api_fuzz.py --json out/api_fuzz.json [--max-examples 30] [--seed 1]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OPERATOR_TOKEN, machine, server_processes, write_json  # noqa: E402

# Why each check that is not run is left out.
EXCLUDED_CHECKS = {
    "positive_data_acceptance": "a genome's validity depends on the run's robot kind and options, which the schema cannot relate to the field",
}
FAILURE = re.compile(r"^\s*❌ (ST\d{3}) ([^:]+): (\d+)$", re.M)  # the summary: "❌ ST108 Response violates schema: 3"
ERROR = re.compile(r"^\s*🚫 ([^:]+): (\d+)$", re.M)  # what could not be tested: "🚫 Network Error: 1"
CASES = re.compile(r"^\s*(\d+) generated", re.M)
LINKS = re.compile(r"API Links:\s+(\d+) covered / (\d+) selected")


def seed_the_server(url: str) -> dict[str, str]:
    """Runs of every optimizer, a robot per kind, one trial leased and one measured; the values schemathesis is given."""
    operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
    with httpx.Client(base_url=url, headers=operator, timeout=60) as http:
        runs = [
            {"name": "ga", "ga": {"population_size": 6, "generations": 3}},
            {"name": "cmaes", "optimizer": "cmaes", "robot_kind": "function-nd", "kind_options": {"dimension": 3}},
            {"name": "fsm", "optimizer": "steady-state", "robot_kind": "biped-balance", "steady_state": {"population_size": 6, "max_evaluations": 12}},
        ]
        run_ids = [http.post("/api/v1/runs", json=run).raise_for_status().json()["id"] for run in runs]
        robot = http.post("/api/v1/robots", json={"name": "fuzz-rcx", "kind": "rcx-wallfollower"}).raise_for_status().json()
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {robot['token']}"}, timeout=60) as http:
        measured = http.post("/api/v1/leases").raise_for_status().json()
        http.post(f"/api/v1/leases/{measured['lease_id']}/result", json={"fitness": 100.0, "raw": {}}).raise_for_status()
        held = http.post("/api/v1/leases").raise_for_status().json()  # stays leased: heartbeats and results reach a live lease
    individual = httpx.get(f"{url}/api/v1/runs/{run_ids[0]}/generations/0/individuals", headers=operator).raise_for_status().json()[0]
    return {
        "robot_token": robot["token"],
        "run_id": str(run_ids[0]),
        "individual_id": str(individual["id"]),
        "lease_id": str(held["lease_id"]),
    }


def requests_by_status(url: str) -> dict[str, int]:
    """The server's own count of the requests it answered, by status class (evohil_request_duration_seconds_count)."""
    counts: dict[str, int] = {}
    for line in httpx.get(f"{url}/metrics", timeout=30).text.splitlines():
        match = re.match(r'evohil_request_duration_seconds_count\{.*status="(\dxx)".*\} (\S+)', line)
        if match:
            counts[match[1]] = counts.get(match[1], 0) + int(float(match[2]))
    return counts


def fuzz(url: str, token: str, ids: dict[str, str] | None, seed: int, max_examples: int, workdir: Path) -> dict:
    """One ``st run`` with this token; its cases, failures by code and how long it took.

    With ``ids``: the path parameters that name a stored thing are fixed to
    them (random ones are almost all 404s), and only valid data is sent.
    """
    config = workdir / "schemathesis.toml"
    # The stateful phase follows the document's own links, not links it guesses:
    # a guessed POST /runs -> /runs/{id}/replay expects a replay no new run has.
    text = "[phases.stateful.inference]\nalgorithms = []\n"
    if ids is not None:
        text += "[parameters]\n" + "".join(f'"path.{name}" = {ids[name]}\n' for name in ("run_id", "individual_id", "lease_id"))
    config.write_text(text)
    command = [
        str(Path(sys.executable).with_name("st")), "--config-file", str(config), "--no-color", "run", f"{url}/openapi.json",
        "--checks", "all", "--exclude-checks", ",".join(EXCLUDED_CHECKS),
        "--seed", str(seed), "--max-examples", str(max_examples), "--request-timeout", "30",
        "-H", f"Authorization: Bearer {token}",
        *([] if ids is None else ["--mode", "positive", "--phases", "fuzzing,stateful"]),
    ]
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=workdir)
    seconds = time.perf_counter() - started
    cases = CASES.search(done.stdout)
    if cases is None:
        raise RuntimeError(f"schemathesis printed no case count (exit {done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    # Keyed by code and title: two titles can share a code (ST108 for a body and for a header).
    failures = {f"{code} {name.strip()}": int(count) for code, name, count in FAILURE.findall(done.stdout)}
    errors = {name.strip(): int(count) for name, count in ERROR.findall(done.stdout)}
    links = LINKS.search(done.stdout)
    return {
        "cases": int(cases[1]),
        "stateful_links_covered": f"{links[1]} of {links[2]}" if links else None,
        "failures": failures,
        "errors": errors,
        "exit_code": done.returncode,
        "seconds": round(seconds, 1),
        "output_tail": done.stdout[-6000:] if failures or errors or done.returncode else "",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--max-examples", type=int, default=30, help="per operation and phase")
    parser.add_argument("--database-url", help="default: a fresh SQLite file")
    args = parser.parse_args()
    if shutil.which("st", path=str(Path(sys.executable).parent)) is None:
        sys.exit("schemathesis is not installed in this environment: pip install -e '.[test]'")

    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        database_url = args.database_url or f"sqlite:///{workdir / 'fuzz.db'}"
        with server_processes(database_url, 1) as servers:
            url = servers[0].url
            ids = seed_the_server(url)
            before = requests_by_status(url)
            runs = {
                f"{who} {ids_given}": fuzz(url, token, ids if ids_given == "seeded ids" else None, args.seed, args.max_examples, workdir)
                for who, token in (("operator", OPERATOR_TOKEN), ("robot", ids["robot_token"]))
                for ids_given in ("any ids", "seeded ids")
            }
            after = requests_by_status(url)
    answered = {status: after.get(status, 0) - before.get(status, 0) for status in sorted(after)}
    # Both /metrics reads are counted too: one 2xx each.
    answered["2xx"] = answered.get("2xx", 0) - 1

    def failures(code: str) -> int:
        return sum(count for run in runs.values() for key, count in run["failures"].items() if key.startswith(code + " "))

    write_json(args.json, {
        "benchmark": "api_fuzz",
        "command": " ".join(["python", "bench/api_fuzz.py", *sys.argv[1:]]),
        "machine": machine(),
        "store": "postgresql" if args.database_url else "sqlite",
        "seed": args.seed,
        "max_examples": args.max_examples,
        "excluded_checks": EXCLUDED_CHECKS,
        "cases": sum(run["cases"] for run in runs.values()),
        "server_errors": failures("ST101"),
        "schema_violations": failures("ST108"),
        "undocumented_statuses": failures("ST103"),
        "failures": sum(sum(run["failures"].values()) for run in runs.values()),
        "errors": sum(sum(run["errors"].values()) for run in runs.values()),
        "requests_answered": answered,
        "runs": runs,
    })


if __name__ == "__main__":
    main()
