"""Simulated AsGuard-like hybrid leg-wheel rover in MuJoCo (seed asguard-hybrid-leg-wheel-gaits-cmaes.txt, 2.1.3-2.2.4).

    from sim_fallback.asguard import simulate_trial, RoverSimulation, RoverSettings
    trial = simulate_trial(gait)            # a 10 s trial of a robot_kinds.asguard_gait.Gait
    trial.distance_m, trial.imu_deviation_mm

model.py holds the MJCF (dimensions, masses, motors, contact); rover.py the
trial (landing, gait controller, simulated IMU, ground truth).
"""

from .model import rover_mjcf, rover_model
from .rover import RoverSettings, RoverSimulation, RoverTrial, StepSchedule, simulate_trial

__all__ = ["RoverSettings", "RoverSimulation", "RoverTrial", "StepSchedule", "rover_mjcf", "rover_model", "simulate_trial"]
