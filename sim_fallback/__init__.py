"""Simulated stand-ins for the robots, used when no hardware is attached.

``sim_fallback.maze`` simulates the seed's tactile LEGO RCX wall follower
(rcx-tactile-wall-following-ga-lwr.txt, sections 4-6) in its hexagonal maze.
"""
