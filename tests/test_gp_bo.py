"""The Gaussian-process optimizer (issue 27): what it adds to the seam's rules, which tests/test_optimizers.py checks for it."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from evolution.direction import Direction
from evolution.genomes import BitStrings, RealVectors
from evolution.gp_bo import OPERATOR_ACQUISITION, OPERATOR_DESIGN, OPERATOR_RANDOM, GaussianProcessBO, GPBOConfig, _refit_point
from evolution.optimizer import Evaluation
from server.schemas import parse_run_config

SMALL = GPBOConfig(max_evaluations=30, initial_samples=6, random_candidates=256, local_candidates=64)


def sphere(genome) -> float:
    return float(sum((x - 0.3) ** 2 for x in genome))


def test_the_first_ask_is_the_whole_latin_hypercube_one_point_in_each_slice_of_every_coordinate():
    optimizer = GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=4)
    design = optimizer.ask(1)
    assert len(design) == 6 and {c.operator for c in design} == {OPERATOR_DESIGN}
    points = np.asarray([c.genome for c in design])
    for coordinate in range(3):
        assert sorted(np.floor(points[:, coordinate] * 6).astype(int)) == list(range(6))
    more = optimizer.ask(2)  # more robots than design points: uniform points until a model can be fitted
    assert [c.operator for c in more] == [OPERATOR_RANDOM] * 2 and [c.number for c in more] == [6, 7]


def test_a_batch_ask_for_several_robots_gives_distinct_candidates_the_believer_spreads_them():
    optimizer = GaussianProcessBO(SMALL, RealVectors(2), Direction.MINIMIZE, seed=1)
    design = optimizer.ask(1)
    optimizer.tell([Evaluation(c.number, sphere(c.genome)) for c in design])
    batch = optimizer.ask(4)
    assert len(batch) == 4 and {c.operator for c in batch} == {OPERATOR_ACQUISITION}
    assert [c.batch for c in batch] == [c.number for c in batch], "each candidate its own batch: told the moment its result is in"
    closest = min(math.dist(a.genome, b.genome) for a, b in itertools.combinations(batch, 2))
    assert closest > 1e-3, "kriging believers: a candidate out is not asked again"
    assert all(math.dist(c.genome, (0.3, 0.3)) < 0.15 for c in batch), "all near the minimum the design points to"


def test_under_noise_it_recommends_by_posterior_mean_which_beats_the_luckiest_trial():
    # A 2-D sphere with trial noise of sd 0.05 against values of about 0 to 0.5:
    # the luckiest single trial is often a lucky mediocre point.
    recommended, luckiest = [], []
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        optimizer = GaussianProcessBO(GPBOConfig(max_evaluations=30, initial_samples=6, random_candidates=512, local_candidates=128,
                                                 hyperparameter_restarts=0),
                                      RealVectors(2), Direction.MINIMIZE, seed)
        trials = []
        while optimizer.stop() is None:
            for candidate in optimizer.ask(2):
                value = sphere(candidate.genome) + rng.normal(0.0, 0.05)
                trials.append((value, candidate.genome))
                optimizer.tell([Evaluation(candidate.number, value)])
        number, genome, mean = optimizer.recommended()
        assert genome in [g for _, g in trials] and math.isfinite(mean)
        recommended.append(sphere(genome))
        luckiest.append(sphere(min(trials)[1]))
    assert np.median(recommended) < np.median(luckiest), (recommended, luckiest)
    assert np.median(recommended) < 0.01, "it found the minimum's neighbourhood in 30 noisy trials"


def test_for_a_maximising_kind_the_recommendation_is_in_fitness_units_and_direction():
    optimizer = GaussianProcessBO(SMALL, RealVectors(2), Direction.MAXIMIZE, seed=2)
    design = optimizer.ask(1)
    optimizer.tell([Evaluation(c.number, 10.0 - sphere(c.genome)) for c in design])
    number, genome, mean = optimizer.recommended()
    assert max(10.0 - sphere(c.genome) for c in design) == pytest.approx(10.0 - sphere(genome))
    assert 9.0 < mean <= 10.5


def test_given_up_candidates_are_left_out_and_n_plus_2_in_a_row_fail_the_run():
    optimizer = GaussianProcessBO(SMALL, RealVectors(2), Direction.MINIMIZE, seed=3)
    design = optimizer.ask(1)
    optimizer.tell([Evaluation(design[0].number, None)])
    assert optimizer.stop() is None and optimizer.recommended() is None, "nothing measured: nothing to recommend"
    optimizer.tell([Evaluation(c.number, None) for c in design[1:4]])
    stop = optimizer.stop()
    assert stop is not None and stop.failed and "last 4 candidates were all given up" in str(stop)
    assert optimizer.ask(3) == []


def test_a_state_round_trip_asks_the_same_next_candidates_after_a_hyperparameter_refit():
    optimizer = GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=9)
    for _ in range(4):  # past several refit points of the schedule
        asked = optimizer.ask(3)
        optimizer.tell([Evaluation(c.number, sphere(c.genome)) for c in asked[:-1]])  # the last stays out
        optimizer.tell([Evaluation(asked[-1].number, sphere(asked[-1].genome))])
    out = optimizer.ask(2)
    optimizer.tell([Evaluation(out[0].number, sphere(out[0].genome))])  # one told, one still out
    restored = GaussianProcessBO.from_state_dict(optimizer.state_dict(), RealVectors(3))
    assert restored.ask(3) == optimizer.ask(3)
    assert restored.recommended() == optimizer.recommended()


def test_the_hyperparameters_are_refitted_on_a_schedule_that_thins_out():
    points = sorted({_refit_point(m) for m in range(2, 201)})
    assert points[:9] == [2, 3, 4, 5, 6, 7, 8, 9, 10] and points[-1] <= 200
    assert len(points) < 50, "about 45 fits in 200 values, not 200"
    assert all(_refit_point(m) <= m for m in range(2, 300))


@pytest.mark.parametrize("settings, message", [
    ({"initial_samples": 50, "max_evaluations": 20}, "initial_samples must not exceed max_evaluations"),
    ({"max_evaluations": 1}, "max_evaluations"),
    ({"exploration": -1.0}, "exploration"),
])
def test_bad_settings_are_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        GPBOConfig(**settings)


def test_a_run_config_selects_it_for_the_real_valued_kinds_and_refuses_it_for_bits():
    config = parse_run_config({"optimizer": "gp-bo", "robot_kind": "asguard-gait", "gp_bo": {"max_evaluations": 50}})
    assert config.gp_bo.max_evaluations == 50 and config.gp_bo.initial_samples is None
    with pytest.raises(ValueError, match="searches real-vector genomes, not bits"):
        GaussianProcessBO(GPBOConfig(), BitStrings(8), Direction.MAXIMIZE, 0)


def test_a_state_for_other_genomes_is_refused():
    state = GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=9).state_dict()
    with pytest.raises(ValueError, match="state is for 3-D genomes, the space has 4"):
        GaussianProcessBO.from_state_dict(state, RealVectors(4))


def test_prepare_fits_and_chooses_ahead_and_changes_no_ask():
    prepared, plain = (GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=5) for _ in range(2))
    for optimizer in (prepared, plain):
        design = optimizer.ask(1)
        optimizer.tell([Evaluation(c.number, sphere(c.genome)) for c in design[:-1]])  # one design point still out
    prepared.prepare()
    assert prepared._model is not None and prepared._chosen, "the fit and the next point are done ahead"
    assert plain._model is None, "a tell alone fits nothing: a replayed journal stays cheap"
    assert prepared.ask(2) == plain.ask(2)


def test_prepare_ahead_chooses_the_next_asks_points_so_that_the_ask_chooses_none(monkeypatch):
    prepared, plain = (GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=6) for _ in range(2))
    for optimizer in (prepared, plain):
        design = optimizer.ask(1)
        optimizer.tell([Evaluation(c.number, sphere(c.genome)) for c in design])
    prepared.prepare(ahead=3)
    assert prepared._out == {} and prepared._next_number == plain._next_number  # nothing asked, nothing left out
    chosen = []
    monkeypatch.setattr(prepared, "_choose_point", lambda number: chosen.append(number))  # an ask that had to choose would call it
    asked = prepared.ask(3)
    assert chosen == [] and asked == plain.ask(3)  # the same three points, each believing the ones before it out
    assert len({tuple(c.genome) for c in asked}) == 3
    prepared.tell([Evaluation(asked[0].number, sphere(asked[0].genome))])
    assert prepared._chosen == {}, "a tell makes every point chosen ahead stale"


def test_prepare_ahead_during_the_design_chooses_nothing(monkeypatch):
    optimizer = GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=6)
    monkeypatch.setattr(optimizer, "_choose_point", lambda number: pytest.fail("a design point needs no choosing"))
    optimizer.prepare(ahead=4)
    assert optimizer._chosen == {} and len(optimizer.ask(4)) == optimizer.n_initial


def _asks_after_a_tell_through_the_worker() -> list:
    """A design told through the conductor's optimizer worker, then the next two asks (run here or in a daemonic pool worker)."""
    from server.service import optimizer_worker

    optimizer = GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=8)
    design = optimizer.ask(1)
    told = optimizer_worker.tell_and_prepare(optimizer, [[Evaluation(c.number, sphere(c.genome))] for c in design])
    assert optimizer.state_dict()["told"] == [], "the optimizer given is left as it was: the conductor's cache keeps it"
    asks = [c.genome for c in told.ask(2)]
    optimizer_worker.shutdown()
    return asks


def test_the_optimizer_worker_gives_what_telling_here_gives_and_falls_back_where_it_cannot_start():
    import multiprocessing

    here = GaussianProcessBO(SMALL, RealVectors(3), Direction.MINIMIZE, seed=8)
    for candidate in here.ask(1):
        here.tell([Evaluation(candidate.number, sphere(candidate.genome))])
    expected = [c.genome for c in here.ask(2)]
    assert _asks_after_a_tell_through_the_worker() == expected, "through the worker process: the same object comes back"
    # A multiprocessing pool's worker is daemonic and may not start children: the tell runs in it instead.
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        assert pool.apply(_asks_after_a_tell_through_the_worker) == expected


def test_the_optimizer_worker_ends_when_its_server_is_killed(tmp_path):
    """A SIGKILLed server cannot stop its worker: the worker sees it is gone and ends by itself, instead of waiting for work forever."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    script = (
        "import os, sys, time\n"
        "from server.service import optimizer_worker\n"
        "pool = optimizer_worker._worker()\n"
        "print(pool.submit(os.getpid).result(), flush=True)\n"
        "time.sleep(600)\n"
    )
    server = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(server.stdout.readline())
    finally:
        server.kill()  # SIGKILL: what the test is about, and the clean-up if reading failed
        server.wait()
        server.stdout.close()

    def alive(pid: int) -> bool:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        except FileNotFoundError:
            return False
        return state != "Z"  # a zombie has ended; only its parent's wait is missing

    deadline = time.monotonic() + 10 * optimizer_worker_check_seconds()
    while alive(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    if alive(worker):
        os.kill(worker, signal.SIGKILL)  # leave no orphan behind a failure
        raise AssertionError(f"worker {worker} outlived its killed server")


def optimizer_worker_check_seconds() -> float:
    from server.service import optimizer_worker

    return optimizer_worker.PARENT_CHECK_SECONDS
