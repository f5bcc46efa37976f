"""Registry of robot kinds.  Each kind is defined once, in its own module; adding one means its module and a line here."""

from __future__ import annotations

from robot_kinds import asguard_gait, biped, function_nd, rcx_wallfollower
from robot_kinds.base import RobotKind
# What a kind's validate_genome raises, named here for the kinds' users beneath the server (the daemon, the simulators).
from evolution.genomes import GenomeError as GenomeError

KINDS: dict[str, RobotKind] = {kind.name: kind for kind in (rcx_wallfollower.KIND, asguard_gait.KIND, biped.WALK, biped.BALANCE, function_nd.KIND)}


class UnknownKindError(KeyError):
    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def get_kind(name: str) -> RobotKind:
    try:
        return KINDS[name]
    except KeyError:
        raise UnknownKindError(f"unknown robot kind {name!r}; known kinds: {', '.join(sorted(KINDS))}") from None
