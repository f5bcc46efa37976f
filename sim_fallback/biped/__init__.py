"""Simulated five-link planar biped in MuJoCo (seed biped-fsm-evolution.txt, sections 2, 3.3, 4.1-4.2).

    from sim_fallback.biped import simulate_trial
    result = simulate_trial("biped-walk", genome, 6.0)      # an FSM genome of robot_kinds.biped
    result.fitness, result.raw, result.replay

model.py holds the MJCF (anthropometry, joints, motors, contact); trial.py
the trial (stance, controller, torque limits, energy, falls, pushes).
"""

from .model import biped_mjcf, biped_model
from .trial import BipedBody, BipedTrialResult, TrialInterrupted, simulate_trial

__all__ = ["BipedBody", "BipedTrialResult", "TrialInterrupted", "biped_mjcf", "biped_model", "simulate_trial"]
