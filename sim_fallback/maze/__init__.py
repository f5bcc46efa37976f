"""Simulated tactile LEGO RCX wall follower in the seed's hexagonal maze.

    from sim_fallback.maze import MazeWorld, simulate_trial, MazeTrialResult, HAND_DESIGNED_GENOME
    result = simulate_trial(genome, seed)          # 50 s in the seed's maze
    result.rotation_count                          # the fitness

See world.py (geometry), robot.py (body, sensors, drive) and sim.py (control
loop, speed-ups, trial randomness) for the modelling choices.
"""

from .controllers import ALL_FORWARD_GENOME, ALL_REVERSE_GENOME, HAND_DESIGNED_GENOME, uniform_genome
from .sim import MazeTrialResult, check_start_pose, mean_rotation_count, perceive, random_start_pose, WalkPlan, random_walk, run_controller, simulate_trial, trial_conditions
from .world import MazeWorld, default_maze

__all__ = [
    "ALL_FORWARD_GENOME",
    "ALL_REVERSE_GENOME",
    "HAND_DESIGNED_GENOME",
    "MazeTrialResult",
    "MazeWorld",
    "WalkPlan",
    "default_maze",
    "mean_rotation_count",
    "perceive",
    "random_start_pose",
    "check_start_pose",
    "random_walk",
    "run_controller",
    "simulate_trial",
    "trial_conditions",
    "uniform_genome",
]
