"""Noise is declared where it arises (issue 28, item 1).

A backend that adds noise says so in each result's raw (``noise_sd``).  With
noise handling off, a single trial that carries declared noise does not reach
a run's target: the run goes on, and says why in its events.  Intervals are
shown only where they mean something: not over one trial, nor on trials
declared noise-free.
"""

from __future__ import annotations

import threading

from robot_clients.backend import TrialSpec
from robot_clients.backends import create_backend

SPHERE = {
    "robot_kind": "function-nd",
    "kind_options": {"function": "sphere", "dimension": 2},
    "optimizer": "cmaes",
    "cmaes": {"popsize": 3, "max_generations": 2},
    "target_fitness": 1e-6,
    "noise": "off",
}


def measure_all(api, token: str, fitness: float, raw: dict) -> int:
    """Every trial the run leases gets ``fitness`` (the first; the others a little more), as a robot declaring ``raw`` measured it;
    how many there were.  (Equal values would stop CMA-ES as a flat function.)"""
    measured = 0
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        assert api.result(token, lease["lease_id"], fitness + 0.5 * measured, raw).status_code == 200
        measured += 1
    return measured


def events_of(api, run_id: int, event: str) -> list[dict]:
    events = api.client.get(f"/api/v1/runs/{run_id}/events?limit=500", headers=api.operator).json()
    return [e for e in events if e["event"] == event]


def test_a_single_noisy_trial_past_the_target_does_not_end_a_run_with_noise_off_and_the_run_says_why(api):
    token = api.register_robot("fn-1", "function-nd")
    run = api.create_run(**SPHERE)
    assert measure_all(api, token, -0.0015, {"noise_sd": 0.01}) == 6  # both generations: the target did not stop it
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and "target" not in shown["end_reason"]
    [unconfirmed] = events_of(api, run["id"], "target-unconfirmed")
    assert unconfirmed["detail"]["noise_sd"] == 0.01
    assert "its backend adds noise (sd 0.01) and the run's noise handling is off" in unconfirmed["detail"]["why"]


def test_a_trial_declared_noise_free_reaches_the_target(api):
    token = api.register_robot("fn-1", "function-nd")
    run = api.create_run(**SPHERE)
    assert measure_all(api, token, 1e-7, {"noise_sd": 0.0}) == 3  # the first generation
    shown = api.run(run["id"])
    assert shown["end_reason"] == "target fitness 1e-06 reached (1e-07)"
    assert shown["best"]["stderr"] is None  # one trial, declared noise-free: no interval
    assert events_of(api, run["id"], "target-unconfirmed") == []


def test_a_trial_that_declares_nothing_counts_for_the_target_as_the_seeds_did(api):
    token = api.register_robot("fn-1", "function-nd")
    run = api.create_run(**SPHERE)
    measure_all(api, token, 1e-7, {})
    assert api.run(run["id"])["end_reason"] == "target fitness 1e-06 reached (1e-07)"


def test_no_interval_over_one_trial_nor_on_noise_free_trials_and_one_over_noisy_repeats(api):
    token = api.register_robot("fn-1", "function-nd")
    noisy = api.create_run(**{**SPHERE, "target_fitness": None, "noise": "estimate"})
    measure_all(api, token, 3.0, {"noise_sd": 0.5})
    assert api.run(noisy["id"])["best"]["stderr"] is None and api.run(noisy["id"])["best"]["interval_95"] is None  # every genome measured once
    assert api.client.post(f"/api/v1/runs/{noisy['id']}/remeasure", json={"trials": 2}, headers=api.operator).status_code == 201
    measure_all(api, token, 2.0, {"noise_sd": 0.5})
    best = api.run(noisy["id"])["best"]
    assert best["trials"] == 3 and best["stderr"] is not None
    assert best["interval_95"][0] < best["mean"] < best["interval_95"][1]

    quiet = api.create_run(**{**SPHERE, "target_fitness": None, "noise": "estimate"})
    measure_all(api, token, 3.0, {"noise_sd": 0.0})
    api.client.post(f"/api/v1/runs/{quiet['id']}/remeasure", json={"trials": 2}, headers=api.operator)
    measure_all(api, token, 3.0, {"noise_sd": 0.0})
    best = api.run(quiet["id"])["best"]
    assert best["trials"] == 3 and best["stderr"] is None and best["interval_95"] is None  # repeats of a noise-free function: nothing to be unsure of
    [remeasured] = api.run(quiet["id"])["remeasured"]
    assert remeasured["after"]["trials"] == 3 and remeasured["after"]["stderr"] is None and remeasured["after"]["interval_95"] is None


def test_sim_function_declares_the_noise_it_adds():
    spec = TrialSpec(trial_id=1, lease_id=1, robot_kind="function-nd", genome=[0.5, 0.5], trial_seconds=1.0, trial_seed=7,
                     kind_options={"function": "sphere", "dimension": 2})
    for noise_sd in (0.0, 0.01):
        outcome = create_backend("sim-function", {"noise_sd": noise_sd}).run_trial(spec, lambda *_: None, threading.Event())
        assert outcome.raw["noise_sd"] == noise_sd
        assert outcome.fitness == outcome.raw["noise_free"] + outcome.raw["noise"]
