"""Simulated stand-ins for the robots, used when no hardware is attached.

``sim_fallback.maze`` simulates the seed's tactile LEGO RCX wall follower
(rcx-tactile-wall-following-ga-lwr.txt, sections 4-6) in its hexagonal maze;
``sim_fallback.rcx`` is the RCX brick on a pseudo-terminal, speaking its IR
protocol.  ``sim_fallback.asguard`` is the AsGuard-like leg-wheel rover: a
MuJoCo model and its main board, speaking the CAN contract as an SLCAN device
(``evohil sim asguard``) or on a python-can virtual bus.
"""
