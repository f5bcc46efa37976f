"""Fault injection on the IR path, seeded so a failing run can be repeated.

Every byte the brick hears from the PC and every reply byte it sends passes
through ``ByteFaults.apply``: with probability ``drop_rate`` it vanishes, else
with probability ``corrupt_rate`` it is XORed with a random non-zero byte.
The serial tower's echo is not faulted (the tower hears its own LED directly),
so a PC that skips its echo by count stays in step.

``ResetPlan`` describes one brick reset ``after_s`` virtual seconds after the
first task start (mid-trial), and whether program memory survives it.
"""

from __future__ import annotations

import random
from dataclasses import dataclass


@dataclass
class FaultStats:
    bytes_seen: int = 0
    dropped: int = 0
    corrupted: int = 0


class ByteFaults:
    def __init__(self, drop_rate: float = 0.0, corrupt_rate: float = 0.0, seed: int | None = None) -> None:
        if not (0.0 <= drop_rate <= 1.0 and 0.0 <= corrupt_rate <= 1.0):
            raise ValueError("fault rates must lie in [0, 1]")
        self.drop_rate = drop_rate
        self.corrupt_rate = corrupt_rate
        self.rng = random.Random(seed)
        self.stats = FaultStats()

    @property
    def active(self) -> bool:
        return self.drop_rate > 0 or self.corrupt_rate > 0

    def apply(self, data: bytes) -> bytes:
        self.stats.bytes_seen += len(data)
        if not self.active:
            return data
        out = bytearray()
        rng = self.rng
        for b in data:
            if rng.random() < self.drop_rate:
                self.stats.dropped += 1
                continue
            if rng.random() < self.corrupt_rate:
                self.stats.corrupted += 1
                b ^= rng.randrange(1, 256)
            out.append(b)
        return bytes(out)


@dataclass(frozen=True)
class ResetPlan:
    after_s: float
    keep_programs: bool = True
