"""A reduced reproduction of the AsGuard seed's Table 3.1 and Fig. 3.8 on our MuJoCo rover.

The seed (section 2.2.4) evolves only the three relative phases with CMA-ES,
omega/phi fixed at mode_c or mode_n (Table 2.1), omega_max from a target
Froude number (eq. 2.8), fitness the vertical COM deviation of eq. 2.5,
minimised.  Here: both modes, ``--froude`` numbers (default four of Table
2.2's eight), ``--evolutions`` per scenario (default 5; the seed ran 50),
each evolution our ``cmaes`` optimizer (evolution/cmaes.py, the
seed's sigma0 0.5 and tolerances 5e-3) on the ``asguard-gait`` kind's
vertical experiment, capped at ``--max-generations`` (the seed's cap was
500; its evolutions stopped after 50-250).  The fitness an evolution
minimises is the ground-truth COM deviation of the model, as the seed's
simulation had it; the IMU's estimate of the same trial is reported beside
it.

For each scenario: Fr_res and u from the distance the best gait travelled,
fit_best / mean / sd over the evolutions' final bests, and the classic
gaits pronk (all wheels aligned) and trot (diagonal pairs half a step
apart) measured the same way.  For continuous mode at the lowest Froude
number: the COM amplitude (half of peak-to-peak after the first second) of
pronk, trot and the best evolved gait, and their COM height over time (the
seed's Fig. 3.8), plotted with ``--plot``.

    python bench/asguard_gaits.py --json out/asguard_gaits.json --plot docs/asguard_gaits.png
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json  # noqa: E402

from robot_kinds.asguard_gait import GRAVITY, KIND, LEG_LENGTH_M, PRONK, SEED_FROUDE_NUMBERS, TROT  # noqa: E402
from robot_kinds.asguard_imu import SETTLE_SECONDS  # noqa: E402
from evolution.cmaes import CMAES, CMAESConfig  # noqa: E402
from evolution.optimizer import Evaluation  # noqa: E402

TRIAL_SECONDS = 10.0
# Seed Table 3.1 (mode, Fr_set) -> (Fr_res, u, fit_best, fit_mean, s_fit), for the comparison columns.
SEED_TABLE_3_1 = {
    ("c", 0.08): (0.080, 0.387, 0.545, 0.558, 0.015), ("c", 0.24): (0.236, 0.663, 0.623, 0.640, 0.021),
    ("c", 0.40): (0.376, 0.837, 0.697, 0.728, 0.033), ("c", 0.56): (0.509, 0.974, 0.803, 0.846, 0.050),
    ("c", 0.80): (0.685, 1.130, 0.870, 0.955, 0.052), ("c", 1.20): (1.009, 1.371, 1.064, 1.177, 0.048),
    ("c", 1.60): (1.376, 1.601, 1.426, 1.621, 0.123), ("c", 2.00): (1.661, 1.759, 1.809, 1.943, 0.076),
    ("n", 0.08): (0.071, 0.363, 0.357, 0.365, 0.010), ("n", 0.24): (0.203, 0.615, 0.445, 0.456, 0.016),
    ("n", 0.40): (0.321, 0.773, 0.507, 0.532, 0.048), ("n", 0.56): (0.416, 0.880, 0.605, 0.632, 0.025),
    ("n", 0.80): (0.527, 0.991, 0.709, 0.764, 0.056), ("n", 1.20): (0.684, 1.129, 0.768, 0.882, 0.074),
    ("n", 1.60): (0.909, 1.302, 1.035, 1.133, 0.086), ("n", 2.00): (1.166, 1.472, 1.217, 1.366, 0.121),
}


def options_for(mode: str, froude: float) -> dict:
    return KIND.parse_options({"experiment": "vertical", "mode": mode, "froude": froude})


def trial(phases, options: dict, record: bool = False):
    from sim_fallback.asguard.rover import simulate_trial

    return simulate_trial(KIND.gait(list(phases), options), seconds=TRIAL_SECONDS, record=record)


def evolve(job: tuple[str, float, int, int]) -> dict:
    """One CMA-ES evolution of the three phases; its best gait and how it got there."""
    mode, froude, seed, max_generations = job
    options = options_for(mode, froude)
    settings = CMAESConfig(sigma0=0.5, tolfun=5e-3, tolx=5e-3, max_generations=max_generations)
    es = CMAES(settings, KIND.genome_space(options), KIND.direction(options), seed)
    best = (math.inf, None, None)
    trials = 0
    started = time.perf_counter()
    while es.stop() is None:
        batch = es.ask(64)
        results = []
        for candidate in batch:
            outcome = trial(candidate.genome, options)
            trials += 1
            results.append(Evaluation(candidate.number, outcome.com_deviation_mm))
            if outcome.com_deviation_mm < best[0]:
                best = (outcome.com_deviation_mm, candidate.genome, outcome)
        es.tell(results)
    fitness, phases, outcome = best
    return {"mode": mode, "froude": froude, "seed": seed, "fit": fitness, "phases": [round(p, 4) for p in phases],
            "distance_m": outcome.distance_m, "imu_deviation_mm": outcome.imu_deviation_mm, "trials": trials,
            "generations": es.generation, "stop": str(es.stop()), "wall_s": round(time.perf_counter() - started, 1)}


def classic(job: tuple[str, float, str]) -> dict:
    mode, froude, name = job
    outcome = trial({"pronk": PRONK, "trot": TROT}[name], options_for(mode, froude))
    return {"mode": mode, "froude": froude, "gait": name, "fit": outcome.com_deviation_mm, "imu_deviation_mm": outcome.imu_deviation_mm,
            "distance_m": outcome.distance_m}


def froude_of(distance_m: float) -> float:
    """Fr = u^2 / (g h) (seed eq. 1.1) from the speed a 10 s trial achieved."""
    u = distance_m / TRIAL_SECONDS
    return u * u / (GRAVITY * LEG_LENGTH_M)


def table_rows(evolutions: list[dict], classics: list[dict]) -> list[dict]:
    rows = []
    for mode in ("c", "n"):
        for froude in sorted({e["froude"] for e in evolutions}):
            runs = [e for e in evolutions if e["mode"] == mode and e["froude"] == froude]
            if not runs:
                continue
            fits = [r["fit"] for r in runs]
            best = min(runs, key=lambda r: r["fit"])
            u = statistics.mean(r["distance_m"] for r in runs) / TRIAL_SECONDS
            gait = {c["gait"]: c for c in classics if c["mode"] == mode and c["froude"] == froude}
            seed = SEED_TABLE_3_1.get((mode, froude))
            rows.append({
                "mode": mode, "fr_set": froude,
                "fr_res": round(statistics.mean(froude_of(r["distance_m"]) for r in runs), 3),
                "u": round(u, 3),
                "fit_best": round(best["fit"], 3), "fit_mean": round(statistics.mean(fits), 3),
                "fit_sd": round(statistics.stdev(fits), 3) if len(fits) > 1 else 0.0,
                "fit_imu_mean": round(statistics.mean(r["imu_deviation_mm"] for r in runs), 3),
                "pronk": round(gait["pronk"]["fit"], 3), "trot": round(gait["trot"]["fit"], 3),
                "best_phases": best["phases"],
                "evolutions": len(runs), "median_trials": statistics.median(r["trials"] for r in runs),
                "seed_fr_res": seed[0] if seed else None, "seed_u": seed[1] if seed else None,
                "seed_fit_best": seed[2] if seed else None, "seed_fit_mean": seed[3] if seed else None,
            })
    return rows


def amplitude_mm(heights: list[tuple[float, float]]) -> float:
    kept = [z for t, z in heights if t >= SETTLE_SECONDS]
    return 1000.0 * (max(kept) - min(kept)) / 2


def fig_3_8(evolutions: list[dict], froude: float) -> tuple[dict, dict]:
    """COM amplitude and height traces of pronk, trot and the best evolved gait, continuous mode."""
    options = options_for("c", froude)
    best = min((e for e in evolutions if e["mode"] == "c" and e["froude"] == froude), key=lambda e: e["fit"])
    amplitudes, traces = {}, {}
    for name, phases in (("pronk", PRONK), ("trot", TROT), ("evolved", best["phases"])):
        outcome = trial(phases, options, record=True)
        amplitudes[name] = round(amplitude_mm(outcome.com_heights), 3)
        traces[name] = [(round(t, 3), round(z, 6)) for t, z in outcome.com_heights]
    return amplitudes, traces


def plot(figures: dict, traces: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2))
    for name, trace in traces.items():
        t = [p[0] for p in trace if 2.0 <= p[0] <= 5.0]
        z = [1000 * p[1] for p in trace if 2.0 <= p[0] <= 5.0]
        mean = sum(z) / len(z)
        left.plot(t, [v - mean for v in z], label=f"{name} ({figures['com_amplitude_mm'][name]:.1f} mm)")
    left.set_xlabel("time (s)")
    left.set_ylabel("COM height - mean (mm)")
    left.set_title(f"COM height, mode_c, Fr {figures['amplitude_froude']} (cf. seed Fig. 3.8)")
    left.legend()
    for mode, style in (("c", "-"), ("n", "--")):
        rows = [r for r in figures["table"] if r["mode"] == mode]
        fr = [r["fr_res"] for r in rows]
        right.plot(fr, [r["fit_mean"] for r in rows], "o" + style, label=f"evolved mode_{mode}")
        right.plot(fr, [r["trot"] for r in rows], "s" + style, alpha=0.6, label=f"trot mode_{mode}")
        right.plot(fr, [r["pronk"] for r in rows], "^" + style, alpha=0.6, label=f"pronk mode_{mode}")
        seed_rows = [r for r in rows if r["seed_fit_mean"] is not None]
        right.plot([r["seed_fr_res"] for r in seed_rows], [r["seed_fit_mean"] for r in seed_rows], "x:", color="grey",
                   label=f"seed Table 3.1 mode_{mode}" if mode == "c" else None)
    right.set_yscale("log")
    right.set_xlabel("achieved Froude number")
    right.set_ylabel("vertical deviation, eq. 2.5 (mm)")
    right.set_title("evolved vs classic gaits (cf. seed Fig. 3.3 / Table 3.1)")
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--plot", help="write a PNG of Fig. 3.8 and the fitness over Froude number here")
    parser.add_argument("--froude", type=float, nargs="+", default=[SEED_FROUDE_NUMBERS[i] for i in (0, 2, 4, 6)])
    parser.add_argument("--evolutions", type=int, default=5)
    parser.add_argument("--max-generations", type=int, default=40)
    args = parser.parse_args()

    started = time.perf_counter()
    jobs = [(mode, fr, seed, args.max_generations) for mode in ("c", "n") for fr in args.froude for seed in range(1, args.evolutions + 1)]
    with multiprocessing.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
        classics = pool.map(classic, [(mode, fr, g) for mode in ("c", "n") for fr in args.froude for g in ("pronk", "trot")])
        evolutions = []
        for done, result in enumerate(pool.imap_unordered(evolve, jobs), 1):
            evolutions.append(result)
            print(f"[{done}/{len(jobs)}] mode_{result['mode']} Fr {result['froude']} seed {result['seed']}: "
                  f"{result['fit']:.3f} mm after {result['trials']} trials ({result['stop']})", flush=True)
    lowest = min(args.froude)
    amplitudes, traces = fig_3_8(evolutions, lowest)
    figures = {
        "benchmark": "asguard_gaits",
        "command": "python bench/asguard_gaits.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "evolutions_per_scenario": args.evolutions,
        "max_generations": args.max_generations,
        "trial_seconds": TRIAL_SECONDS,
        "amplitude_froude": lowest,
        "com_amplitude_mm": amplitudes,
        "table": table_rows(evolutions, classics),
        "wall_s": round(time.perf_counter() - started, 1),
        "evolutions": sorted(evolutions, key=lambda e: (e["mode"], e["froude"], e["seed"])),
    }
    write_json(args.json, figures)
    if args.plot:
        plot(figures, traces, args.plot)
    print("COM amplitude (mm), mode_c, Fr", lowest, amplitudes)
    for row in figures["table"]:
        print(f"mode_{row['mode']} Fr {row['fr_set']:.2f}: res {row['fr_res']:.3f}  evolved best {row['fit_best']:.3f} mean {row['fit_mean']:.3f}"
              f" ± {row['fit_sd']:.3f}  trot {row['trot']:.3f}  pronk {row['pronk']:.3f}  (seed mean {row['seed_fit_mean']})")


if __name__ == "__main__":
    main()
