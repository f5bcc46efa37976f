"""`evohil server` with one more optimizer, "slow-tell-ga": the seed's GA whose tell sleeps (bench/conductor.py).

A stand-in for a model-based optimizer (a Gaussian process spends 0.1-10 s
on a tell).  Test-only: it is registered here, before the API's run-config
models are built from the registry, and nowhere in the product.

    python bench/_slow_tell_server.py SECONDS --host 127.0.0.1 --port 8000
"""

from __future__ import annotations

import sys
import time

from evolution.bitstring_ga import BitStringGA
from evolution.registry import OPTIMIZERS


def main() -> int:
    tell_seconds = float(sys.argv[1])

    class SlowTellGA(BitStringGA):
        name = "slow-tell-ga"

        def tell(self, results):
            time.sleep(tell_seconds)
            return super().tell(results)

    OPTIMIZERS[SlowTellGA.name] = SlowTellGA
    from evohil.cli import main as evohil_main  # the run-config models are built from OPTIMIZERS on import

    return evohil_main(["server", *sys.argv[2:]])


if __name__ == "__main__":
    raise SystemExit(main())
