"""Only the compiled part of the build; everything else is in pyproject.toml.

sim_fallback.maze._plainstep is the maze simulator's plain stepping loop in C
(see its source for why).  It is optional: without a C compiler the package
still installs and the simulator runs its pure-Python loop, which gives the
same rotation counts, only slower.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "sim_fallback.maze._plainstep",
            sources=["sim_fallback/maze/_plainstep.c"],
            # No fused multiply-add: the C loop must give CPython's doubles exactly.
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
            optional=True,
        )
    ]
)
