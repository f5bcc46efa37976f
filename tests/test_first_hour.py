"""Issue 28, the first hour's second pass: what a new user tripped on, pinned against the real server and daemon."""

from __future__ import annotations

import logging
import threading
import time

from conftest import LiveServer
from robot_clients.backend import TrialSpec
from robot_clients.daemon import RobotDaemon, TrialProgressDisplay
from robot_clients.backends import create_backend
from robot_clients.outbox import Outbox
from robot_clients.server_client import ServerClient
from test_robot_daemon import make_daemon, operator


def paced_daemon(url: str, token: str, outbox_dir) -> RobotDaemon:
    """A sim-maze daemon whose idle waits really wait (briefly): it polls a barrier as a real one does, not in a busy loop."""
    daemon = RobotDaemon(
        ServerClient(url, token, timeout=5),
        create_backend("sim-maze", {}),
        Outbox(outbox_dir),
        idle_poll_seconds=0.05,
        display=TrialProgressDisplay(use_bar=False),
        sleep=lambda seconds: time.sleep(min(seconds, 0.05)) or False,
    )
    return daemon


def test_exit_when_idle_waits_out_a_generation_barrier_and_says_why_it_stops(live_server, tmp_path, caplog):
    op = operator(live_server.url)
    held_token = op.register_robot("sim-held", "rcx-wallfollower", "simulated")["token"]
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    run = op.create_run({"ga": {"population_size": 4, "generations": 2}, "seed": 1, "noise": "off"})
    held_robot = ServerClient(live_server.url, held_token)
    held = held_robot.lease()  # another robot's trial, in flight: the first generation cannot be told without it

    daemon = paced_daemon(live_server.url, token, tmp_path / "outbox")
    finished = threading.Event()
    stats = []
    caplog.set_level(logging.INFO, logger="evohil.robot")
    worker = threading.Thread(target=lambda: (stats.append(daemon.run(exit_when_idle=True)), finished.set()), daemon=True)
    worker.start()
    deadline = time.monotonic() + 20
    while daemon.stats.trials_run < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert daemon.stats.trials_run == 3  # the rest of the first generation
    assert not finished.wait(1.0), "the daemon quit at the generation barrier while the run was still running"

    held_robot.post_result(held["lease_id"], {"fitness": 1.0, "raw": {}})
    assert finished.wait(30), "the daemon did not stop once the run had ended"
    worker.join(5)
    assert stats[0].trials_run == 7  # the second generation was all its own
    assert op.run(run["id"])["state"] == "completed"
    assert "nothing left for this robot" in stats[0].stopped_because
    assert caplog.records[-1].getMessage() == f"stopping: {stats[0].stopped_because}"


def test_a_robot_at_a_generation_barrier_is_told_to_ask_again_and_an_idle_one_is_not(live_server):
    op = operator(live_server.url)
    held_token = op.register_robot("sim-held", "rcx-wallfollower", "simulated")["token"]
    waiting_token = op.register_robot("sim-waiting", "rcx-wallfollower", "simulated")["token"]
    other_kind = op.register_robot("fn-1", "function-nd", "simulated")["token"]
    op.create_run({"ga": {"population_size": 2, "generations": 2}, "noise": "off"})
    held_robot, waiting_robot = ServerClient(live_server.url, held_token), ServerClient(live_server.url, waiting_token)
    held = held_robot.lease()
    own = waiting_robot.lease()
    waiting_robot.post_result(own["lease_id"], {"fitness": 2.0, "raw": {}})

    assert waiting_robot.lease() is None
    assert waiting_robot.retry_after_seconds == 2  # not idle: the held trial breeds the next generation
    other = ServerClient(live_server.url, other_kind)
    assert other.lease() is None and other.retry_after_seconds is None  # no run of its kind: idle

    held_robot.post_result(held["lease_id"], {"fitness": 1.0, "raw": {}})
    assert waiting_robot.lease() is not None  # the second generation


def test_max_trials_is_named_as_the_reason_the_daemon_stopped(live_server, tmp_path):
    op = operator(live_server.url)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    op.create_run({"ga": {"population_size": 4, "generations": 1}, "noise": "off"})
    stats = make_daemon(live_server.url, token, tmp_path / "outbox").run(max_trials=2)
    assert stats.trials_run == 2
    assert stats.stopped_because == "ran the 2 trial(s) asked for (--max-trials)"


def test_a_daemon_pointed_at_a_port_with_no_server_says_so_at_warning(tmp_path, caplog, settings):
    with LiveServer(settings) as server:
        url = server.url  # a port that was just free, and is closed again below
    caplog.set_level(logging.WARNING, logger="evohil.robot")
    daemon = make_daemon(url, "evr_" + "x" * 40, tmp_path / "outbox", stop_after_failed_posts=3)
    daemon.run()
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings and f"cannot reach the server at {url}" in warnings[0] and "is `evohil server` running there?" in warnings[0]


def test_each_trials_progress_starts_from_nothing_not_from_the_previous_trials_end(capsys):
    from robot_clients.backend import TrialSpec

    display = TrialProgressDisplay(use_bar=True)
    for trial_id in (1, 2):
        show = display.start(TrialSpec(trial_id=trial_id, lease_id=trial_id, robot_kind="rcx-wallfollower", genome=[], trial_seconds=10, trial_seed=0))
        for second in range(1, 11):
            show(float(second), {})
        display.finish()
    frames = [frame.strip() for frame in capsys.readouterr().err.split("\r") if frame.strip()]
    second_trial = [frame for frame in frames if frame.startswith("trial 2")]
    assert second_trial[0].endswith("0/10 s"), second_trial[0]


def test_the_can_backend_names_the_interface_and_channel_python_can_opened():
    from sim_fallback.asguard.board import BoardEmulator, BoardSettings
    from sim_fallback.asguard.slcan_device import SlcanDevice

    device = SlcanDevice.open_pty()
    emulator = BoardEmulator(device, BoardSettings()).start()
    robot = create_backend("asguard-can", {"can_interface": "slcan", "can_channel": device.channel})
    try:
        info = robot.connect()
    finally:
        robot.close()
        emulator.close()
        device.close()
    assert (info["can_interface"], info["can_channel"]) == ("slcan", device.channel)  # was 'unknown', slcan's channel_info


def test_the_demo_ends_with_a_verdict_in_rotation_counts_the_robot_time_and_one_reason(tmp_path):
    import re
    import subprocess
    import sys

    demo = subprocess.run(
        [sys.executable, "-m", "evohil", "demo", "--generations", "3", "--population", "4", "--robots", "1"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert demo.returncode == 0, demo.stderr[-2000:]
    out = demo.stdout
    assert "a budget of 12 real trials (4 x 3, the seed's robot time: 11 min on a real RCX)" in out  # 12 x (50 s + 5 s walk)
    assert "fitness: rotation counts in 50 s" in out.splitlines()[3]  # the unit comes first, not in the last block
    assert "the search gets 8 trials" in out and "the budget, not the generation count, is the stop rule" in out
    # One reason, in one vocabulary: the search's share of the budget, then the finale that spent the rest.
    assert re.search(r"why: search budget: \d+ of its 8 real trials used \(the 12-trial budget less the racing finale's share\)", out), out
    verdict = re.search(r"verdict: the evolved controller \(the reported best\) counts \d+ rotations on average over 20 fresh start poses, "
                        r"(better than|worse than|level with) the hand-designed wall-follower's 711", out)
    assert verdict, out[-1500:]
    assert re.search(r"\(the run's estimate, \d+ real trial\(s\)(; their mean -?\d+, 95 % interval -?\d+ to -?\d+)?\)", out), out[-1500:]
    assert re.search(r"robot time: these 12 trials would take 11 min on a real RCX \(50 s trial \+ 5 s random walk each\)", out)


def test_the_verdict_says_plainly_when_the_evolved_controller_is_worse_than_the_hand_designed_one():
    from evohil.demo import robot_time_text, verdict_text

    verdict = verdict_text(best_mean=520.0, hand_mean=710.5, initial_mean=245.6, initial_single=795.0, poses=20)
    assert "counts 520 rotations on average over 20 fresh start poses, worse than the hand-designed wall-follower's 710 (27% less)" in verdict
    assert "better than the random initial population's best, 246 (its single lucky trial: 795)" in verdict
    assert robot_time_text(200, {"trial_seconds": 50, "start_pose": {"policy": "random-walk", "walk_seconds": 5.0}}) == "3 h 03 min"
    assert robot_time_text(200, {"trial_seconds": 50, "start_pose": {"policy": "none"}}) == "2 h 47 min"


def test_the_demo_gives_the_reported_best_its_95_percent_interval_where_the_run_has_one():
    from evohil.demo import _interval_words

    assert _interval_words({"estimate": 468.0, "mean": 471.6, "interval_95": [409.6, 533.6]}) == "; their mean 472, 95 % interval 410 to 534"
    assert _interval_words({"estimate": 468.0, "mean": 471.6, "interval_95": None}) == ""  # one trial: no interval, rather than a made-up one


def test_the_readmes_rosenbrock_example_reaches_its_target_for_real(api):
    """The README's config and daemon line, as written: the sim-function backend with its options from the README's command.

    Slow (about 2 minutes: 3312 trials through the API), and worth it: this example once "reached" its target on noise.
    """
    import json
    import re
    from pathlib import Path

    readme = Path(__file__).resolve().parent.parent.joinpath("README.md").read_text()
    section = readme[readme.index("A CMA-ES run on the `function-nd` kind"):]
    config = json.loads(re.search(r"```json\n(.*?)```", section, re.S).group(1))
    command = re.search(r"evohil robot run --token evr_\.\.\. --backend sim-function(.*)", section).group(1)
    options = dict(option.split("=") for option in re.findall(r"-o (\S+)", command))
    backend = create_backend("sim-function", {key: float(value) for key, value in options.items()})
    token = api.register_robot("fn-1", "function-nd")
    run = api.create_run(**config)
    while (response := api.lease(token)).status_code == 200:
        lease = response.json()
        spec = TrialSpec(trial_id=lease["trial_id"], lease_id=lease["lease_id"], robot_kind=lease["robot_kind"], genome=lease["genome"],
                         trial_seconds=lease["trial_seconds"], trial_seed=lease["trial_seed"], kind_options=lease["kind_options"])
        outcome = backend.run_trial(spec, lambda *_: None, threading.Event())
        api.result(token, lease["lease_id"], outcome.fitness, outcome.raw)
    shown = api.run(run["id"])
    assert shown["end_reason"].startswith("target fitness 1e-06 reached"), shown["end_reason"]
    assert 0 <= shown["best"]["fitness"] <= 1e-6 and shown["best"]["stderr"] is None


def test_the_demo_gives_the_same_figures_for_the_same_seed(tmp_path):
    """One simulated robot (the default): the same seed gives the same figures, random-walk start poses and the default noise handling included."""
    import json
    import subprocess
    import sys

    figures = []
    for k in range(2):
        out = tmp_path / f"demo-{k}.json"
        demo = subprocess.run(
            [sys.executable, "-m", "evohil", "demo", "--generations", "3", "--population", "4", "--seed", "5", "--json", str(out)],
            capture_output=True, text=True, timeout=300, cwd=tmp_path,
        )
        assert demo.returncode == 0, demo.stderr[-2000:]
        figures.append({key: value for key, value in json.loads(out.read_text()).items() if key != "wall_seconds"})
    assert figures[0]["robots"] == 1 and figures[0]["start_pose"] == "random-walk" and figures[0]["real_trials"] == 12
    assert figures[0] == figures[1]
