"""lerobot-flowpolicies: 3D visuomotor policies and RGB-D sim tooling for LeRobot.

Importing this package registers, with LeRobot's registries, every env config, policy config and
processor step we ship. It imports no simulator and builds no model, so it stays light; a failure
here is raised, never swallowed (LeRobot's plugin discovery would otherwise hide it).
"""

from lerobot_flowpolicies._registry import register_all
from lerobot_flowpolicies._version import __version__ as __version__

register_all()
