"""The pure evolution core: genomes, operators, optimizers.  numpy + stdlib only, no I/O."""

from server.evolution.bitstring_ga import BitStringGA, GAConfig, Offspring

__all__ = ["BitStringGA", "GAConfig", "Offspring"]
