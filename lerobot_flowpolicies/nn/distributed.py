"""Collectives for state a policy changes in place, outside the gradient, while DDP trains it.

DDP keeps ranks identical only through the all-reduced gradients (and by broadcasting buffers from
rank 0 before each forward); a parameter that a forward pass rewrites from its own rank's batch (a
codebook filled or restarted from data) drifts apart per rank unless it is synchronized explicitly.
Outside `torch.distributed` (one process, inference) these are no-ops. Every rank must call them
in the same order, which holds for code run in a DDP forward pass in training mode.
"""

from __future__ import annotations

import torch
import torch.distributed as dist


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


@torch.no_grad()
def all_reduce_sum_(tensor: torch.Tensor) -> torch.Tensor:
    """In place: the sum of ``tensor`` over all ranks (unchanged in a single process)."""
    if world_size() > 1:
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


@torch.no_grad()
def broadcast_from_main_(tensor: torch.Tensor) -> torch.Tensor:
    """In place: rank 0's ``tensor`` on every rank (unchanged in a single process). Must be contiguous."""
    if world_size() > 1:
        dist.broadcast(tensor, src=0)
    return tensor
