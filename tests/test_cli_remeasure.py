"""`run show` after `run remeasure` (issue 28, item 9): the values measured, the estimate before and after, and where the reported best went."""

from __future__ import annotations

import re

import httpx

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from evohil.report import format_fitness
from test_cli import evohil
from test_robot_daemon import make_daemon


def remeasure_and_measure(url: str, robot_token: str, run_id: int, values: list[float]) -> list[dict]:
    """`run remeasure RUN --trials N`, then the robot measures the trials queued as ``values``; returns their leases."""
    best = OperatorClient(url, OPERATOR_TOKEN).run(run_id)["best"]
    asked = evohil("run", "remeasure", str(run_id), "--trials", str(len(values)), "--server", url)
    assert asked.returncode == 0, asked.stderr
    assert f"the reported best now: {format_fitness(best['estimate'])} counts ({best['trials']} trial" in asked.stdout
    leases = []
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {robot_token}"}) as robot:
        for value in values:
            leases.append(robot.post("/api/v1/leases").json())
            assert robot.post(f"/api/v1/leases/{leases[-1]['lease_id']}/result", json={"fitness": value, "raw": {}}).status_code == 200
    return leases


def test_run_show_summarises_re_measurements_and_says_when_the_reported_best_moved(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 6, "generations": 2}, "seed": 4, "noise": "estimate"})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    before = op.run(run["id"])
    assert before["state"] == "completed" and before["remeasured"] == [] and before["best"]["trials"] == 1

    # The robot measures three as the issue saw them: 44, 0 and 744.
    leases = remeasure_and_measure(live_server.url, token, run["id"], [44.0, 0.0, 744.0])
    assert {lease["genome"] for lease in leases} == {before["best"]["genome"]}
    after = op.run(run["id"])
    [measured] = after["remeasured"]
    assert measured["values"] == [44.0, 0.0, 744.0] and measured["genome"] == before["best"]["genome"]
    assert measured["individual_id"] == before["best"]["individual_id"]
    assert measured["before"] == {"trials": 1, "mean": before["best"]["mean"], "stderr": None, "estimate": before["best"]["estimate"], "interval_95": None}
    assert measured["after"]["trials"] == 4 and measured["after"]["estimate"] == after["best"]["estimate"]
    shown = evohil("run", "show", str(run["id"]), "--server", live_server.url)
    assert shown.returncode == 0, shown.stderr
    low, high = measured["after"]["interval_95"]
    assert low < measured["after"]["mean"] < high
    assert (
        f"re-measured individual {measured['individual_id']}: 44, 0, 744 counts; its estimate {format_fitness(before['best']['estimate'])} over 1 trial "
        f"before, {format_fitness(measured['after']['estimate'])} over 4 trials (mean {format_fitness(measured['after']['mean'])}, 95 %: "
        f"{format_fitness(low)} to {format_fitness(high)}) after"
    ) in shown.stdout
    assert "the reported best is now" not in shown.stdout  # it is still the genome re-measured

    # Three zeros more: the genome was lucky, and the reported best goes to another one, which run show says.
    remeasure_and_measure(live_server.url, token, run["id"], [0.0, 0.0, 0.0])
    moved = op.run(run["id"])
    assert moved["best"]["genome"] != before["best"]["genome"] and moved["remeasured"][0]["values"] == [44.0, 0.0, 744.0, 0.0, 0.0, 0.0]
    shown = evohil("run", "show", str(run["id"]), "--server", live_server.url).stdout
    assert "44, 0, 744, 0, 0, 0 counts" in shown and re.search(r"over 7 trials \(mean [^)]*, 95 %: [^)]*\) after", shown), shown
    assert f"the reported best is now another genome: individual {moved['best']['individual_id']}, {format_fitness(moved['best']['estimate'])} counts" in shown
