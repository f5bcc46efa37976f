"""The LEGO RCX over the IR tower, in three layers that do not see each other's concerns.

* :mod:`robot_clients.rcx.link` — bytes: framing, toggle bit, echo, retries.
* :mod:`robot_clients.rcx.commands` — typed RCX direct commands and program
  download on top of the link (:mod:`robot_clients.rcx.rcxfile` parses ``.rcx``).
* :mod:`robot_clients.rcx.bridge_map` — the variable map and wiring of the NQC
  bridge, parsed from ``firmware/rcx/bridge.nqc``.

:mod:`robot_clients.rcx.export` writes a standalone NQC program for one genome.
"""
