"""``evohil demo``: the whole product on one machine.

A real server process on SQLite, real robot-daemon processes with the
simulated maze backend, and the seed's GA (10 x 20).  It prints progress per
generation, then the seed's Fig. 3 as a table and the best genome as Table 1,
and compares with the hand-designed controller on the same start poses.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from evohil.operator_client import OperatorClient
from evohil.report import format_best, format_generation_table, run_unit

# Start poses used to re-measure controllers honestly (a lucky single trial is not a score).
REMEASURE_SEEDS = range(10_000, 10_020)


START_POSE_TEXT = {
    "random-walk": "each robot stays where its last trial left it and drives a random walk before the next",
    "none": "each robot stays where its last trial left it, wedged or not",
    "seeded": "an ideal operator puts each robot at a fresh random pose before every trial",
}

def robot_seconds(trials: int, config: dict) -> float:
    """What ``trials`` cost a real robot: each trial's length, plus the start pose's random walk before it, if any."""
    start_pose = config.get("start_pose") or {}
    walk = float(start_pose.get("walk_seconds", 0.0)) if start_pose.get("policy") == "random-walk" else 0.0
    return trials * (float(config["trial_seconds"]) + walk)


def robot_time_formula(config: dict) -> str:
    start_pose = config.get("start_pose") or {}
    walk = f" + {float(start_pose['walk_seconds']):g} s random walk" if start_pose.get("policy") == "random-walk" else ""
    return f"{float(config['trial_seconds']):g} s trial{walk}"


def robot_time_text(trials: int, config: dict) -> str:
    minutes = round(robot_seconds(trials, config) / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def budget_plan_text(config: dict, generations: int) -> str:
    """What the budget buys, so that a run ending before its last generation is no surprise."""
    noise = config.get("noise") or {}
    budget = config["max_real_trials"]
    extra = noise.get("remeasure_per_generation", 0)
    race = round(noise.get("race_fraction", 0.0) * budget)
    if not race and not extra:
        return f"the search may use all {budget}: {generations} generations"
    parts = [f"{extra} re-measurement(s) a generation"] if extra else []
    if race:
        parts.append(f"a racing finale of {race} trials over the {noise.get('race_candidates')} best genomes")
    return (f"the noise handling spends part of the budget on {' and '.join(parts)}: the search gets {budget - race} trials, "
            f"so it ends before generation {generations} (the budget, not the generation count, is the stop rule)")


def verdict_text(best_mean: float, hand_mean: float, initial_mean: float, initial_single: float, poses: int) -> str:
    """The demo's answer in plain words: is the evolved controller any good, against the two yardsticks the seed paper used."""
    against_hand = "better than" if best_mean > hand_mean else "worse than" if best_mean < hand_mean else "level with"
    against_initial = "better than" if best_mean > initial_mean else "worse than" if best_mean < initial_mean else "level with"
    share = f" ({abs(best_mean - hand_mean) / hand_mean:.0%} {'more' if best_mean > hand_mean else 'less'})" if hand_mean and best_mean != hand_mean else ""
    return (f"verdict: the evolved controller (the reported best) counts {best_mean:.0f} rotations on average over {poses} fresh start poses, "
            f"{against_hand} the hand-designed wall-follower's {hand_mean:.0f}{share}, and {against_initial} the random initial population's "
            f"best, {initial_mean:.0f} (its single lucky trial: {initial_single:.0f}).")


def _interval_words(best: dict) -> str:
    """'; their mean 472, 95 % interval 410 to 526', or '' where the run has none (one trial, or noise off)."""
    if not best.get("interval_95"):
        return ""
    low, high = best["interval_95"]
    return f"; their mean {best['mean']:.0f}, 95 % interval {low:.0f} to {high:.0f}"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_healthy(url: str, process: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"server exited with code {process.returncode} before becoming healthy")
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"server at {url} did not become healthy within {timeout:.0f} s")


def run_demo(args: argparse.Namespace) -> int:
    from sim_fallback.maze import HAND_DESIGNED_GENOME, mean_rotation_count
    from server.service.tokens import new_operator_token

    workdir = Path(tempfile.mkdtemp(prefix="evohil-demo-"))
    db_path = Path(args.database).resolve() if args.database else workdir / "evohil.db"
    token = new_operator_token()
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": token, "EVOHIL_DATABASE_URL": f"sqlite:///{db_path}"}
    processes: list[subprocess.Popen] = []
    logs = []
    succeeded = False
    try:
        server_log = open(workdir / "server.log", "w")
        logs.append(server_log)
        server = subprocess.Popen(
            [sys.executable, "-m", "evohil", "server", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
            env=env, stdout=server_log, stderr=subprocess.STDOUT,
        )
        processes.append(server)
        wait_until_healthy(url, server)
        client = OperatorClient(url, token)
        print(f"server {url} on {db_path}")

        for i in range(1, args.robots + 1):
            robot = client.register_robot(f"demo-sim-{i}", "rcx-wallfollower", "simulated")
            robot_log = open(workdir / f"robot-{i}.log", "w")
            logs.append(robot_log)
            processes.append(
                subprocess.Popen(
                    [sys.executable, "-m", "evohil", "robot", "run", "--server", url, "--token", robot["token"],
                     "--backend", "sim-maze", "--outbox", str(workdir / f"outbox-{i}"), "--poll-seconds", "0.05", "--no-progress",
                     *(("-o", "placement=seeded") if args.start_pose == "seeded" else ())],
                    env=env, stdout=robot_log, stderr=subprocess.STDOUT,
                )
            )
        print(f"{args.robots} simulated robot daemon(s) started (logs in {workdir})")

        budget = args.population * args.generations  # the seed's robot time: 10 x 20 = 200 trials
        config = {"name": "demo: seed GA on the simulated maze", "robot_kind": "rcx-wallfollower", "seed": args.seed,
                  "ga": {"population_size": args.population, "generations": args.generations}, "max_real_trials": budget}
        if args.noise:
            config["noise"] = args.noise
        config["start_pose"] = {"policy": "none" if args.start_pose == "seeded" else args.start_pose}
        run = client.create_run(config)
        print(f"run {run['id']}: population {args.population}, seed {args.seed}, a budget of {budget} real trials "
              f"({args.population} x {args.generations}, the seed's robot time: {robot_time_text(budget, run['config'])} on a real RCX)")
        print(f"fitness: rotation counts in {run['trial_seconds']:g} s (the RCX's rotation sensor on the wheel: more is better)")
        print(budget_plan_text(run["config"], args.generations))
        print(f"noise handling: {args.noise or 'the robot kind default'} {json.dumps(run['config']['noise'])}")
        print(f"start pose: {START_POSE_TEXT[args.start_pose]} {json.dumps(run['config']['start_pose'])}\n")

        shown = 0
        started = time.monotonic()
        while True:
            run = client.run(run["id"])
            generations = client.generations(run["id"])
            complete = [g for g in generations if g["evaluated"] + g["predicted"] == g["individuals"] or run["state"] != "running"]
            for g in complete[shown:]:
                if g["max"] is not None:
                    print(f"  generation {g['generation'] + 1:>3}: max {g['max']:>6.0f}  mean {g['mean']:>7.1f} rotation counts  ({time.monotonic() - started:5.1f} s)", flush=True)
            shown = len(complete)
            if run["state"] not in ("running", "paused"):
                break
            for p in processes:
                if p.poll() is not None:
                    raise RuntimeError(f"a demo process exited early with code {p.returncode}; see {workdir}")
            time.sleep(0.2)

        elapsed = time.monotonic() - started
        print(f"\nrun {run['id']} {run['state']} after {elapsed:.1f} s, at generation {len(generations)}, {run['real_trials']} real trials; why: {run['end_reason']}\n")
        print(format_generation_table(generations, unit=run_unit(run)))
        print()
        print(format_best(run))

        best, luckiest = run["best"], run["best_single_trial"]
        initial_best = generations[0]["max"]
        initial = max((i for i in client.individuals(run["id"], 0) if i["fitness_source"] == "real"), key=lambda i: i["fitness"])
        initial_mean = mean_rotation_count(initial["genome"], REMEASURE_SEEDS)
        hand_mean = mean_rotation_count(HAND_DESIGNED_GENOME, REMEASURE_SEEDS)
        best_mean = mean_rotation_count(best["genome"], REMEASURE_SEEDS)
        luckiest_mean = mean_rotation_count(luckiest["genome"], REMEASURE_SEEDS)
        print(
            f"\nrotation counts, {len(REMEASURE_SEEDS)} fresh start poses each (what the genome is really worth):\n"
            f"  best of the random initial population  {initial_best:7.0f}   (single trial; seed paper: 288)\n"
            f"  random initial best, re-measured       {initial_mean:7.1f}   (mean)\n"
            f"  hand-designed wall-follower            {hand_mean:7.1f}   (mean; seed paper: ~470)\n"
            f"  luckiest single trial                  {luckiest['fitness']:7.0f}   (its single trial; the seed reports this one; seed paper: 589)\n"
            f"  luckiest single trial, re-measured     {luckiest_mean:7.1f}   (mean)\n"
            f"  {'reported best (' + run['best_basis'] + ')':<38} {best['estimate']:7.1f}   (the run's estimate, {best['trials']} real trial(s){_interval_words(best)})\n"
            f"  reported best, re-measured             {best_mean:7.1f}   (mean)"
        )
        print("\n" + verdict_text(best_mean, hand_mean, initial_mean, initial_best, len(REMEASURE_SEEDS)))
        print(f"robot time: these {run['real_trials']} trials would take {robot_time_text(run['real_trials'], run['config'])} on a real RCX "
              f"({robot_time_formula(run['config'])} each); the simulator took {elapsed:.0f} s")
        if args.json:
            figures = {
                "run_id": run["id"],
                "seed": args.seed,
                "population": args.population,
                "robots": args.robots,
                "wall_seconds": round(elapsed, 2),
                "real_trials": run["real_trials"],
                "generations": [
                    {k: g[k] for k in ("generation", "max", "mean", "min", "real_trials")} for g in generations
                ],
                "best": {"genome": best["genome"], "fitness": best["fitness"], "generation": best["generation"], "remeasured_mean": best_mean},
                "best_basis": run["best_basis"],
                "reported": {"estimate": best["estimate"], "trials": best["trials"], "stderr": best["stderr"], "interval_95": best.get("interval_95")},
                "best_single_trial": {"genome": luckiest["genome"], "fitness": luckiest["fitness"], "remeasured_mean": luckiest_mean},
                "noise": run["config"]["noise"],
                "start_pose": args.start_pose,
                "reference": {"hand_designed_mean": hand_mean, "remeasure_poses": len(REMEASURE_SEEDS), "initial_population_best": initial_best,
                              "initial_population_best_remeasured_mean": initial_mean},
                "rcx_robot_seconds": robot_seconds(run["real_trials"], run["config"]),
            }
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)  # `--json out/demo.json` in a fresh clone
            Path(args.json).write_text(json.dumps(figures, indent=2))
            print(f"\nfigures written to {args.json}")
        succeeded = run["state"] == "completed"
        return 0 if succeeded else 1
    finally:
        for p in reversed(processes):
            p.terminate()
        for p in processes:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for fh in logs:
            fh.close()
        keep = getattr(args, "keep", False)
        if succeeded and not args.database and not keep:
            shutil.rmtree(workdir, ignore_errors=True)  # logs are kept when something went wrong
        if succeeded and (keep or args.database):
            # The operator token is a setting, not stored: any new one serves the kept database.
            print(f"\nkept {db_path}" + (f" (and the logs in {workdir})" if keep else "") + "; to look at the run on the web page:\n"
                  f"  EVOHIL_DATABASE_URL=sqlite:///{db_path} EVOHIL_OPERATOR_TOKEN=evo_choose_one evohil server --port 8000")
