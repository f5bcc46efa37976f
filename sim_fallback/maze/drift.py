"""Robots that drift: per-robot wheel speed and a battery that sags with use.

Real RCX robots are not all alike, and their batteries sag over a session:
the same controller counts fewer rotations on a slow robot or a tired
battery.  This model stands in for that in tests and benchmarks:

    speed(k) = wheel_speed * (1 - battery_sag * (k mod battery_trials) / battery_trials)

where k is the number of trials the robot has run; every ``battery_trials``
trials the battery is swapped and the speed is back to ``wheel_speed``.
The speed multiplies the motors (``simulate_trial(motor_scale=...)``), so a
stuck controller still counts 0 and a wall-follower counts roughly in
proportion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .sim import simulate_trial


@dataclass
class DriftingRobot:
    wheel_speed: float = 1.0
    battery_sag: float = 0.0  # fraction of speed lost by the end of a battery
    battery_trials: int = 100  # trials per battery; then a fresh one
    trials_run: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not 0.2 <= self.wheel_speed <= 2.0:
            raise ValueError("wheel_speed must be in [0.2, 2]")
        if not 0.0 <= self.battery_sag <= 0.8:
            raise ValueError("battery_sag must be in [0, 0.8]")
        if self.battery_trials < 1:
            raise ValueError("battery_trials must be at least 1")

    @property
    def speed(self) -> float:
        """The motor scale of the next trial."""
        used = (self.trials_run % self.battery_trials) / self.battery_trials
        return self.wheel_speed * (1.0 - self.battery_sag * used)

    def measure(self, genome: str, seed: int, duration_s: float = 50.0, **kwargs) -> int:
        """Run one trial on this robot; the rotation count."""
        scale = self.speed
        self.trials_run += 1
        return simulate_trial(genome, seed=seed, duration_s=duration_s, motor_scale=scale, **kwargs).rotation_count
