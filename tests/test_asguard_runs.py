"""asguard-gait runs through the API: the kind's experiments, their direction, and bad options refused; on SQLite and on PostgreSQL."""

from __future__ import annotations

import pytest

from conftest import STORES
from robot_kinds.asguard_gait import KIND, KIND_NAME

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

VERTICAL = {"experiment": "vertical", "mode": "c", "froude": 0.4}


def test_the_kinds_endpoint_describes_both_experiments(api):
    shown = api.client.get(f"/api/v1/kinds/{KIND_NAME}", headers=api.operator).json()
    assert shown["genome"]["dimension"] == 7 and shown["direction"] == "maximize" and shown["trial_seconds_default"] == 10.0
    vertical = api.client.get(f"/api/v1/kinds/{KIND_NAME}", params={"kind_options": '{"experiment": "vertical", "froude": 0.4}'}, headers=api.operator).json()
    assert vertical["genome"]["dimension"] == 3 and vertical["direction"] == "minimize"
    assert vertical["details"]["evolved_parameters"] == ["phase_fr", "phase_hl", "phase_hr"]
    assert vertical["details"]["omega_max"] == pytest.approx(4.863, abs=2e-3)  # Table 2.2, Fr 0.40


def test_a_vertical_cmaes_run_leases_three_phases_and_minimises_the_reported_deviation(api):
    token = api.register_robot("rover-1", KIND_NAME)
    run = api.create_run(name="phases", optimizer="cmaes", robot_kind=KIND_NAME, kind_options=VERTICAL,
                         cmaes={"popsize": 4, "max_generations": 2}, seed=3)
    assert run["direction"] == "minimize"
    told = []
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        assert len(lease["genome"]) == 3 and lease["trial_seconds"] == 10.0
        assert [row["parameter"] for row in lease["decoded"]][:4] == ["omega_1", "omega_2", "phi_1", "phi_2"]
        deviation = 1.0 + sum(lease["genome"])  # a stand-in measurement: this test is about the API, not physics
        told.append(deviation)
        assert api.result(token, lease["lease_id"], deviation, raw={"vertical_deviation_mm": deviation}).status_code == 200
    shown = api.run(run["id"])
    assert shown["state"] == "completed" and shown["real_trials"] == 8
    assert shown["best"]["fitness"] == min(told)


@pytest.mark.parametrize(
    "kind_options",
    [{"experiment": "vertical", "mode": "z"}, {"experiment": "vertical", "mode": ["c"]}, {"experiment": "vertical", "froude": -1},
     {"experiment": "walk"}, {"omega_max": 1000}, ({"experiment": "vertical"}, 1.0), ({"experiment": "distance"}, 120.0)],
)
def test_bad_asguard_kind_options_or_trial_lengths_are_refused_with_422_and_create_nothing(api, kind_options):
    kind_options, trial_seconds = kind_options if isinstance(kind_options, tuple) else (kind_options, None)
    config = {"name": "bad", "optimizer": "cmaes", "robot_kind": KIND_NAME, "kind_options": kind_options}
    if trial_seconds is not None:
        config["trial_seconds"] = trial_seconds  # too short for the IMU chain's settle second, or longer than 16-bit ms
    response = api.client.post("/api/v1/runs", json=config, headers=api.operator)
    assert response.status_code == 422, response.text
    assert api.sql("select count(*) from runs") == [(0,)]


def test_a_deviation_outside_the_kinds_range_is_refused(api):
    token = api.register_robot("rover-1", KIND_NAME)
    api.create_run(name="phases", optimizer="cmaes", robot_kind=KIND_NAME, kind_options=VERTICAL, cmaes={"popsize": 4, "max_generations": 1})
    lease = api.lease_ok(token)
    assert api.result(token, lease["lease_id"], -5.0).status_code == 422  # a deviation is never negative
    low, high = KIND.fitness_range(KIND.parse_options(VERTICAL))
    assert api.result(token, lease["lease_id"], high + 1).status_code == 422
    assert api.result(token, lease["lease_id"], 2.5).status_code == 200
