"""The page's views, clicked through in headless Chromium against a live server (issue 15).

Driven over the DevTools protocol (tests/browser.py): real mouse clicks on
tabs, rows, links, checkboxes and download buttons, then what the page shows
checked against what the API says.
"""

from __future__ import annotations

import json
import re
import time

import httpx
import pytest

from browser import CHROMIUM, Browser
from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from test_dashboard import run_robot_until_idle

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium; .ci/run does)")

SURROGATE_RUN = {"name": "with surrogate", "ga": {"population_size": 6, "generations": 5}, "seed": 2, "noise": "off",
                 "surrogate": {"enabled": True, "real_per_generation": 3, "warmup_samples": 6}}
PLAIN_RUN = {"name": "plain", "ga": {"population_size": 6, "generations": 5}, "seed": 3, "noise": "off"}


@pytest.fixture
def two_runs(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    first = op.create_run(SURROGATE_RUN)
    run_robot_until_idle(live_server.url, token, "sim-maze", tmp_path / "outbox")
    second = op.create_run(PLAIN_RUN)
    run_robot_until_idle(live_server.url, token, "sim-maze", tmp_path / "outbox")
    yield op, op.run(first["id"]), op.run(second["id"])
    op.close()


def shown(browser: Browser, selector: str) -> bool:
    return browser.wait_for(f"!!document.querySelector({json.dumps(selector)})", what=selector)


def test_each_view_of_a_run_is_a_click_away_and_shows_what_the_api_holds(live_server, two_runs, tmp_path):
    op, run, other = two_runs
    with Browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}")
        shown(browser, "#fitness-chart")
        # The token is kept in the tab, not left in the address bar.
        assert browser.js("location.hash") == f"#run={run['id']}"

        # Overview: the surrogate's generations are marked on the curve.
        generations = op.generations(run["id"])
        assert browser.js("document.querySelectorAll('#fitness-chart path.mark-predicted').length") == sum(1 for g in generations if g["predicted"] > 0) > 0

        # Individuals: the last generation, its parents in the one before, a click on a parent goes there.
        browser.click('button.tab[data-view="individuals"]')
        shown(browser, "#individuals")
        assert browser.js("location.hash") == f"#run={run['id']}&view=individuals"
        last = op.individuals(run["id"], len(generations) - 1)
        assert browser.js("[...document.querySelectorAll('#individuals tbody tr')].map((r) => Number(r.dataset.individual))") == [i["id"] for i in last]
        assert browser.js("document.querySelector('#gen-select').value") == str(len(generations))
        lines = sum(len(i["parent_ids"]) for i in last)
        assert browser.js("document.querySelectorAll('#genealogy line.lineage').length") == lines > 0
        parent = last[0]["parent_ids"][0]
        browser.click(f'#individuals a.parent[data-parent="{parent}"]')
        browser.wait_for(f"!!document.querySelector('#individuals tr.picked[data-individual=\"{parent}\"]')", what="the parent's row, picked")
        assert browser.js("location.hash") == f"#run={run['id']}&view=individuals&gen={len(generations) - 1}&ind={parent}"

        # Trials: the latest attempts, newest first; a robot's name opens its own view.
        browser.click('button.tab[data-view="trials"]')
        shown(browser, "table.trials")
        records = op.trials(run["id"])
        assert browser.js("[...document.querySelectorAll('table.trials tbody tr')].map((r) => Number(r.dataset.lease))") == [r["lease_id"] for r in records][::-1]

        # Events: newest first, as the API logs them.
        browser.click('button.tab[data-view="events"]')
        shown(browser, "#events")
        events = httpx.get(f"{live_server.url}/api/v1/runs/{run['id']}/events?order=newest&limit=200", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}).json()
        assert browser.js("[...document.querySelectorAll('#events tbody tr')].map((r) => r.dataset.event)") == [e["event"] for e in events]

        # Compare: both runs of the kind, one line each; unticking one leaves the other.
        browser.click('button.tab[data-view="compare"]')
        shown(browser, "#compare-chart polyline")
        assert browser.js("[...document.querySelectorAll('#compare-chart polyline.compare-run')].map((p) => Number(p.dataset.run))") == [run["id"], other["id"]]
        browser.click(f'#compare-runs input[data-run="{other["id"]}"]')
        browser.wait_for("document.querySelectorAll('#compare-chart polyline.compare-run').length === 1", what="one line left")
        assert browser.js("location.hash") == f"#run={run['id']}&view=compare&compare={run['id']}"
        # A step line: a point per generation, and one more at each step up.
        points = browser.js("document.querySelector('#compare-chart polyline.compare-run').getAttribute('points').split(' ')")
        assert len(points) == 2 * len(generations) - 1, points
        # It ends at the run's best single trial, after all its real trials (the x axis's right end).
        ends = browser.js("(() => { const p = document.querySelector('#compare-chart polyline.compare-run').getAttribute('points').split(' ').map((v) => v.split(',').map(Number)); return [Math.max(...p.map((q) => q[0])), p[p.length - 1][0]]; })()")
        assert ends[0] == ends[1]

        # Surrogate: one dot per individual that was predicted and then measured.
        browser.click('button.tab[data-view="surrogate"]')
        shown(browser, "#surrogate-scatter")
        everyone = [i for g in range(len(generations)) for i in op.individuals(run["id"], g)]
        pairs = [i for i in everyone if i["predicted_fitness"] is not None and i["fitness_source"] == "real"]
        assert browser.js("Number(document.querySelector('#surrogate-scatter').dataset.points)") == len(pairs) > 0
        assert browser.js("document.querySelectorAll('#surrogate-scatter circle.prediction').length") == len(pairs)

        # The robot's own view, from its row in the fleet table.
        browser.click('#robots tr[data-robot="sim-1"]')
        shown(browser, "#robot-info")
        assert browser.js("location.hash") == "#robot=sim-1"
        mine = httpx.get(f"{live_server.url}/api/v1/robots/sim-1/trials?limit=50", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}).json()
        assert browser.js("[...document.querySelectorAll('table.trials tbody tr')].map((r) => Number(r.dataset.lease))") == [r["lease_id"] for r in mine]
        assert f"{run['real_trials'] + other['real_trials']} done, 0 failed, 0 expired" in browser.text("#robot-info")
        browser.click("#robot-back")
        shown(browser, "#view-surrogate")


def test_a_run_s_config_is_cloned_into_the_form_and_created_again(live_server, two_runs):
    op, run, _ = two_runs
    with Browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}&view=config")
        shown(browser, "#run-config")
        assert json.loads(browser.js("document.querySelector('#run-config').textContent")) == run["config"]
        browser.click("#clone-run")
        assert json.loads(browser.js("document.querySelector('#config').value")) == {**run["config"], "name": "with surrogate (copy)"}
        browser.click("#create")
        browser.wait_for(f"!!document.querySelector('tr.run[data-run=\"{run['id'] + 2}\"]')", what="the cloned run in the table")
    clone = op.run(run["id"] + 2)
    assert {**clone["config"], "name": run["name"]} == run["config"]


def downloaded(saved, seconds: float = 20):
    """The file the browser saves, once it is there (Chromium writes it a moment after the click)."""
    deadline = time.monotonic() + seconds
    while not saved.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert saved.exists(), f"{saved.name} was not downloaded: {sorted(p.name for p in saved.parent.iterdir())}"
    return saved


def test_every_table_downloads_from_its_button_as_the_server_writes_it(live_server, two_runs, tmp_path):
    _, run, _ = two_runs
    folder = tmp_path / "downloads"
    folder.mkdir()
    with Browser() as browser:
        browser.allow_downloads(folder)
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}")
        for table in ("generations", "individuals", "trials", "events"):
            for fmt in ("csv", "json"):
                browser.click(f'button.download[data-table="{table}"][data-format="{fmt}"]')
                saved = downloaded(folder / f"run-{run['id']}-{table}.{fmt}")
                served = httpx.get(f"{live_server.url}/api/v1/runs/{run['id']}/export/{table}?format={fmt}", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"})
                assert saved.read_text() == served.text
        # The reported best as an NQC program for the brick, as the server writes it.
        browser.click("#download-nqc")
        saved = downloaded(folder / f"run-{run['id']}-best.nqc")
        served = httpx.get(f"{live_server.url}/api/v1/runs/{run['id']}/export/nqc", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"})
        assert saved.read_text() == served.text and f"reported best individual {run['best']['individual_id']} of run {run['id']}" in served.text


def test_a_half_measured_generation_is_drawn_as_partial_with_round_ticks_and_the_robot_time_left(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("rcx-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"name": "half", "ga": {"population_size": 4, "generations": 3}, "seed": 1, "noise": "off"})
    robot = httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {token}"})
    fitness = iter([37.0, 212.0, 505.0, 148.0, 333.0, 90.0])
    for _ in range(6):  # generation 1 whole, then 2 of generation 2's 4
        lease = robot.post("/api/v1/leases").json()
        assert robot.post(f"/api/v1/leases/{lease['lease_id']}/result", json={"fitness": next(fitness), "raw": {}}).status_code == 200
    waiting = robot.post("/api/v1/leases").json()  # on the robot, no heartbeat yet
    robot.close()
    with Browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}")
        shown(browser, "#fitness-chart")
        assert browser.js("document.querySelector('#fitness-chart').dataset.partial") == "2"
        assert browser.js("document.querySelector('#fitness-chart .series-max').getAttribute('points').split(' ').length") == 1  # generation 1 only
        assert browser.js("document.querySelector('#fitness-chart .partial-max').getAttribute('points').split(' ').length") == 2  # 1 -> 2, dashed
        assert "generation 2: 2 of 4 so far" in browser.text("#fitness-chart")
        # Round ticks: 0, 200, 400, 600 for values up to 505, not 0, 126, 252, ...
        ticks = browser.js("[...document.querySelectorAll('#fitness-chart text.tick')].map((t) => t.textContent)")
        assert ticks == ["0", "200", "400", "600"], ticks
        # A trial on the robot with no heartbeat yet: an empty bar, not a busy one.
        assert browser.js(f"document.querySelector('tr[data-lease=\"{waiting['lease_id']}\"] progress').value") == 0
        assert browser.js(f"document.querySelector('tr[data-lease=\"{waiting['lease_id']}\"] progress').hasAttribute('value')")
        # Left: 2 trials of generation 2, and generation 3's 4 (as many as each whole generation took).
        text = browser.text("#robot-time")
        assert re.search(r"left ≈ [\d.]+ (s|min|h) of robot time for ≈ 6 more real trials", text), text
        assert "measured (6 real trials" in text
    op.close()


def test_with_no_run_yet_the_page_says_so_and_the_generation_is_counted_from_1_everywhere(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    with Browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}")
        assert browser.text("#no-run") == "no runs yet: start one below"
        run = op.create_run({"name": "fresh", "ga": {"population_size": 4, "generations": 20}})
        browser.wait_for(f"!!document.querySelector('tr.run[data-run=\"{run['id']}\"]')", what="the new run")
        assert browser.js(f"document.querySelector('tr.run[data-run=\"{run['id']}\"] td:nth-child(4)').textContent") == "1/20"
        assert "generation 1 of 20" in browser.text("#run-info") and run["generation_label"] == "generation 1 of 20"
    op.close()


def test_the_best_maze_trial_is_replayed_from_the_path_the_simulated_robot_sent(live_server, two_runs):
    op, run, _ = two_runs
    replay = httpx.get(f"{live_server.url}/api/v1/runs/{run['id']}/replay", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}).json()
    assert replay["replay"]["kind"] == "maze-path" and replay["fitness"] == run["best_single_trial"]["fitness"]
    assert len(replay["replay"]["t"]) == 201 and replay["replay"]["t"][-1] == 50.0
    # Only a new best keeps its path: the other trials say it was dropped.
    kept = [r for r in op.trials(run["id"], raw=True) if r["raw"] and "replay" in r["raw"]]
    assert replay["trial_id"] in {r["trial_id"] for r in kept} and len(kept) < run["real_trials"]
    with Browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}")
        shown(browser, "#maze-replay")
        assert browser.js("Number(document.querySelector('#maze-replay').dataset.trial)") == replay["trial_id"]
        assert browser.js("document.querySelector('#maze-path').getAttribute('points').split(' ').length") == 201
        assert browser.js("document.querySelectorAll('#maze-replay .maze-island').length") == len(replay["replay"]["maze"]["islands"])
        start = browser.js("document.querySelector('#maze-robot').getAttribute('transform')")
        assert start.startswith(f"translate({replay['replay']['x'][0]},{-replay['replay']['y'][0]})")
        browser.click("#maze-play")
        browser.wait_for("Number(document.querySelector('#maze-slider').value) > 4", what="the replay to play")
        assert browser.js("document.querySelector('#maze-robot').getAttribute('transform')") != start
        # The slider puts the robot where the path says it was at that time; the 2 s refresh keeps it there.
        browser.js("(() => { const s = document.querySelector('#maze-slider'); s.value = 200; s.dispatchEvent(new Event('input')); })()")
        assert browser.text("#maze-time") == "50 of 50 s"
        end = f"translate({replay['replay']['x'][200]},{-replay['replay']['y'][200]})"
        assert browser.js("document.querySelector('#maze-robot').getAttribute('transform')").startswith(end)
        time.sleep(2.5)
        assert browser.js("document.querySelector('#maze-robot').getAttribute('transform')").startswith(end)


def test_the_page_s_drawing_holds_for_the_awkward_cases(live_server):
    """The page's own functions on made-up inputs: gaps between partial generations, equal values, a budget and a limit."""
    def generation(g, pending=0, best=100.0):
        return {"generation": g, "individuals": 4, "evaluated": 4 - pending, "predicted": 0, "pending": pending, "max": best, "mean": best / 2, "min": 0.0, "best": best, "real_trials": 4 - pending, "attempts": 4}

    running = {"state": "running", "direction": "maximize", "max_real_trials": None, "generations": 8, "real_trials": 10}
    with Browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}")
        shown(browser, "#no-run")
        gens = [generation(0), generation(1, pending=2), generation(2), generation(3, pending=1), generation(4, pending=3)]
        chart = f"fitnessChart({json.dumps(gens)}, {json.dumps(running)})"
        drawn = browser.js(f"(() => {{ const svg = {chart}; return {{ partial: svg.dataset.partial, solid: [...svg.querySelectorAll('.series-max')].map((p) => p.getAttribute('points').split(' ').length),"
                           f" dashed: svg.querySelector('.partial-max').getAttribute('points').split(' ').length, notes: [...svg.querySelectorAll('.partial-note')].map((t) => t.textContent), nan: svg.outerHTML.includes('NaN') }}; }})()")
        # Whole generations 1 and 3 are one solid piece each (not one line across 2), the dashed line runs through all five.
        assert drawn == {"partial": "2,4,5", "solid": [1, 1], "dashed": 5, "nan": False,
                         "notes": ["generation 2: 2 of 4 so far; generation 4: 3 of 4 so far; generation 5: 1 of 4 so far"]}, drawn
        # A given-up individual settles its generation (pending 0), and a paused run is still under way.
        settled = {**generation(1), "evaluated": 3, "real_trials": 3}
        paused = {**running, "state": "paused"}
        assert browser.js(f"fitnessChart({json.dumps([generation(0), settled, generation(2, pending=1)])}, {json.dumps(paused)}).dataset.partial") == "3"
        # Left: the budget or the generation limit, whichever ends the run first.
        whole = [generation(0), generation(1)]
        assert browser.js(f"remainingTrials({json.dumps({**running, 'max_real_trials': 10000})}, {json.dumps(whole)})") == 4 * 6
        assert browser.js(f"remainingTrials({json.dumps({**running, 'max_real_trials': 15})}, {json.dumps(whole)})") == 5
        assert browser.js(f"remainingTrials({json.dumps({**running, 'state': 'completed'})}, {json.dumps(whole)})") is None
        # The operator's re-measurements: not counted by the budget, and still to come, whatever the run's state.
        asked = {"queued": 2, "leased": 1, "done": 3, "failed": 0, "cancelled": 0}
        budgeted = {**running, "max_real_trials": 15, "real_trials": 13, "budget_used": 10, "remeasurements": asked}
        assert browser.js(f"remainingTrials({json.dumps(budgeted)}, {json.dumps(whole)})") == 5 + 3
        assert browser.js(f"remainingTrials({json.dumps({**budgeted, 'state': 'completed'})}, {json.dumps(whole)})") == 3
        # Every value equal (a flat curve, a single run in the comparison): a finite axis, no NaN.
        flat = [generation(g, best=-3.0) | {"min": -3.0, "mean": -3.0} for g in range(3)]
        assert "NaN" not in browser.js(f"fitnessChart({json.dumps(flat)}, {json.dumps(running)}).outerHTML")
        # A parent of an older generation (steady-state) links to that generation.
        child = {"id": 90, "generation": 6, "index": 0, "parent_ids": [12, 40], "parent_generations": [2, 5]}
        links = browser.js(f"[...parentsCell({json.dumps(child)}, new Map()).querySelectorAll('a.parent')].map((a) => a.textContent)")
        assert links == ["id 12 (gen 3)", "id 40 (gen 6)"]


def test_the_best_is_re_measured_from_its_button_and_the_page_shows_the_trials_come_in(live_server, tmp_path):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"name": "to re-measure", "ga": {"population_size": 4, "generations": 2}, "seed": 3, "noise": "off"})
    run_robot_until_idle(live_server.url, token, "sim-maze", tmp_path / "outbox")
    before = op.run(run["id"])
    assert before["state"] == "completed"
    with Browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}")
        shown(browser, "#remeasure-button")
        assert "no re-measurements asked yet" in browser.text("#remeasure-status")
        assert "the run stays completed" in browser.text("#remeasure-cost")
        # Typed as a person types: the field focused and its text replaced.
        browser.click("#remeasure-trials")
        browser.js("document.querySelector('#remeasure-trials').select()")
        browser.page("Input.insertText", {"text": "3"})
        browser.wait_for("document.querySelector('#remeasure-cost').textContent.includes('2.5 min')", what="the cost of 3 trials of 50 s")
        # A count outside 1-100 is not sent: the button is off, and the page says why.
        browser.page("Input.insertText", {"text": "00"})  # "300"
        assert browser.js("document.querySelector('#remeasure-button').disabled") is True
        assert "a whole number of trials from 1 to 100" in browser.text("#remeasure-cost")
        # The 2 s refresh rebuilds the panel; what is being typed keeps its focus and text, and its checks.
        stamp = browser.text("#status")
        browser.wait_for(f"document.querySelector('#status').textContent !== {json.dumps(stamp)}", timeout=10, what="a refresh")
        assert browser.js("[document.activeElement.id, document.activeElement.value]") == ["remeasure-trials", "300"]
        assert browser.js("document.querySelector('#remeasure-button').disabled") is True
        browser.page("Input.dispatchKeyEvent", {"type": "keyDown", "key": "Backspace", "code": "Backspace", "windowsVirtualKeyCode": 8})
        browser.page("Input.dispatchKeyEvent", {"type": "keyUp", "key": "Backspace", "code": "Backspace", "windowsVirtualKeyCode": 8})
        browser.page("Input.dispatchKeyEvent", {"type": "keyDown", "key": "Backspace", "code": "Backspace", "windowsVirtualKeyCode": 8})
        browser.page("Input.dispatchKeyEvent", {"type": "keyUp", "key": "Backspace", "code": "Backspace", "windowsVirtualKeyCode": 8})
        browser.wait_for("document.querySelector('#remeasure-trials').value === '3' && !document.querySelector('#remeasure-button').disabled", what="3 again")

        browser.click("#remeasure-button")
        browser.wait_for("document.querySelector('#remeasure-status').textContent.includes('3 queued')", what="the order shown")
        assert f"queued 3 re-measurements of individual {before['best']['individual_id']}" in browser.text("#remeasure-status")
        assert op.run(run["id"])["remeasurements"]["queued"] == 3

        run_robot_until_idle(live_server.url, token, "sim-maze", tmp_path / "outbox")
        after = op.run(run["id"])
        assert after["remeasurements"]["done"] == 3 and after["best"]["trials"] == before["best"]["trials"] + 3
        browser.wait_for("document.querySelector('#remeasure-status').textContent.includes('3 done')", what="the trials in")
        assert f"over {after['best']['trials']} real trials" in browser.text("#best-estimate")
        assert browser.text("#run-state") == "completed"

        # Two more asked, then withdrawn before any robot takes them.
        browser.click("#remeasure-trials")
        browser.js("document.querySelector('#remeasure-trials').select()")
        browser.page("Input.insertText", {"text": "2"})
        browser.click("#remeasure-button")
        shown(browser, "#remeasure-withdraw")
        browser.click("#remeasure-withdraw")
        browser.wait_for("document.querySelector('#remeasure-status').textContent.includes('withdrew 2 queued re-measurements')", what="the withdrawal")
        assert op.run(run["id"])["remeasurements"] == {"queued": 0, "leased": 0, "done": 3, "failed": 0, "cancelled": 2}
    op.close()
