"""The LEGO RCX over the IR tower, in three layers that do not see each other's concerns.

* :mod:`robot_clients.rcx.link` — bytes: framing, toggle bit, echo, retries.
* :mod:`robot_clients.rcx.commands` — typed RCX direct commands and program
  download on top of the link (:mod:`protocols.rcx.rcxfile` parses ``.rcx``).
* :mod:`protocols.rcx.bridge_map` — the variable map and wiring of the NQC
  bridge, parsed from ``firmware/rcx/bridge.nqc`` (a contract the emulator
  speaks too, so it sits beneath both).

The standalone NQC program for one genome is the kind's business
(:mod:`robot_kinds.rcx_nqc`, through ``RobotKind.export_program``).
"""
