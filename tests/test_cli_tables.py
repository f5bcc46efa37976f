"""The CLI's tables and help (issue 28): one reported best everywhere, units and precision, kinds and backends, help for every option."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from evohil.report import fitness_unit, format_fitness, format_generation_table, reported_best_value
from test_cli import evohil
from test_robot_daemon import make_daemon


def test_a_fitness_is_written_to_four_significant_digits_with_its_unit():
    assert format_fitness(-0.0015351969484902212) == "-0.001535"
    assert format_fitness(579.4321, "counts") == "579.4 counts"
    assert format_fitness(14.2349, "m") == "14.23 m"
    assert format_fitness(-0.0) == "0" and format_fitness(None) == "-"
    assert format_fitness(12345.6, "counts") == "12346 counts"  # whole, not 1.235e+04
    assert format_fitness(8.65e-09) == "8.65e-09"


def test_each_kind_has_its_fitness_unit():
    assert fitness_unit("rcx-wallfollower") == "counts"
    assert fitness_unit("biped-walk") == "m"
    assert fitness_unit("asguard-gait", {"experiment": "distance"}) == "m"
    assert fitness_unit("asguard-gait", {"experiment": "vertical"}) == "mm"
    assert fitness_unit("function-nd") == ""


def test_a_biped_generation_table_keeps_its_decimals_and_names_its_unit():
    """`max 1 mean 0.4 min -0` was what the biped's 1.2 m, 0.41 m and -0.004 m became."""
    table = format_generation_table([{"generation": 0, "max": 1.234, "mean": 0.4125, "min": -0.0042, "real_trials": 4}], "maximize", "m")
    header, row = table.splitlines()
    assert "real fitness (m)" in header
    assert row.split()[:4] == ["1", "1.234", "0.4125", "-0.0042"]


def _runs_of_each_basis(live_server, tmp_path) -> tuple[OperatorClient, dict, dict]:
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    token = op.register_robot("sim-1", "rcx-wallfollower", "simulated")["token"]
    by_trial = op.create_run({"name": "noise off", "ga": {"population_size": 4, "generations": 2}, "seed": 3, "noise": "off"})
    by_estimate = op.create_run({"name": "by estimate", "ga": {"population_size": 4, "generations": 2}, "seed": 4, "noise": "estimate"})
    make_daemon(live_server.url, token, tmp_path / "outbox").run(exit_when_idle=True)
    return op, op.run(by_trial["id"]), op.run(by_estimate["id"])


def test_run_list_has_a_header_aligned_columns_and_the_reported_best_of_run_show(live_server, tmp_path):
    op, by_trial, by_estimate = _runs_of_each_basis(live_server, tmp_path)
    assert by_trial["best_basis"] == "single-trial" and by_estimate["best_basis"] == "estimate"
    listed = evohil("run", "list", "--server", live_server.url)
    assert listed.returncode == 0, listed.stderr
    header, rule, *rows = listed.stdout.rstrip("\n").splitlines()
    assert header.split()[:4] == ["id", "state", "kind", "optimizer"] and "reported best" in header and set(rule) <= {"-", " "}
    assert len(rows) == 2 and "None" not in listed.stdout
    # Right-aligned: every row's reported best ends where its header does.
    end = header.index("reported best") + len("reported best")
    for run, row in zip((by_trial, by_estimate), rows):
        shown = reported_best_value(run)
        assert row[end - len(shown) : end] == shown, (row, shown)
    assert reported_best_value(by_trial) == f"{format_fitness(by_trial['best']['fitness'])} counts"
    trials = by_estimate["best"]["trials"]
    assert reported_best_value(by_estimate) == f"{format_fitness(by_estimate['best']['estimate'])} counts ({trials} trial{'s' if trials != 1 else ''})"
    # `run show` names the same best, the same way, with its unit.
    shown = evohil("run", "show", str(by_estimate["id"]), "--server", live_server.url).stdout
    assert f"estimate {format_fitness(by_estimate['best']['estimate'])}" in shown and "real fitness (counts)" in shown
    assert f"individual {by_estimate['best']['individual_id']} " in shown


def test_a_steady_state_run_counts_evaluations_not_generations(live_server):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    run = op.create_run({"robot_kind": "biped-walk", "optimizer": "steady-state", "steady_state": {"population_size": 2, "max_evaluations": 4}})
    listed = evohil("run", "list", "--server", live_server.url).stdout
    assert f"evaluation {op.run(run['id'])['individuals_bred']} of 4" in listed and "generation" not in listed
    shown = evohil("run", "show", str(run["id"]), "--server", live_server.url).stdout
    assert "at evaluation " in shown and "real fitness (m)" in shown


def test_kinds_and_backends_list_what_exists_without_a_server():
    env = {k: v for k, v in os.environ.items() if k != "EVOHIL_SERVER"}
    kinds = subprocess.run([sys.executable, "-m", "evohil", "kinds"], capture_output=True, text=True, env=env, timeout=60)
    assert kinds.returncode == 0, kinds.stderr
    assert "rcx-wallfollower: LEGO RCX" in kinds.stdout and "fitness: maximized, in counts" in kinds.stdout
    assert "fitness: minimized, no unit" in kinds.stdout and '{"function": "sphere", "dimension": 10}' in kinds.stdout
    assert "backends: rcx, sim-maze" in kinds.stdout
    vertical = evohil("kinds", "asguard-gait", "--kind-options", '{"experiment": "vertical"}')
    assert "fitness: minimized, in mm" in vertical.stdout and vertical.stdout.count(": ") > 1 and "rcx" not in vertical.stdout
    refused = evohil("kinds", "asguard-gait", "--kind-options", '{"experiment": "sideways"}')
    assert refused.returncode != 0 and "experiment must be 'distance' or 'vertical'" in refused.stderr and "Traceback" not in refused.stderr
    backends = evohil("backends")
    assert backends.returncode == 0, backends.stderr
    assert "sim-maze: simulator; runs rcx-wallfollower" in backends.stdout and "-o realtime_factor=... (float, default 0.0)" in backends.stdout
    assert "asguard-can: hardware; runs asguard-gait" in backends.stdout and "can_bitrate=... (int, default 500000)" in backends.stdout


def _actions(parser: argparse.ArgumentParser, path: str):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helped = {choice.dest for choice in action._choices_actions}
            for name, sub in action.choices.items():
                assert name in helped, f"{path} {name} has no help"
                yield from _actions(sub, f"{path} {name}")
        else:
            yield path, action


def test_every_option_of_every_subcommand_has_help_and_names_its_choices():
    from evohil.cli import build_parser
    from sim_fallback.asguard.cli import build_parser as asguard_parser
    from sim_fallback.rcx.cli import build_parser as rcx_parser

    walked = [*_actions(build_parser(), "evohil"), *_actions(rcx_parser(), "evohil sim rcx"), *_actions(asguard_parser(), "evohil sim asguard")]
    assert len(walked) > 100
    for path, action in walked:
        assert action.help, f"{path} {action.option_strings or action.dest} has no help"
        if action.choices and action.option_strings:
            assert "%(choices)s" in action.help or all(str(c) in action.help for c in action.choices), f"{path} {action.option_strings} lists no choices"
    kinds = {path: a for path, a in walked if "--kind" in a.option_strings}
    assert set(kinds["evohil robot register"].choices) >= {"rcx-wallfollower", "asguard-gait", "biped-walk", "function-nd"}
    backend = next(a for path, a in walked if path == "evohil robot run" and "--backend" in a.option_strings)
    assert set(backend.choices) == {"sim-maze", "sim-function", "rcx", "asguard-can", "sim-biped"}


def test_the_emulators_help_is_a_whole_sentence():
    for emulator in ("rcx", "asguard"):
        shown = evohil("sim", emulator, "--help").stdout
        description = shown.split("\n\n")[1].replace("\n", " ")
        assert description.rstrip().endswith((".", ":")), description
        assert "``" not in description


def test_the_server_without_a_token_says_so_first_and_alone(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "EVOHIL_OPERATOR_TOKEN"}
    started = subprocess.run(
        [sys.executable, "-m", "evohil", "server", "--database-url", f"sqlite:///{tmp_path}/x.db"], capture_output=True, text=True, env=env, timeout=60
    )
    assert started.returncode == 1 and started.stdout == ""
    assert started.stderr.strip() == "error: set EVOHIL_OPERATOR_TOKEN to the operator's bearer token before starting the server"
    assert not (tmp_path / "x.db").exists()
    upgraded = evohil("db", "upgrade", "--database-url", f"sqlite:///{tmp_path}/x.db")
    assert upgraded.returncode == 0 and "setup plugin" not in upgraded.stderr and "Running upgrade" in upgraded.stderr
    helped = evohil("server", "--help").stdout
    assert "EVOHIL_OPERATOR_TOKEN" in helped and "address to listen on" in helped and "TCP port" in helped


def test_a_server_url_ending_in_the_api_path_is_its_root_and_one_naming_an_api_page_is_refused(live_server):
    listed = evohil("run", "list", "--server", f"{live_server.url}/api/v1/")
    assert listed.returncode == 0 and listed.stdout.startswith("no runs yet"), listed.stderr
    refused = evohil("run", "list", "--server", f"{live_server.url}/api/v1/runs")
    assert refused.returncode == 1 and f"names a page of the API; give the server's own address, e.g. {live_server.url}" in refused.stderr


def test_a_daemon_whose_backend_cannot_run_its_robots_kind_says_where_to_find_one_that_can(live_server, tmp_path):
    token = OperatorClient(live_server.url, OPERATOR_TOKEN).register_robot("fn-1", "function-nd", "simulated")["token"]
    ran = evohil("robot", "run", "--server", live_server.url, "--token", token, "--backend", "sim-maze", "--exit-when-idle", "--outbox", str(tmp_path / "o"))
    assert ran.returncode == 2 and "which backend sim-maze cannot run (rcx-wallfollower); `evohil kinds function-nd` names the backends" in ran.stderr
    assert "backends: sim-function" in evohil("kinds", "function-nd").stdout
