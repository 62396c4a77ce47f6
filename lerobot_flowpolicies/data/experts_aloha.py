"""Scripted ALOHA experts (transfer cube, insertion) for ``aloha_3d``, in both control modes.

Written for this package in the spirit of ACT's scripted demos: each arm follows timed
end-effector waypoints (linear in position, slerp in orientation, gripper in [0, 1]) through the
mocap bodies. Unlike a pure open-loop script, the hand-over / insertion phases read the carried
objects' true poses (privileged sim state) and steer the receiving arm onto them, so small grasp
slips do not spoil an episode.

``control="ee"``: ``act`` returns the 16-D ee action of the current step.
``control="joint"``: at ``reset`` the expert runs the same script in an internal ``control="ee"``
copy of the env with the same seed (no rendering), records the arm joints reached after every
step and the gripper commands, and ``act`` returns those 14-D joint targets step by step — the
ACT recipe for joint-space demonstrations, plus an inverse-dynamics feed-forward offset that the
weak joint servos need to follow the recorded motion (see ``joint_plan``). Episodes whose ee rollout
fails still replay; the recorder keeps only successful ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_flowpolicies.data.experts import ScriptedExpert, register_expert
from lerobot_flowpolicies.spatial.rotations import (
    parent_pose,
    pose_in_frame,
    quaternion_from_axis_angle,
    quaternion_multiply,
    quaternion_rotate,
    quaternion_slerp,
)

# Resting heights of the objects' centres on the table (z = 0 is the table top).
CUBE_REST_Z = 0.02
PEG_REST_Z = 0.01
SOCKET_REST_Z = 0.022


# Arm bases (world xy) and the direction their grippers point at zero waist angle.
ARM_BASE_XY = (np.array([-0.469, 0.5]), np.array([0.469, 0.5]))
ARM_FORWARD_XY = (np.array([1.0, 0.0]), np.array([-1.0, 0.0]))


def yaw_towards(arm: int, target_xyz: np.ndarray) -> np.ndarray:
    """World-z rotation turning arm ``arm``'s gripper to point from its base at ``target_xyz``.

    Without it, targets off the base's axis need the wrist to undo the waist's yaw, which the
    ViperX cannot do far from its centre line (the arm then lags its mocap by several cm).
    """
    d = target_xyz[:2] - ARM_BASE_XY[arm]
    f = ARM_FORWARD_XY[arm]
    angle = np.arctan2(f[0] * d[1] - f[1] * d[0], f @ d)
    return quaternion_from_axis_angle([0, 0, 1], np.rad2deg(angle))


@dataclass
class Waypoint:
    t: int
    xyz: np.ndarray
    quat: np.ndarray
    gripper: float  # 1 open, 0 closed


def interpolate(waypoints: list[Waypoint], t: int) -> np.ndarray:
    """8-D [xyz, quat, gripper] at step ``t`` (held after the last waypoint)."""
    if t <= waypoints[0].t:
        w = waypoints[0]
        return np.concatenate([w.xyz, w.quat, [w.gripper]])
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        if a.t <= t <= b.t:
            s = (t - a.t) / max(b.t - a.t, 1)
            xyz = a.xyz + s * (b.xyz - a.xyz)
            quat = quaternion_slerp(a.quat, b.quat, s)
            return np.concatenate([xyz, quat, [a.gripper + s * (b.gripper - a.gripper)]])
    w = waypoints[-1]
    return np.concatenate([w.xyz, w.quat, [w.gripper]])


class AlohaWaypointExpert(ScriptedExpert):
    """Base: per-arm waypoint lists built at reset from the start ee poses and object poses."""

    def __init__(self, task: str, control: str, variant: str | None = None):
        self.variant = self.resolve_variant(variant, task)
        self.task = task
        self.control = control
        self.t = 0
        self._joint_plan: np.ndarray | None = None
        self.ee_rollout_success: bool | None = None  # joint mode: did the internal ee rollout succeed

    # -- subclass hooks -----------------------------------------------------------------------
    def plan(self, start: np.ndarray, objects: list[np.ndarray]) -> tuple[list[Waypoint], list[Waypoint]]:
        raise NotImplementedError

    def correct(self, env, t: int, action: np.ndarray) -> np.ndarray:
        """Closed-loop adjustment from the true object poses (identity by default)."""
        return action

    # -- ScriptedExpert -------------------------------------------------------------------------
    def reset(self, env, seed: int) -> None:
        self.t = 0
        if env.control == "ee":
            self._plan_from(env, seed)
            self._joint_plan = None
            return
        self._joint_plan, self.ee_rollout_success = self.joint_plan(env, seed)

    def act(self, env, observation: dict | None = None) -> np.ndarray:
        t = self.t
        self.t += 1
        if self._joint_plan is not None:
            return self._joint_plan[min(t, len(self._joint_plan) - 1)].astype(np.float32)
        return self.ee_action(env, t).astype(np.float32)

    def position_action_dims(self, env) -> list[int] | None:
        return [0, 1, 2, 8, 9, 10] if env.control == "ee" else None  # per arm [xyz, quat wxyz, gripper]

    # -- internals ------------------------------------------------------------------------------
    def _plan_from(self, env, seed: int) -> None:
        start = env.ee_pose().astype(np.float64)
        objects = [p[:3].copy() for p in env.object_poses(seed)]
        self.left, self.right = self.plan(start, objects)

    def ee_action(self, env, t: int) -> np.ndarray:
        action = np.concatenate([interpolate(self.left, t), interpolate(self.right, t)])
        return self.correct(env, t, action)

    def joint_plan(self, env, seed: int) -> tuple[np.ndarray, bool]:
        """Run the ee script with ``seed`` in an internal ee env; return (T, 14) joint targets.

        Target at step t = arm joints reached after ee step t + feed-forward torque / kp, the torque
        coming from inverse dynamics of the recorded motion in the joint scene (gravity, inertia
        and the joints' 30-60 N m dry friction; contacts off). The joint scene's position servos
        are weak (kp 10-20 on the wrist), so replaying the bare joint positions lags the ee rollout
        and most insertions fail; with the feed-forward the replay stays close to it (docs/notes.md).
        Grippers: the commanded normalized opening, as in ACT's recipe.
        """
        import mujoco

        from lerobot_flowpolicies.envs.aloha_3d import DT, Aloha3DEnv, _assets_dir

        sim = getattr(self, "_ee_sim", None)
        if sim is None or sim.task != env.task:
            sim = Aloha3DEnv(
                env.task,
                control="ee",
                cameras=(env.cameras[0],),
                image_height=8,
                image_width=8,
                episode_length=env._max_episode_steps,
            )
            self._ee_sim = sim
            inv_model = mujoco.MjModel.from_xml_path(str(_assets_dir() / sim.spec_.joint_xml))
            inv_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
            self._inverse = (inv_model, mujoco.MjData(inv_model), inv_model.actuator_gainprm[:, 0].copy())
        sim.reset_physics(seed)
        self._plan_from(sim, seed)
        plan, qpos, qvel, success = [], [], [], False
        for t in range(env._max_episode_steps):
            reward = sim.step_physics(self.ee_action(sim, t))
            success = success or reward == 4
            q = sim.qpos14()
            q[6], q[13] = sim.gripper_ctrl()  # the commanded gripper, not the (blocked) finger position
            plan.append(q)
            qpos.append(sim.data.qpos[:16].copy())
            qvel.append(sim.data.qvel[:16].copy())
        plan, qpos, qvel = np.stack(plan), np.stack(qpos), np.stack(qvel)
        qacc = np.gradient(qvel, DT, axis=0)
        model, data, kp = self._inverse
        arm16 = np.r_[0:6, 8:14]  # arm dofs / actuators in the joint scene
        arm14 = np.r_[0:6, 7:13]  # the same joints in the 14-D action
        for t in range(len(plan)):
            data.qpos[:] = model.qpos0
            data.qvel[:] = 0.0
            data.qacc[:] = 0.0
            data.qpos[:16], data.qvel[:16], data.qacc[:16] = qpos[t], qvel[t], qacc[t]
            mujoco.mj_inverse(model, data)
            plan[t, arm14] += data.qfrc_inverse[arm16] / kp[arm16]
        return plan, success


class TransferCubeExpert(AlohaWaypointExpert):
    """Right arm picks the cube from above (tilted 60 deg), lifts it to mid-air; the left arm,
    rolled 90 deg so its fingers close across the right ones, takes it; the right arm lets go."""

    meet = np.array([0.0, 0.5, 0.25])
    variants = ("default", "continuous")

    def plan(self, start, objects):
        cube = objects[0].copy()
        cube[2] = CUBE_REST_Z
        l0, r0 = start[:3], start[8:11]
        lq0, rq0 = start[3:7], start[11:15]
        carry_q = quaternion_multiply(rq0, quaternion_from_axis_angle([0, 1, 0], -60))
        pick_q = quaternion_multiply(yaw_towards(1, cube), carry_q)
        left_q = quaternion_from_axis_angle([1, 0, 0], 90)
        m = self.meet
        right = [
            Waypoint(0, r0, rq0, 0.0),
            Waypoint(80, cube + [0, 0, 0.09], pick_q, 1.0),  # above the cube, gripper open
            Waypoint(120, cube + [0, 0, 0.015], pick_q, 1.0),  # down around it
            Waypoint(150, cube + [0, 0, 0.015], pick_q, 0.0),  # close
            Waypoint(200, m + [0.05, 0, 0], carry_q, 0.0),  # lift towards the meeting point
            Waypoint(220, m, carry_q, 0.0),
            Waypoint(300, m, carry_q, 0.0),  # hold while the left arm takes it
            Waypoint(320, m, carry_q, 1.0),  # open
            Waypoint(360, m + [0.1, 0, 0.02], carry_q, 1.0),  # back off
            Waypoint(400, m + [0.1, 0, 0.02], carry_q, 1.0),
        ]
        if self.variant == "continuous":
            # never still before the grasp: the left arm's own pose tells a policy how far the
            # hand-over has got, where a motionless wait leaves only the right arm's arrival as cue
            approach = [
                Waypoint(0, l0, lq0, 0.0),
                Waypoint(150, m + [-0.15, 0, 0.0], left_q, 1.0),  # slow approach, turning the wrist
                Waypoint(220, m + [-0.08, 0, -0.015], left_q, 1.0),  # faster as the cube arrives
            ]
        else:
            approach = [
                Waypoint(0, l0, lq0, 0.0),
                Waypoint(100, m + [-0.12, 0, -0.015], left_q, 1.0),  # wait beside the meeting point
                Waypoint(220, m + [-0.12, 0, -0.015], left_q, 1.0),
            ]
        left = [
            *approach,
            Waypoint(260, m + [0.0, 0, -0.015], left_q, 1.0),  # reach around the cube
            Waypoint(290, m + [0.0, 0, -0.015], left_q, 0.0),  # close
            Waypoint(360, m + [-0.1, 0, -0.015], left_q, 0.0),  # pull it away
            Waypoint(400, m + [-0.1, 0, -0.015], left_q, 0.0),
        ]
        return left, right

    def correct(self, env, t, action):
        # From the reach onwards, steer the left ee's y/z onto the cube actually held in the air.
        if 220 <= t < 300:
            cube = env.data.body("box").xpos
            action[1:3] = [cube[1], cube[2]]
            if t >= 260:
                action[0] = cube[0]
        return action


class InsertionExpert(AlohaWaypointExpert):
    """Both arms grasp from above (tilted 60 deg), lift to a common height and meet; the right arm
    is steered so the peg's axis lines up with the socket's before pushing it onto the pin."""

    meet = np.array([0.0, 0.5, 0.15])

    def plan(self, start, objects):
        peg, socket = objects[0].copy(), objects[1].copy()
        peg[2], socket[2] = PEG_REST_Z, SOCKET_REST_Z
        l0, r0 = start[:3], start[8:11]
        lq0, rq0 = start[3:7], start[11:15]
        rq = quaternion_multiply(rq0, quaternion_from_axis_angle([0, 1, 0], -60))
        lq = quaternion_multiply(lq0, quaternion_from_axis_angle([0, 1, 0], 60))
        # grasp with the grippers turned towards the objects (reach), carry them back square
        rq_pick = quaternion_multiply(yaw_towards(1, peg), rq)
        lq_pick = quaternion_multiply(yaw_towards(0, socket), lq)
        m = self.meet
        right = [
            Waypoint(0, r0, rq0, 0.0),
            Waypoint(110, peg + [0, 0, 0.08], rq_pick, 1.0),
            Waypoint(160, peg + [0, 0, 0.01], rq_pick, 1.0),
            Waypoint(200, peg + [0, 0, 0.01], rq_pick, 0.0),
            Waypoint(270, m + [0.12, 0, 0], rq, 0.0),
            Waypoint(400, m + [0.12, 0, 0], rq, 0.0),
        ]
        left = [
            Waypoint(0, l0, lq0, 0.0),
            Waypoint(110, socket + [0, 0, 0.08], lq_pick, 1.0),
            Waypoint(160, socket + [0, 0, -0.002], lq_pick, 1.0),
            Waypoint(200, socket + [0, 0, -0.002], lq_pick, 0.0),
            Waypoint(270, m + [-0.08, 0, 0], lq, 0.0),
            Waypoint(400, m + [-0.08, 0, 0], lq, 0.0),
        ]
        return left, right

    # peg centre's distance from the socket centre along the socket's axis: 0.12 at the socket's
    # mouth, 0.10 when the peg's tip meets the pin
    approach = ((250, 0.17), (290, 0.17), (350, 0.085))
    _grasp = None

    def correct(self, env, t, action):
        # Place the right ee so that the peg, as it is actually held, lies on the socket's axis as
        # it is actually held, at a scheduled distance: a 6-DoF alignment from the true poses that
        # absorbs any tilt or slip of either grasp.
        if t < self.approach[0][0]:
            return action
        d = env.data
        peg_pos, peg_q = d.body("peg").xpos.copy(), d.body("peg").xquat.copy()
        sock_pos, sock_q = d.body("socket").xpos.copy(), d.body("socket").xquat.copy()
        if t == self.approach[0][0] or self._grasp is None:
            # peg pose in the right ee frame (the grasp), measured once: re-measuring it while the
            # peg is pushed against the socket would feed the push back into the target
            self._grasp = pose_in_frame(*env.ee_frame(1), peg_pos, peg_q)
        grasp_p, grasp_q = self._grasp
        (t0, d0), (t1, _), (t2, d2) = self.approach
        dist = d0 if t <= t1 else d0 + min((t - t1) / (t2 - t1), 1.0) * (d2 - d0)
        want_peg_p = sock_pos + quaternion_rotate(sock_q, np.array([dist, 0.0, 0.0]))
        want_ee_p, want_ee_q = parent_pose(want_peg_p, sock_q, grasp_p, grasp_q)  # peg = ee * grasp
        w = min((t - t0) / 30.0, 1.0)  # blend in from the scheduled pose
        action[8:11] = (1 - w) * action[8:11] + w * want_ee_p
        action[11:15] = quaternion_slerp(action[11:15], want_ee_q, w)
        return action


_EXPERTS = {"AlohaTransferCube-v0": TransferCubeExpert, "AlohaInsertion-v0": InsertionExpert}


def make_aloha_expert(task: str, control: str = "joint", variant: str | None = None) -> AlohaWaypointExpert:
    from lerobot_flowpolicies.envs.aloha_tasks import aloha_task_spec

    name = aloha_task_spec(task).name
    return _EXPERTS[name](name, control, variant)


@register_expert("aloha_3d")
def _make(env_config, variant: str | None = None):
    return make_aloha_expert(env_config.task, env_config.control, variant)
