"""Three simulated robots through the fault-injecting proxy, with server SIGKILLs on top, on both stores (issue 29).

The proxy drops answers after the server carried out the request, cuts them
part-way, resets connections and adds latency (bench/fault_soak.py runs the
same soak longer and reports its figures).  Nothing may be lost or doubled, no
robot may hold two leases at once, no trial may wait longer than a lease
period plus the daemons' back-off, and no daemon may exit.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from conftest import STORES

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import fault_soak  # noqa: E402

pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]


def test_a_run_through_a_faulty_network_and_three_server_kills_loses_nothing(database_url, tmp_path):
    figures = fault_soak.soak(database_url, tmp_path, kills=3, seed=7)
    summary = {k: v for k, v in figures.items() if k != "events"}
    assert figures["run_state"] == "completed", summary
    assert figures["kills"] == 3 and figures["dropped_responses"] > 0, f"the soak must really drop answers: {summary}"
    assert (figures["lost"], figures["doubled"], figures["wrong"]) == (0, 0, 0), summary
    assert figures["max_concurrent_leases_per_robot"] == 1, summary
    assert figures["max_trial_wait_s"] <= figures["lease_seconds"] + 10, summary
    assert figures["daemons_alive_at_end"] == figures["daemons"], summary
    assert figures["wasted_measurements"] == 0, f"a robot's measurement was refused as stale: {summary}"
