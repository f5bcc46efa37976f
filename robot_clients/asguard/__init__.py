"""The AsGuard-like leg-wheel board over CAN, in layers (STYLE.md: DBC codec -> board client -> backend).

* :mod:`protocols.asguard.contract` — the DBC codec: typed frames, units
  and value tables read from ``firmware/asguard/asguard.dbc`` (beneath the
  daemon and the board emulator alike).
* :mod:`robot_clients.asguard.board_client` — one trial's frames in order,
  with deadlines, on any python-can bus.
"""
