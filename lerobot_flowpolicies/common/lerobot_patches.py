"""A speed fix for LeRobot 0.6.1's dataset reader, installed when the plugin is imported.

With delta timestamps, `DatasetReader._query_hf_dataset` reads `hf_dataset[key][indices]`, and in
`datasets` 4.x that formats whole rows for every key: on our datasets (1024x6 point clouds, 16x100x3
scene flow) one sample costs ~1 s instead of ~0.1 s, so training is data-bound. Reading from a
per-key single-column view returns the very same tensors (tests/test_lerobot_patches.py checks it).
Set FLOWPOLICIES_DISABLE_DATASET_PATCH=1 to keep LeRobot's original.
"""

from __future__ import annotations

import os

import torch

_ORIGINAL = None


def _query_hf_dataset_by_column(self, query_indices: dict[str, list[int]]) -> dict:
    cache = self.__dict__.setdefault("_flowpolicies_column_views", {})
    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        relative = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        cached = cache.get(key)
        if cached is None or cached[0] is not self.hf_dataset:
            cached = cache[key] = (self.hf_dataset, self.hf_dataset.select_columns([key]))
        try:
            result[key] = torch.stack(cached[1][relative][key])
        except (KeyError, TypeError, IndexError):
            return _ORIGINAL(self, query_indices)
    return result


def install_dataset_query_patch() -> bool:
    """Idempotent; returns whether the patch is active."""
    global _ORIGINAL
    if os.environ.get("FLOWPOLICIES_DISABLE_DATASET_PATCH") == "1":
        return False
    from lerobot.datasets import dataset_reader

    reader = dataset_reader.DatasetReader
    if getattr(reader._query_hf_dataset, "_flowpolicies_patch", False):
        return True
    _ORIGINAL = reader._query_hf_dataset
    _query_hf_dataset_by_column._flowpolicies_patch = True
    reader._query_hf_dataset = _query_hf_dataset_by_column
    return True
