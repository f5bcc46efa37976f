"""The robot daemon that runs on the lab PC beside each robot, and its backends."""
