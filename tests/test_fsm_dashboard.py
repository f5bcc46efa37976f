"""The operator's page for FSM runs (biped-walk): the best FSM as a graph, its size over evaluations and
the best trial's replay, rendered by headless Chromium against a live server on 127.0.0.1.

The robot here is the test itself, over the real HTTP API: it leases every trial of a steady-state
run and posts a fitness computed from the genome with a small synthetic replay (the simulated biped
is tested on its own), so what the page must show is known exactly.

The screenshot for the README comes from the same run:

    .venv/bin/python tests/test_fsm_dashboard.py docs/dashboard-biped.png
"""

from __future__ import annotations

import math
import shutil
import sys
from html.parser import HTMLParser
from pathlib import Path

import httpx
import pytest

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from test_dashboard import chromium, run_robot_until_idle

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium; .ci/run does)")

KIND = "biped-walk"
RUN_CONFIG = {
    "name": "biped page",
    "optimizer": "steady-state",
    "robot_kind": KIND,
    "seed": 1,
    "steady_state": {"population_size": 6, "max_evaluations": 20, "structural_mutation_probability": 0.5},
}
LINKS = ("shank_1", "thigh_1", "thigh_2", "shank_2", "torso")
LENGTHS_M = {"thigh": 0.30, "shank": 0.45, "torso": 0.60}  # not the biped's: the figure must use the replay's own


def transitions(genome: dict) -> list[tuple[int, int]]:
    return [(number, t["target"]) for number, s in enumerate(genome["states"], start=1) for t in s["transitions"]]


def score(genome: dict) -> float:
    """More states and transitions score more, a self-loop most (so the best FSM likely draws one); inside [-20, 100]."""
    self_loop = any(a == b for a, b in transitions(genome))
    return len(genome["states"]) + 0.1 * len(transitions(genome)) + (3.0 if self_loop else 0.0)


def synthetic_replay(genome: dict, frames: int = 60) -> dict:
    """A short made-up gait in the shape the simulated biped records (50 Hz, angles in rad, 1-based states).

    Each thigh swings, its knee bends while it swings forward (shank - thigh < 0), and the hip is as high as the longer leg reaches.
    """
    states = len(genome["states"])
    phase = [0.7 + 2 * math.pi * i / frames for i in range(frames)]
    thigh_1 = [0.35 * math.sin(p) for p in phase]
    thigh_2 = [-x for x in thigh_1]
    shank_1 = [x - 0.3 * max(0.0, math.sin(p + 1.0)) for x, p in zip(thigh_1, phase)]
    shank_2 = [x - 0.3 * max(0.0, math.sin(p + 1.0 + math.pi)) for x, p in zip(thigh_2, phase)]
    reach = lambda t, s: LENGTHS_M["thigh"] * math.cos(t) + LENGTHS_M["shank"] * math.cos(s)  # noqa: E731
    return {
        "t": [round(0.02 * i, 6) for i in range(frames)],
        "angles": {"shank_1": shank_1, "thigh_1": thigh_1, "thigh_2": thigh_2, "shank_2": shank_2, "torso": [0.08 + 0.05 * math.sin(2 * p) for p in phase]},
        "state": [1 + (i * states) // frames for i in range(frames)],
        "hip_x": [0.5 * i / frames for i in range(frames)],
        "hip_z": [max(reach(*leg) for leg in ((thigh_1[i], shank_1[i]), (thigh_2[i], shank_2[i]))) for i in range(frames)],
        "lengths_m": LENGTHS_M,
    }


def drive_fsm_run(url: str, op: OperatorClient, replay: bool = True, max_results: int | None = None, seed: int = 1) -> dict:
    """Register a biped-walk robot, create the run and act as the robot until the run has no trial left (or max_results)."""
    token = op.register_robot(f"biped-{len(op.list_runs())}", KIND, "simulated")["token"]
    run = op.create_run({**RUN_CONFIG, "seed": seed})
    posted = 0
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=10) as robot:
        while max_results is None or posted < max_results:
            response = robot.post("/api/v1/leases")
            if response.status_code == 204:
                break
            assert response.status_code == 200, response.text
            lease = response.json()
            raw = {"replay": synthetic_replay(lease["genome"])} if replay else {}
            result = robot.post(f"/api/v1/leases/{lease['lease_id']}/result", json={"fitness": score(lease["genome"]), "raw": raw})
            assert result.status_code == 200, result.text
            posted += 1
    return op.run(run["id"])


def operator_get(url: str, path: str) -> httpx.Response:
    return httpx.get(f"{url}{path}", headers={"Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=10)


# ---- the rendered page as a tree (Chromium's --dump-dom closes every non-void element, SVG ones too) ----

VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


class Node:
    def __init__(self, tag: str, attrs: dict[str, str], parent: "Node | None") -> None:
        self.tag, self.attrs, self.parent, self.children = tag, attrs, parent, []

    @property
    def classes(self) -> set[str]:
        return set(self.attrs.get("class", "").split())

    def text(self) -> str:
        return "".join(c if isinstance(c, str) else c.text() for c in self.children)

    def own_text(self) -> str:
        """Text not inside a <title> (a tooltip)."""
        return "".join(c if isinstance(c, str) else ("" if c.tag == "title" else c.own_text()) for c in self.children)

    def walk(self):
        for c in self.children:
            if isinstance(c, Node):
                yield c
                yield from c.walk()

    def find_all(self, cls: str | None = None, tag: str | None = None) -> list["Node"]:
        return [n for n in self.walk() if (cls is None or cls in n.classes) and (tag is None or n.tag == tag)]

    def by_id(self, id_: str) -> "Node | None":
        return next((n for n in self.walk() if n.attrs.get("id") == id_), None)


class Dom(HTMLParser):
    def __init__(self, html: str) -> None:
        super().__init__(convert_charrefs=True)
        self.root = self.current = Node("#document", {}, None)
        self.feed(html)
        self.close()

    def handle_starttag(self, tag, attrs):
        node = Node(tag, {k: v or "" for k, v in attrs}, self.current)
        self.current.children.append(node)
        if tag not in VOID:
            self.current = node

    def handle_startendtag(self, tag, attrs):
        self.current.children.append(Node(tag, {k: v or "" for k, v in attrs}, self.current))

    def handle_endtag(self, tag):
        node = self.current
        while node is not None and node.tag != tag:
            node = node.parent
        if node is not None and node.parent is not None:
            self.current = node.parent

    def handle_data(self, data):
        self.current.children.append(data)


def render(url: str, run_id: int, profile: Path) -> Node:
    result = chromium("--dump-dom", f"{url}/#token={OPERATOR_TOKEN}&run={run_id}", profile=profile)
    assert "<html" in result.stdout, result.stderr[-2000:]
    return Dom(result.stdout).root


def condition_label(priority: int, t: dict) -> str:
    """The page's label: the constant to 3 decimals, trailing zeros dropped (JavaScript's String(Number(c.toFixed(3)))), and its unit."""
    constant = "{:g}".format(float(f"{t['constant']:.3f}"))
    unit = f" {t['unit']}" if t.get("unit") else ""
    return f"{priority}: {t['variable']} {t['op']} {'0' if constant == '-0' else constant}{unit}"


def segment(line: Node) -> tuple[float, float]:
    return float(line.attrs["x2"]) - float(line.attrs["x1"]), float(line.attrs["y2"]) - float(line.attrs["y1"])


@pytest.fixture
def operator(live_server):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    yield op
    op.close()


def test_an_fsm_run_shows_its_best_fsm_as_a_graph_its_size_over_evaluations_and_the_best_trial_s_replay(live_server, operator, tmp_path, monkeypatch):
    run = drive_fsm_run(live_server.url, operator)
    assert run["state"] == "completed" and run["real_trials"] == 20
    best = operator.individual(run["id"], run["best"]["individual_id"])
    fsm = best["fsm"]
    structure = operator_get(live_server.url, f"/api/v1/runs/{run['id']}/fsm-structure").json()
    replay = operator_get(live_server.url, f"/api/v1/runs/{run['id']}/replay").json()
    assert len(structure) == 20 and replay["individual_id"] == best["id"]

    # Count what the page asks while Chromium lets it refresh (every 2 s, for 8 s of virtual time).
    from server.service import individual_views

    calls = {"individual": 0, "structure": 0, "replay": 0}

    def counted(name, function):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return function(*args, **kwargs)

        return wrapper

    monkeypatch.setattr(individual_views, "one_individual", counted("individual", individual_views.one_individual))
    monkeypatch.setattr(individual_views, "fsm_structure", counted("structure", individual_views.fsm_structure))
    monkeypatch.setattr(individual_views, "best_replay", counted("replay", individual_views.best_replay))
    page = render(live_server.url, run["id"], tmp_path / "profile")
    shown = page.by_id("detail")
    assert page.by_id("run-state").text() == "completed" and page.by_id("error").text() == ""
    assert "NaN" not in shown.own_text() and "undefined" not in shown.own_text()
    # A finished run has no new trial: fsm-structure and the replay are asked once, however often the page refreshes.
    assert calls["individual"] >= 2, calls
    assert calls["structure"] == 1 and calls["replay"] == 1, calls

    # 1. The graph: one node per state, numbered from 1, state 1 the start; one labelled edge per transition.
    graph = page.by_id("fsm-graph")
    assert graph is not None and graph.tag == "svg" and graph.attrs["data-individual"] == str(best["id"])
    nodes = graph.find_all("fsm-state")
    assert [n.attrs["data-state"] for n in nodes] == [str(s["number"]) for s in fsm["states"]] == [str(k) for k in range(1, len(fsm["states"]) + 1)]
    assert [n.own_text() for n in nodes] == [n.attrs["data-state"] for n in nodes]
    assert [n.attrs["data-state"] for n in nodes if "fsm-start" in n.classes] == ["1"] and graph.find_all("fsm-start-arrow")
    edges = graph.find_all("fsm-edge")
    assert len(edges) == fsm["transitions"] == sum(len(s["transitions"]) for s in fsm["states"])
    drawn = sorted((int(e.attrs["data-from"]), int(e.attrs["data-priority"]), int(e.attrs["data-to"]), e.find_all("fsm-edge-label")[0].own_text()) for e in edges)
    expected = sorted((s["number"], t["priority"], t["target"], condition_label(t["priority"], t)) for s in fsm["states"] for t in s["transitions"])
    assert drawn == expected
    # every edge is an arrow; self-loops are drawn as loops (a cubic curve out and back), the others as one curve between two states
    for e in edges:
        path = e.find_all("fsm-edge-path")[0]
        assert path.attrs["marker-end"].startswith("url(#fsm-arrow-")
        loop = e.attrs["data-from"] == e.attrs["data-to"]
        assert ("fsm-loop" in e.classes) == loop and (" C" in " " + path.attrs["d"]) == loop and ("Q" in path.attrs["d"]) != loop
    assert len({e.find_all("fsm-edge-path")[0].attrs["d"] for e in edges}) == len(edges), "two edges drawn on top of each other"
    # Issue 28: the biped's conditions are in rad (in the label), their meaning in the tooltip and in a legend under the graph.
    assert all(label.endswith(" rad") for *_, label in drawn)
    by_edge = {(s["number"], t["priority"]): t for s in fsm["states"] for t in s["transitions"]}
    for e in edges:
        t = by_edge[(int(e.attrs["data-from"]), int(e.attrs["data-priority"]))]
        tip = e.find_all(tag="title")[0].text()
        assert t["unit"] == "rad" and f"; {t['variable']}: {t['variable_meaning']}, in rad" in tip, tip
    assert page.by_id("fsm-legend").text() == fsm["condition_legend"] and "z6: the total posture deviation, all in rad" in fsm["condition_legend"]
    # Unreachable states (no chain of transitions from state 1) are drawn apart, and the heading counts them.
    dead = [str(st["number"]) for st in fsm["states"] if not st["reachable"]]
    assert [n.attrs["data-state"] for n in nodes if "fsm-unreachable" in n.classes] == dead
    count = len(fsm["states"])
    apart = f" ({count - len(dead)} reachable from state 1, {len(dead)} unreachable)" if dead else ""
    assert f"Best FSM: {count} states{apart}, {fsm['transitions']} transitions" in shown.text()

    # 2. The state count over evaluations: a dot per candidate at its state count, the best-so-far as a step line.
    chart = page.by_id("fsm-structure-chart")
    dots = chart.find_all("fsm-candidate")
    assert [(int(d.attrs["data-number"]), int(d.attrs["data-states"])) for d in dots] == [(p["number"], p["states"]) for p in structure]
    steps = chart.find_all("fsm-best-states")[0].attrs["points"].split()
    changes = sum(1 for a, b in zip(structure, structure[1:]) if a["best_states"] != b["best_states"])
    assert len(steps) == len(structure) + changes  # a corner at each change of the best FSM's size
    ys = [float(p.split(",")[1]) for p in steps]
    assert all(ys[k] == ys[k + 1] or steps[k].split(",")[0] == steps[k + 1].split(",")[0] for k in range(len(ys) - 1)), "a step line: flat or vertical"
    # the run's fitness chart is still there
    assert page.by_id("fitness-chart") is not None

    # 3. The replay: one line per link with a legend, the stick figure, play/pause and a time slider.
    section = page.by_id("replay-section")
    assert section is not None and f"trial {replay['trial_id']} of individual {best['id']}" in section.text()
    lines = page.by_id("replay-chart").find_all("replay-line")
    assert sorted(line.attrs["data-link"] for line in lines) == sorted(LINKS)
    assert all(line.attrs["d"].count("L") == 59 for line in lines)  # 60 frames, none missing
    assert sorted(s.attrs["data-link"] for s in page.by_id("replay-legend").find_all(tag="span")) == sorted(LINKS)
    assert page.by_id("replay-cursor") is not None
    figure = page.by_id("biped-figure")
    bones = {b.attrs["data-link"]: b for b in figure.find_all("biped-link")}
    assert sorted(bones) == sorted(LINKS) and figure.find_all("biped-head")
    play = page.by_id("replay-play")
    assert play.tag == "button" and "play" in play.text() and play.attrs["data-playing"] == "false"
    slider = page.by_id("replay-slider")
    assert slider.tag == "input" and slider.attrs["type"] == "range" and slider.attrs["max"] == "59" and slider.attrs["value"] == "0"
    first_state = replay["replay"]["state"][0]
    assert page.by_id("replay-time").text() == f"t = 0.00 s, state {first_state}, hip at x = 0.00 m"
    # the first frame, drawn with the replay's angle convention (SVG's y points down):
    # legs from the downward vertical, positive = foot forward (+x); the torso from the upward vertical, positive = leaning back
    angles = {k: v[0] for k, v in replay["replay"]["angles"].items()}
    for link, phi in angles.items():
        dx, dy = segment(bones[link])
        length = math.hypot(dx, dy)
        if link == "torso":
            assert (dx / length, dy / length) == pytest.approx((-math.sin(phi), -math.cos(phi)), abs=0.01)
        else:
            assert (dx / length, dy / length) == pytest.approx((math.sin(phi), math.cos(phi)), abs=0.01), link
    thigh, shank = math.hypot(*segment(bones["thigh_1"])), math.hypot(*segment(bones["shank_1"]))
    assert shank / thigh == pytest.approx(LENGTHS_M["shank"] / LENGTHS_M["thigh"], rel=0.01)
    # the graph marks the replay's state at that frame (the replay is of the graph's individual)
    assert [n.attrs["data-state"] for n in nodes if "fsm-active" in n.classes] == [str(first_state)]

    shot = tmp_path / "biped.png"
    chromium(f"--screenshot={shot}", "--window-size=1280,1600", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}", profile=tmp_path / "profile")
    assert shot.stat().st_size > 10_000


def test_an_fsm_run_without_a_replay_says_so_and_shows_no_error(live_server, operator, tmp_path):
    run = drive_fsm_run(live_server.url, operator, replay=False, max_results=3)
    assert run["state"] == "running" and run["real_trials"] == 3
    assert operator_get(live_server.url, f"/api/v1/runs/{run['id']}/replay").status_code == 404
    page = render(live_server.url, run["id"], tmp_path / "profile")
    assert page.by_id("error").text() == ""
    assert page.by_id("fsm-graph") is not None
    # 3 measured and 6 or more asked: the structure plot shows every candidate asked, measured or not
    dots = page.by_id("fsm-structure-chart").find_all("fsm-candidate")
    assert len(dots) == run["individuals_bred"] and sum(1 for d in dots if d.attrs["fill"] == "none") == run["individuals_bred"] - 3
    assert page.by_id("replay-none").text() == "no replay recorded yet"
    for absent in ("replay-chart", "biped-figure", "replay-play", "replay-slider"):
        assert page.by_id(absent) is None, absent


def test_self_loops_are_drawn_as_loops_out_of_their_state(live_server, operator, tmp_path):
    # The first of a few seeded runs whose best FSM has a state leading to itself (the fitness rewards one).
    for seed in range(2, 8):
        run = drive_fsm_run(live_server.url, operator, replay=False, seed=seed)
        fsm = operator.individual(run["id"], run["best"]["individual_id"])["fsm"]
        loops = {(s["number"], t["priority"]) for s in fsm["states"] for t in s["transitions"] if t["target"] == s["number"]}
        if loops:
            break
    assert loops, "no best FSM of seeds 2-7 has a self-loop to draw"
    graph = render(live_server.url, run["id"], tmp_path / "profile").by_id("fsm-graph")
    drawn = [e for e in graph.find_all("fsm-edge") if "fsm-loop" in e.classes]
    assert {(int(e.attrs["data-from"]), int(e.attrs["data-priority"])) for e in drawn} == loops
    assert all(e.attrs["data-to"] == e.attrs["data-from"] for e in drawn)
    circles = [n.find_all(tag="circle")[0] for n in graph.find_all("fsm-state")]
    middle = tuple(sum(float(c.attrs[k]) for c in circles) / len(circles) for k in ("cx", "cy"))  # the states sit on a circle
    for e in drawn:
        circle = graph.by_id(f"fsm-state-{e.attrs['data-from']}").find_all(tag="circle")[0]
        centre, radius = (float(circle.attrs["cx"]), float(circle.attrs["cy"])), float(circle.attrs["r"])
        d = e.find_all("fsm-edge-path")[0].attrs["d"]
        assert d.startswith("M") and " C" in d
        start, c1, c2, end = [tuple(map(float, p.split(","))) for p in d[1:].replace("C", "").split()]
        # it leaves and re-enters its own circle, and bulges away from the middle of the graph
        assert math.dist(start, centre) == pytest.approx(radius, abs=0.2) and math.dist(end, centre) == pytest.approx(radius + 1, abs=0.2)
        away = math.dist(centre, middle) + 20
        assert math.dist(c1, middle) > away and math.dist(c2, middle) > away


def test_a_run_of_another_kind_shows_no_fsm_section(live_server, operator, tmp_path):
    token = operator.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = operator.create_run({"name": "maze", "ga": {"population_size": 4, "generations": 3}, "seed": 2, "noise": "off"})
    run_robot_until_idle(live_server.url, token, "sim-maze", tmp_path / "outbox")
    run = operator.run(run["id"])
    assert run["state"] == "completed" and operator.individual(run["id"], run["best"]["individual_id"])["fsm"] is None
    result = chromium("--dump-dom", f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}", profile=tmp_path / "profile")
    page = Dom(result.stdout).root
    assert page.by_id("run-state").text() == "completed" and page.by_id("best-table") is not None and page.by_id("fitness-chart") is not None
    for absent in ("fsm-graph", "fsm-graph-section", "fsm-structure-chart", "fsm-structure-section", "replay-section", "replay-chart", "biped-figure", "replay-play", "replay-none"):
        assert page.by_id(absent) is None, absent
    assert not page.find_all("fsm-state") and not page.find_all("fsm-edge") and "fsm" not in result.stdout.split("<main>")[1].split("<script>")[0]


def screenshot(path: Path, window: str = "1280,1600") -> None:
    """The README's picture: a real steady-state run on the simulated biped (sim-biped, MuJoCo), in a 1280 x 1600 window."""
    import tempfile

    from conftest import LiveServer
    from server.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(database_url=f"sqlite:///{tmp}/evohil.db", operator_token=OPERATOR_TOKEN, reap_interval_seconds=3600.0)
        with LiveServer(settings) as server:
            op = OperatorClient(server.url, OPERATOR_TOKEN)
            token = op.register_robot("biped-1", "biped-walk", "simulated")["token"]
            op.create_run({"name": "biped walk", "optimizer": "steady-state", "robot_kind": "biped-walk", "seed": 1,
                           "steady_state": {"population_size": 40, "max_evaluations": 1500}})
            run_robot_until_idle(server.url, token, "sim-biped", Path(tmp) / "outbox")
            run = op.list_runs()[-1]
            op.close()
            page = f"{server.url}/#token={OPERATOR_TOKEN}&run={run['id']}"
            result = chromium(f"--screenshot={path.resolve()}", f"--window-size={window}", page, profile=Path(tmp) / "profile")
    if not path.exists():
        raise SystemExit(f"chromium wrote no screenshot: {result.stderr[-2000:]}")
    print(f"wrote {path} ({path.stat().st_size} bytes) of run {run['id']}: {run['real_trials']} trials, best {run['best']['fitness']}")


if __name__ == "__main__":
    screenshot(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/dashboard-biped.png"))
