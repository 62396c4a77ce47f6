"""ALOHA task table (names, scenes, descriptions) readable without importing MuJoCo.

Task names are gym-aloha's own (``gym_aloha/AlohaTransferCube-v0`` without the namespace), so
configs and checkpoints written for LeRobot's ``aloha`` env name the same tasks.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AlohaTaskSpec:
    name: str
    joint_xml: str  # gym_aloha/assets scene with 16 position actuators (joint control)
    ee_xml: str  # gym_aloha/assets scene with two mocap bodies welded to the grippers (ee control)
    description: str


ALOHA_TASKS: dict[str, AlohaTaskSpec] = {
    "AlohaTransferCube-v0": AlohaTaskSpec(
        "AlohaTransferCube-v0",
        "bimanual_viperx_transfer_cube.xml",
        "bimanual_viperx_end_effector_transfer_cube.xml",
        "Pick up the red cube with the right arm and hand it over to the left arm.",
    ),
    "AlohaInsertion-v0": AlohaTaskSpec(
        "AlohaInsertion-v0",
        "bimanual_viperx_insertion.xml",
        "bimanual_viperx_end_effector_insertion.xml",
        "Pick up the red peg with the right arm and the blue socket with the left arm, "
        "then insert the peg into the socket in mid-air.",
    ),
}

ALOHA_CAMERAS = ("top", "angle", "front_close", "left_wrist", "right_wrist", "left_pillar", "right_pillar")
ALOHA_CONTROL_MODES = ("joint", "ee")


def aloha_task_spec(task: str | None) -> AlohaTaskSpec:
    """Validated spec; accepts gym's ``gym_aloha/`` namespace prefix too."""
    name = (task or "").removeprefix("gym_aloha/")
    if name not in ALOHA_TASKS:
        raise ValueError(f"unknown ALOHA task {task!r}; valid tasks: {', '.join(ALOHA_TASKS)}")
    return ALOHA_TASKS[name]
