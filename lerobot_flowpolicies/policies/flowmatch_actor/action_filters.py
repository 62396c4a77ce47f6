"""Inference-time filters on the executed end-effector actions (not in the paper, off by default).

On ALOHA TransferCube the sampled chunks scatter from step to step around the demonstrated path and shake
the cube loose (docs/notes.md); both filters trade a little responsiveness for steadier targets.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_flowpolicies.spatial.rotations import align_quaternion_signs, normalize_quaternions

QUAT = slice(3, 7)  # per-arm layout of ee_quat actions: xyz, quaternion wxyz, gripper


def smooth_positions(action: Tensor, previous: Tensor | None, alpha: float, per_arm: int) -> Tensor:
    """(B, arms * per_arm) action with each arm's xyz moved ``alpha`` of the way from ``previous``'s;
    rotations and grippers pass through (the scatter that drops the cube is in the positions, and a lag
    on the gripper would delay every grasp)."""
    if previous is None:
        return action
    arms = action.reshape(*action.shape[:-1], -1, per_arm).clone()
    prev_xyz = previous.reshape(*previous.shape[:-1], -1, per_arm)[..., :3]
    arms[..., :3] = prev_xyz + alpha * (arms[..., :3] - prev_xyz)
    return arms.reshape(action.shape)


class ChunkEnsembler:
    """ACT's temporal ensembling, generalised to re-planning every ``n_action_steps``: each executed step is
    the weighted mean of every chunk that predicted it, weight exp(-coeff * i) with i = 0 the oldest
    prediction (ACT's convention: coeff > 0 favours older predictions, 0 is a plain mean).

    Quaternions (``ee_quat``) are sign-aligned to the running mean before averaging and renormalised, since
    q and -q are the same rotation; 6D rotations and grippers are averaged as they are.
    """

    def __init__(self, coeff: float, per_arm: int, quaternions: bool):
        self.coeff, self.per_arm, self.quaternions = coeff, per_arm, quaternions
        self.reset()

    def reset(self) -> None:
        self._mean: Tensor | None = None  # (B, steps still ahead, D)
        self._count: Tensor | None = None  # (steps,) predictions averaged into each step

    def __len__(self) -> int:
        return 0 if self._mean is None else self._mean.shape[1]

    def add_chunk(self, chunk: Tensor) -> None:
        """Fold a (B, horizon, D) chunk predicted at the current step into the steps it covers."""
        horizon = chunk.shape[1]
        if not len(self):
            self._mean = chunk.clone()
            self._count = torch.ones(horizon, dtype=torch.long, device=chunk.device)
            return
        n = min(len(self), horizon)
        old, new = self._mean[:, :n], chunk[:, :n]
        if self.quaternions:
            new = self._align_quaternions(new, old)
        # A step averaged over k predictions carries weights exp(-coeff * i), i < k; the new one gets i = k.
        weights = torch.exp(-self.coeff * torch.arange(horizon + 1, dtype=chunk.dtype, device=chunk.device))
        count = self._count[:n]
        w, ws = weights[count], weights.cumsum(0)[count - 1]
        mean = (old * ws[None, :, None] + new * w[None, :, None]) / (ws + w)[None, :, None]
        if self.quaternions:
            mean = self._normalise_quaternions(mean)
        self._mean = torch.cat([mean, chunk[:, n:]], dim=1)
        self._count = torch.cat([count + 1, torch.ones(horizon - n, dtype=torch.long, device=chunk.device)])

    def pop(self) -> Tensor:
        """The (B, D) action of the current step; the remaining steps move one step closer."""
        if not len(self):
            raise RuntimeError("ChunkEnsembler.pop() with no predicted step left: add_chunk() first")
        action = self._mean[:, 0]
        self._mean, self._count = self._mean[:, 1:], self._count[1:]
        return action

    def _arms(self, x: Tensor) -> Tensor:
        return x.reshape(*x.shape[:-1], -1, self.per_arm)

    def _align_quaternions(self, new: Tensor, reference: Tensor) -> Tensor:
        arms, ref = self._arms(new).clone(), self._arms(reference)
        arms[..., QUAT] = align_quaternion_signs(arms[..., QUAT], ref[..., QUAT])
        return arms.reshape(new.shape)

    def _normalise_quaternions(self, x: Tensor) -> Tensor:
        arms = self._arms(x).clone()
        arms[..., QUAT] = normalize_quaternions(arms[..., QUAT])
        return arms.reshape(x.shape)
