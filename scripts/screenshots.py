"""The README's pictures of the operators' page, made anew from real runs: `python scripts/screenshots.py`.

A server on 127.0.0.1 with a fresh SQLite file, simulated robots (sim-maze,
sim-function, sim-biped) that run real trials, and headless Chromium over
the DevTools pipe (tests/browser.py) that clicks to each view and saves it:

    docs/dashboard.png              an RCX run with the surrogate: the curve, the robot time, the best as Table 1
    docs/dashboard-individuals.png  a generation's individuals and who bred them
    docs/dashboard-compare.png      runs compared by best trial against real trials spent
    docs/dashboard-surrogate.png    the surrogate's predictions against later measurements
    docs/dashboard-events.png       the run's event log
    docs/dashboard-robot.png        one robot's view
    docs/dashboard-cmaes.png        a CMA-ES run on a log axis
    docs/dashboard-biped.png        a biped FSM run (tests/test_fsm_dashboard.py draws it)

`--only overview,compare` makes some of them; `--quick` uses short runs (the
test does); `--out DIR` writes elsewhere.  Needs chromium (apt-get install chromium).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from browser import Browser  # noqa: E402  (tests/browser.py)
from conftest import OPERATOR_TOKEN, LiveServer  # noqa: E402
from evohil.operator_client import OperatorClient  # noqa: E402
from server.settings import Settings  # noqa: E402
from test_dashboard import run_robot_until_idle  # noqa: E402

VIEWS = ("overview", "individuals", "compare", "surrogate", "events", "robot", "cmaes", "biped")


def rcx_runs(op: OperatorClient, url: str, outbox: Path, quick: bool) -> tuple[int, int]:
    """The seed's GA on the simulated maze, with the surrogate and without, on one simulated robot."""
    token = op.register_robot("sim-maze-1", "rcx-wallfollower", "simulated")["token"]
    generations = 6 if quick else 20
    plain = op.create_run({"name": "GA, every individual measured", "ga": {"population_size": 10, "generations": generations}, "seed": 1})
    run_robot_until_idle(url, token, "sim-maze", outbox)
    surrogate = op.create_run({"name": "GA with the LWR surrogate", "ga": {"population_size": 10, "generations": generations}, "seed": 1,
                               "surrogate": {"enabled": True}})
    run_robot_until_idle(url, token, "sim-maze", outbox)
    return surrogate["id"], plain["id"]


def cmaes_run(op: OperatorClient, url: str, outbox: Path, quick: bool) -> int:
    token = op.register_robot("sim-function-1", "function-nd", "simulated")["token"]
    run = op.create_run({"name": "CMA-ES on the sphere", "optimizer": "cmaes", "robot_kind": "function-nd",
                         "kind_options": {"function": "sphere", "dimension": 3}, "cmaes": {"popsize": 6, "max_generations": 12 if quick else 40}, "seed": 2})
    run_robot_until_idle(url, token, "sim-function", outbox)
    return run["id"]


def shoot(browser: Browser, url: str, ready: str, path: Path, full_page: bool = True) -> None:
    browser.open("about:blank")  # a new page load: the last view's chart is not mistaken for this one's
    browser.open(url)
    browser.wait_for(f"!!document.querySelector({ready!r})", timeout=30, what=ready)
    time.sleep(0.3)  # the last refresh's layout settles
    browser.screenshot(path, full_page=full_page)
    print(f"wrote {path} ({path.stat().st_size} bytes)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    parser.add_argument("--only", default=",".join(VIEWS), help=f"comma-separated, of: {', '.join(VIEWS)}")
    parser.add_argument("--quick", action="store_true", help="short runs: a check that every view renders, not the README's pictures")
    args = parser.parse_args(argv)
    wanted = [v.strip() for v in args.only.split(",") if v.strip()]
    unknown = sorted(set(wanted) - set(VIEWS))
    if unknown:
        parser.error(f"unknown view(s) {', '.join(unknown)}; choose from {', '.join(VIEWS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(database_url=f"sqlite:///{tmp}/evohil.db", operator_token=OPERATOR_TOKEN, reap_interval_seconds=3600.0)
        with LiveServer(settings) as server, Browser(width=1400, height=900) as browser:
            op = OperatorClient(server.url, OPERATOR_TOKEN)
            page = f"{server.url}/#token={OPERATOR_TOKEN}&"
            if set(wanted) & {"overview", "individuals", "compare", "surrogate", "events", "robot"}:
                surrogate, plain = rcx_runs(op, server.url, Path(tmp) / "outbox", args.quick)
                last = op.run(surrogate)["generation"] + 1
                shots = {
                    # (the fragment, what shows it is ready, the file; the long tables as one window, not every row)
                    "overview": (f"run={surrogate}", "#fitness-chart", "dashboard.png"),
                    "individuals": (f"run={surrogate}&view=individuals&gen={last}", "#genealogy", "dashboard-individuals.png"),
                    "compare": (f"run={surrogate}&view=compare&compare={plain},{surrogate}", "#compare-chart polyline", "dashboard-compare.png"),
                    "surrogate": (f"run={surrogate}&view=surrogate", "#surrogate-scatter", "dashboard-surrogate.png"),
                    "events": (f"run={surrogate}&view=events", "#events", "dashboard-events.png"),
                    "robot": ("robot=sim-maze-1", "#robot-info", "dashboard-robot.png"),
                }
                for view in wanted:
                    if view in shots:
                        fragment, ready, name = shots[view]
                        shoot(browser, page + fragment, ready, args.out / name, full_page=view not in ("events", "robot"))
            if "cmaes" in wanted:
                shoot(browser, page + f"run={cmaes_run(op, server.url, Path(tmp) / 'outbox-cmaes', args.quick)}", "#fitness-chart", args.out / "dashboard-cmaes.png")
            op.close()
    if "biped" in wanted:
        from test_fsm_dashboard import screenshot

        screenshot(args.out / "dashboard-biped.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
