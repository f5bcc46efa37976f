"""Vertical COM deviation (seed eq. 2.5) from an IMU's vertical acceleration, causally.

Part of the ``asguard-gait`` kind's definition: a board computes this on the
robot and returns it in TRIAL_RESULT; the daemon recomputes it from streamed
telemetry to cross-check; the board emulator feeds it a simulated IMU.  The
C twin is ``firmware/asguard/imu_deviation.c``; the two are held to the same
test vectors, so change both or neither.

Why this chain (facts in shared/reference/asguard-can.md): integrating the
acceleration twice drifts metres in 10 s, and zero-phase filtering has edge
effects.  What works is causal: high-pass -> integrate -> high-pass ->
integrate -> high-pass, each high-pass first order at CUTOFF_FRACTION of the
leg-contact frequency, which keeps the step-by-step bounce and removes bias
and drift.  The stages pass the contact frequency itself at 0.91 of its
amplitude (0.80 at the reference's 0.4), so the result is divided by the
chain's gain there.  0.25 rather than 0.4, measured on the MuJoCo rover
(bench/asguard_trial.py, 24 gaits): a trot bounces at twice the contact
frequency, where the correction is too large; at 0.4 the estimate was -13 %
to +20 % of the true deviation, at 0.25 -11 % to +9 % (up to +14 % with a
0.05 m/s^2 accelerometer bias).  Lower still, a bias leaks through as a
slow drift (+68 % at 0.15).

**Where it holds.**  Up to Froude numbers of about 1.  Above that the
rover hops at a fraction of the contact frequency, which the high-passes
cut: the estimate reads 15 % to 48 % low at Fr 1.2 and 2.0.  A run there
ranks gaits by a figure biased towards slow hops; the true COM deviation
(seed eq. 2.5) needs an external tracker at those speeds.

**Where the IMU sits.**  The filter measures the IMU's own point.  It is
the seed's COM deviation only if the IMU is mounted at the robot's centre
of mass (on the roll axis, near the joint between the bodies): there it is
fixed in the main body's frame, since the wheels are balanced and the rear
body only rolls.  Mid main body, pitching dominates and the figure misses
the COM's by -60 % to +353 % (bench/asguard_trial.py).

The input is the world-frame vertical specific force minus g (m/s^2): a
board rotates its accelerometer reading by its attitude estimate first.
The first ``SETTLE_SECONDS`` are dropped (the robot starts from rest and the
filters from zero).  Every k-th height is kept, k = round(10 ms x the rate)
(the seed's 10 ms iteration at 500 Hz; 8 ms at the 250 Hz telemetry, as
round() takes 2.5 to 2 -- eq. 2.5's mean does not depend on it), in a
fixed buffer; when a long trial fills it, neighbouring samples are merged
and the stored period doubles, so memory stays fixed (no heap on a board).
"""

from __future__ import annotations

import math

from robot_kinds.asguard_gait import SEGMENT_RAD, Gait

CUTOFF_FRACTION = 0.25  # of the leg-contact frequency; see the module docstring for why
SETTLE_SECONDS = 1.0
RECORD_PERIOD_S = 0.010  # the seed's iteration (2.2.2): eq. 2.5 sums over these
BUFFER_SAMPLES = 2048  # about 20 s at 10 ms before the first merge
PROFILE_POINTS = 64  # midpoints used to time one leg segment


def contact_frequency_hz(gait: Gait) -> float:
    """Leg contacts per second of one wheel: 1 / (time to turn one segment) under omega(phi)."""
    step = SEGMENT_RAD / PROFILE_POINTS
    segment_seconds = sum(step / gait.wheel_speed((i + 0.5) * step) for i in range(PROFILE_POINTS))
    return 1.0 / segment_seconds


def chain_gain(frequency_hz: float, cutoff_hz: float) -> float:
    """|H| of the three first-order high-pass stages at a frequency (the integrators cancel the double derivative)."""
    ratio = frequency_hz / cutoff_hz
    return (ratio / math.sqrt(1.0 + ratio * ratio)) ** 3


class _HighPass:
    """First-order RC high-pass, y[n] = a (y[n-1] + x[n] - x[n-1])."""

    def __init__(self, cutoff_hz: float, dt: float) -> None:
        rc = 1.0 / (2.0 * math.pi * cutoff_hz)
        self.a = rc / (rc + dt)
        self.x = self.y = 0.0

    def __call__(self, x: float) -> float:
        self.y = self.a * (self.y + x - self.x)
        self.x = x
        return self.y


class _Integrator:
    """Trapezoidal integration."""

    def __init__(self, dt: float) -> None:
        self.dt, self.x, self.total = dt, 0.0, 0.0

    def __call__(self, x: float) -> float:
        self.total += 0.5 * self.dt * (x + self.x)
        self.x = x
        return self.total


class VerticalDeviationFilter:
    """Feed world-frame vertical acceleration samples (minus g) at a fixed rate; read eq. 2.5 at the end."""

    def __init__(self, sample_rate_hz: float, contact_hz: float) -> None:
        if not (sample_rate_hz >= 1.0 / RECORD_PERIOD_S and math.isfinite(sample_rate_hz)):
            raise ValueError(f"the IMU must sample at >= {1 / RECORD_PERIOD_S:g} Hz, got {sample_rate_hz}")
        if not (contact_hz > 0 and math.isfinite(contact_hz)):
            raise ValueError("the contact frequency must be positive")
        dt = 1.0 / sample_rate_hz
        cutoff = CUTOFF_FRACTION * contact_hz
        self._stages = (_HighPass(cutoff, dt), _Integrator(dt), _HighPass(cutoff, dt), _Integrator(dt), _HighPass(cutoff, dt))
        self._gain = chain_gain(contact_hz, cutoff)
        self._dt = dt
        self._settle_samples = round(SETTLE_SECONDS * sample_rate_hz)
        self._record_every = max(1, round(RECORD_PERIOD_S * sample_rate_hz))
        self._seen = 0
        self.buffer: list[float] = []
        self._merge = 1  # stored samples each stand for this many recorded ones
        self._pending, self._pending_count = 0.0, 0

    @classmethod
    def for_gait(cls, gait: Gait, sample_rate_hz: float) -> "VerticalDeviationFilter":
        return cls(sample_rate_hz, contact_frequency_hz(gait))

    def add(self, vertical_acceleration: float) -> float:
        """One sample in (m/s^2, gravity removed); returns the filtered height (m) at this sample."""
        value = vertical_acceleration
        for stage in self._stages:
            value = stage(value)
        height = value / self._gain
        self._seen += 1
        if self._seen > self._settle_samples and (self._seen - self._settle_samples) % self._record_every == 0:
            self._record(height)
        return height

    def _record(self, height: float) -> None:
        self._pending += height
        self._pending_count += 1
        if self._pending_count < self._merge:
            return
        self.buffer.append(self._pending / self._pending_count)
        self._pending, self._pending_count = 0.0, 0
        if len(self.buffer) == BUFFER_SAMPLES:  # full: merge neighbours, halve the rate
            self.buffer = [(self.buffer[i] + self.buffer[i + 1]) / 2 for i in range(0, BUFFER_SAMPLES, 2)]
            self._merge *= 2

    def deviation_mm(self) -> float:
        """Seed eq. 2.5 as the kind reports it: mean |z_mean - z_i| over the kept samples, in mm."""
        return mean_absolute_deviation_mm(self.buffer)


def mean_absolute_deviation_mm(heights_m: list[float]) -> float:
    """Eq. 2.5 over heights in metres: the seed's sum over 1000 10-ms samples equals this mean in mm."""
    if not heights_m:
        return 0.0
    mean = sum(heights_m) / len(heights_m)
    return 1000.0 * sum(abs(mean - z) for z in heights_m) / len(heights_m)


__all__ = ["VerticalDeviationFilter", "chain_gain", "contact_frequency_hz", "mean_absolute_deviation_mm"]
