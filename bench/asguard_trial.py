"""Time simulated 10 s trials of the MuJoCo AsGuard-like rover (sim_fallback.asguard).

    python bench/asguard_trial.py --json OUT.json [--rounds N]

Times rounds of 10 s trials of a few gaits (wall clock, time.perf_counter, and CPU time;
the landing before each trial included, model compilation not), and
tabulates what the model gives for the seed's comparisons (Fig. 3.8: COM
amplitude of pronk, trot and an evolved-like staggered gait at low speed;
section 3.1: distance at omega_max = 4 pi) and how the board's IMU estimate
compares with the ground truth.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import machine, percentile  # noqa: E402
from robot_kinds.asguard_gait import DISTANCE_OMEGA_MAX, MODES, PRONK, TROT, Gait, omega_max_for_froude  # noqa: E402
from robot_kinds.asguard_imu import SETTLE_SECONDS  # noqa: E402
from sim_fallback.asguard import RoverSettings, RoverTrial, rover_model, simulate_trial  # noqa: E402
from sim_fallback.asguard.rover import DROP_SETTLE_SECONDS  # noqa: E402

GOAL_SECONDS = 0.25
TRIAL_SECONDS = 10.0
LOW_FROUDE = 0.08  # Table 2.2's slowest scenario

# Seed 3.2.3's low-speed gaits W1-W3 (Phi_FR, Phi_HL, Phi_HR) and two more.
PHASES = {
    "pronk": PRONK,
    "trot": TROT,
    "staggered": (0.25, 0.5, 0.75),
    "W1": (0.3, 0.55, 0.75),
    "W2": (0.5, 0.25, 0.75),
    "W3": (0.7, 0.25, 0.45),
}


def low_speed_gait(phases: tuple[float, float, float], mode: str = "c", froude: float = LOW_FROUDE) -> Gait:
    return Gait((*MODES[mode], *phases), omega_max_for_froude(froude, mode))


def timed_gaits() -> dict[str, Gait]:
    return {
        "pronk_c_fr0.08": low_speed_gait(PRONK),
        "trot_c_fr0.08": low_speed_gait(TROT),
        "staggered_c_fr0.08": low_speed_gait(PHASES["staggered"]),
        "all_ones_4pi": Gait((1.0,) * 7, DISTANCE_OMEGA_MAX),
    }


def com_amplitudes_mm(trial: RoverTrial) -> tuple[float, float]:
    """Half the peak-to-peak COM height after settling, and the same between the 1st and 99th percentiles."""
    heights = [z for t, z in trial.com_heights if t >= SETTLE_SECONDS]
    return 500.0 * (max(heights) - min(heights)), 500.0 * (percentile(heights, 0.99) - percentile(heights, 0.01))


def trial_row(trial: RoverTrial) -> dict:
    amplitude, amplitude_1_99 = com_amplitudes_mm(trial)
    return {
        "distance_m": round(trial.distance_m, 3),
        "com_amplitude_mm": round(amplitude, 2),
        "com_amplitude_p1_p99_mm": round(amplitude_1_99, 2),
        "com_deviation_mm": round(trial.com_deviation_mm, 3),
        "imu_point_deviation_mm": round(trial.imu_point_deviation_mm, 3),
        "imu_deviation_mm": round(trial.imu_deviation_mm, 3),
        "imu_error_vs_point_pct": round(100.0 * (trial.imu_deviation_mm / trial.imu_point_deviation_mm - 1.0), 1),
        "imu_error_vs_com_pct": round(100.0 * (trial.imu_deviation_mm / trial.com_deviation_mm - 1.0), 1),
        "fallen": trial.fallen,
    }


def time_trials(rounds: int) -> dict:
    gaits = timed_gaits()
    rover_model()  # compile outside the timing, as a long-running process does once
    wall: list[float] = []
    cpu: list[float] = []
    per_gait: dict[str, list[float]] = {name: [] for name in gaits}
    for _ in range(rounds):
        for name, gait in gaits.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            simulate_trial(gait, TRIAL_SECONDS)
            elapsed = time.perf_counter() - start
            cpu.append(time.process_time() - start_cpu)
            wall.append(elapsed)
            per_gait[name].append(elapsed)
    steps = round((TRIAL_SECONDS + DROP_SETTLE_SECONDS) / RoverSettings().timestep)
    median = statistics.median(wall)
    return {
        "trials_timed": len(wall),
        "trial_seconds_median": round(median, 4),
        "trial_seconds_min": round(min(wall), 4),
        "trial_seconds_max": round(max(wall), 4),
        "trial_seconds_p90": round(percentile(wall, 0.9), 4),
        # CPU seconds too: other processes on a shared machine inflate the wall clock, not this
        "trial_cpu_seconds_median": round(statistics.median(cpu), 4),
        "trial_seconds_median_by_gait": {name: round(statistics.median(times), 4) for name, times in per_gait.items()},
        "steps_per_trial": steps,
        "steps_per_second_median": round(steps / median),
        "realtime_factor_median": round(TRIAL_SECONDS / median, 1),
        "meets_goal": median <= GOAL_SECONDS,
    }


def amplitude_table() -> dict:
    """Seed Fig. 3.8 / section 3.1 comparisons: what this model gives (not tuned to the seed)."""
    return {name: trial_row(simulate_trial(gait, TRIAL_SECONDS, record=True)) for name, gait in timed_gaits().items()}


IMU_SCENARIOS = (("c", LOW_FROUDE), ("n", LOW_FROUDE), ("c", 0.56), ("n", 0.56), ("c", 1.2), ("c", 2.0))
HIGH_FROUDE = 1.0  # above this the gaits hop below the contact frequency, where the chain's high-passes cut


def imu_error_table() -> dict:
    """The board's estimate against the ground truth over the seed's gaits, both modes, low and high speeds."""
    rows = {}
    for mode, froude in IMU_SCENARIOS:
        for name, phases in PHASES.items():
            gait = low_speed_gait(phases, mode, froude)
            trial = simulate_trial(gait, TRIAL_SECONDS, record=True)
            # The same gait with the IMU mid main body instead of at the robot's COM (model.IMU_MOUNTS).
            elsewhere = simulate_trial(gait, TRIAL_SECONDS, settings=RoverSettings(imu_mount="main_centre"))
            rows[f"{name}_{mode}_fr{froude}"] = {
                "froude": froude, **trial_row(trial),
                "main_centre_imu_error_vs_com_pct": round(100.0 * (elsewhere.imu_deviation_mm / elsewhere.com_deviation_mm - 1.0), 1),
            }
    return rows


def error_range(rows: dict, key: str) -> list[float]:
    values = [row[key] for row in rows.values()]
    return [min(values), max(values)]


def run(rounds: int) -> dict:
    timing = time_trials(rounds)
    table = amplitude_table()
    imu = imu_error_table()
    low_speed = {k: row for k, row in imu.items() if row["froude"] <= HIGH_FROUDE}
    high_speed = {k: row for k, row in imu.items() if row["froude"] > HIGH_FROUDE}
    return {
        "goal_seconds": GOAL_SECONDS,
        "trial_seconds": TRIAL_SECONDS,
        "timestep": RoverSettings().timestep,
        **timing,
        "amplitude_table": table,
        "imu_error_table": imu,
        "imu_error_vs_point_pct_range": error_range(low_speed, "imu_error_vs_point_pct"),
        "imu_error_vs_point_pct_range_high_froude": error_range(high_speed, "imu_error_vs_point_pct"),
        "imu_error_vs_com_pct_range": error_range(low_speed, "imu_error_vs_com_pct"),
        "imu_error_vs_com_pct_range_high_froude": error_range(high_speed, "imu_error_vs_com_pct"),
        "main_centre_imu_error_vs_com_pct_range": error_range(imu, "main_centre_imu_error_vs_com_pct"),
        "machine": machine(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    parser.add_argument("--rounds", type=int, default=3, help="rounds over the 4 timed gaits (default 3: 12 trials)")
    args = parser.parse_args(argv)
    report = run(args.rounds)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"{report['trials_timed']} trials of {TRIAL_SECONDS:.0f} s: median {report['trial_seconds_median']:.3f} s wall "
        f"(min {report['trial_seconds_min']:.3f}, max {report['trial_seconds_max']:.3f}; goal {GOAL_SECONDS} s), "
        f"{report['steps_per_second_median']} steps/s, {report['realtime_factor_median']}x real time; "
        f"CPU median {report['trial_cpu_seconds_median']:.3f} s"
    )
    for name, row in report["amplitude_table"].items():
        print(
            f"  {name:20s} COM amplitude {row['com_amplitude_mm']:6.2f} mm (p1-p99 {row['com_amplitude_p1_p99_mm']:6.2f}), "
            f"eq. 2.5 {row['com_deviation_mm']:6.2f} mm, distance {row['distance_m']:6.2f} m"
        )
    low, high = report["imu_error_vs_point_pct_range"]
    print(f"IMU estimate vs IMU-point truth, Fr <= {HIGH_FROUDE}: {low:+.1f} % to {high:+.1f} %")
    low, high = report["imu_error_vs_point_pct_range_high_froude"]
    print(f"IMU estimate vs IMU-point truth, Fr > {HIGH_FROUDE}: {low:+.1f} % to {high:+.1f} %")
    low, high = report["imu_error_vs_com_pct_range"]
    print(f"IMU estimate vs whole-robot COM truth, Fr <= {HIGH_FROUDE}: {low:+.1f} % to {high:+.1f} %")
    low, high = report["main_centre_imu_error_vs_com_pct_range"]
    print(f"... with the IMU mid main body instead: {low:+.1f} % to {high:+.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
