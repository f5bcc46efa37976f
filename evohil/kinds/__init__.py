"""Registry of robot kinds.  Each kind is defined once, in its own module."""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

from evohil.kinds import rcx_wallfollower


@dataclass(frozen=True)
class RobotKind:
    """What the server needs to know about a kind without importing hardware."""

    name: str
    genome_bits: int
    fitness_min: float
    fitness_max: float
    trial_seconds_default: float
    module: ModuleType

    def validate_genome(self, genome: str) -> str:
        return self.module.validate_genome(genome)

    def decode(self, genome: str) -> list[dict]:
        return [row.as_row() for row in self.module.decode_genome(genome)]


KINDS: dict[str, RobotKind] = {
    rcx_wallfollower.KIND_NAME: RobotKind(
        name=rcx_wallfollower.KIND_NAME,
        genome_bits=rcx_wallfollower.GENOME_BITS,
        fitness_min=rcx_wallfollower.FITNESS_MIN,
        fitness_max=rcx_wallfollower.FITNESS_MAX,
        trial_seconds_default=rcx_wallfollower.TRIAL_SECONDS_DEFAULT,
        module=rcx_wallfollower,
    ),
}


class UnknownKindError(KeyError):
    pass


def get_kind(name: str) -> RobotKind:
    try:
        return KINDS[name]
    except KeyError:
        raise UnknownKindError(f"unknown robot kind {name!r}; known kinds: {', '.join(sorted(KINDS))}") from None
