"""The wire contracts between the PC and the robots, beneath both sides (python-can keeps ``can.Message`` apart from buses and applications).

The robot daemon's backends (``robot_clients``) and the simulators that stand
in for the robots (``sim_fallback``) both speak these; neither imports the
other.  A protocol knows its frames, variables and file formats and the robot
kinds they carry, nothing of leases, trials' lifetimes, the server or the CLI.

* :mod:`protocols.asguard.contract` — the AsGuard CAN contract: typed frames
  over ``firmware/asguard/asguard.dbc``.
* :mod:`protocols.rcx.bridge_map` — the NQC bridge's variable map and wiring,
  parsed from ``firmware/rcx/bridge.nqc``.
* :mod:`protocols.rcx.rcxfile` — the ``.rcx`` program images ``nqc -O`` writes.
* :mod:`protocols.emulators` — what evohil's emulators send that real robots
  never do (the RCX emulator's firmware number, the CAN board emulator's
  heartbeat bit), and how a daemon declares an emulator to the server.
"""
