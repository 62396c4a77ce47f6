"""Discovery shim: LeRobot imports the module named like our distribution, which registers everything."""
import lerobot_flowpolicies  # noqa: F401
