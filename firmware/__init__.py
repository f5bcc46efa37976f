"""The firmware that runs on the robots, shipped in the evohil wheel as package ``evohil_firmware``."""
