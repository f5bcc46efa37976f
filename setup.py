"""The packages and the compiled part of the build; the metadata is in pyproject.toml.

Packages: the repository keeps migrations/ and firmware/ at the top, where
the design puts them, and the wheel carries them as packages of their own,
``evohil_migrations`` and ``evohil_firmware`` (package_dir maps the names to
the folders), so the installed server and daemon find them with
importlib.resources and never by a path into a source tree.  Their non-Python
files (Alembic's script template and versions, the NQC bridge) and the web
page are package data.

sim_fallback.maze._plainstep is the maze simulator's plain stepping loop in C
(see its source for why).  It is optional: without a C compiler the package
still installs and the simulator runs its pure-Python loop, which gives the
same rotation counts, only slower.
"""

from setuptools import Extension, find_packages, setup

setup(
    packages=[
        *find_packages(include=["evohil", "evohil.*", "robot_kinds", "robot_kinds.*", "evolution", "evolution.*", "protocols", "protocols.*", "server", "server.*", "robot_clients", "robot_clients.*", "sim_fallback", "sim_fallback.*"]),
        "evohil_migrations",
        "evohil_firmware",
        "evohil_firmware.rcx",
        "evohil_firmware.asguard",
    ],
    package_dir={"evohil_migrations": "migrations", "evohil_firmware": "firmware"},
    package_data={
        "server": ["web/*.html", "web/*.js", "web/*.css"],
        "evohil_migrations": ["script.py.mako", "versions/*.py"],
        "evohil_firmware": ["*.md"],
        "evohil_firmware.rcx": ["*.nqc", "*.md"],
        "evohil_firmware.asguard": ["*.dbc", "*.c", "*.h", "*.md"],
    },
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
