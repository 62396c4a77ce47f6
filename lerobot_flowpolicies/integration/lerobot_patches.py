"""Five fixes for LeRobot 0.6.1, `datasets` and CPU DDP, installed on plugin import (each can be switched off).

Dataset reader speed: LeRobot formats every parquet row through `hf_transform_to_torch`, which
turns Arrow data into Python lists and then into tensors, and with delta timestamps
`DatasetReader._query_hf_dataset` reads `hf_dataset[key][indices]`, which in `datasets` 4.x formats
whole rows for every key. On our datasets (1024x6 point clouds, 16x100x3 scene flow) that made
3dfdp training data-bound. The patch reads each queried key from a single-column
view, and formats the fixed-shape numeric columns straight from their Arrow buffers, leaving images,
strings and language rows to LeRobot's transform (`arrow_format.py`). The samples are the very same
tensors, dtypes included (tests/test_lerobot_patches.py). Set FLOWPOLICIES_DISABLE_DATASET_PATCH=1 to
keep LeRobot's.

pandas with our multi-dimensional columns (three upstream `datasets` bugs, one fix): see
`install_pandas_array_patch`.

Exact resume: see `install_resume_rng_patch`. Per-key observation history: see
`install_history_keys_patch`. A two-process CPU training that hangs after its last step: see
`install_ddp_teardown_patch`. The patch that lets LeRobot's async-inference server serve our types is the
deploy layer's own (`deploy/policy_server.py`, installed by `flowpolicies-policy-server`).
"""

from __future__ import annotations

import atexit
import os

import torch

_ORIGINAL = None
_ORIGINAL_LOAD_HF_DATASET = None


def _query_hf_dataset_by_column(self, query_indices: dict[str, list[int]]) -> dict:
    cache = self.__dict__.setdefault("_flowpolicies_column_views", {})
    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        relative = (
            q_idx
            if self._absolute_to_relative_idx is None
            else [self._absolute_to_relative_idx[i] for i in q_idx]
        )
        cached = cache.get(key)
        if cached is None or cached[0] is not self.hf_dataset:
            cached = cache[key] = (self.hf_dataset, self.hf_dataset.select_columns([key]))
        try:
            values = cached[1][relative][key]
            result[key] = values if isinstance(values, torch.Tensor) else torch.stack(values)
        except (KeyError, TypeError, IndexError, RuntimeError):
            return _ORIGINAL(self, query_indices)
    return result


def _load_hf_dataset_arrow_columns(self):
    from lerobot.datasets.io_utils import hf_transform_to_torch

    from lerobot_flowpolicies.integration.arrow_format import has_array_columns, use_arrow_columns

    hf_dataset = _ORIGINAL_LOAD_HF_DATASET(self)
    # Only where the dataset has LeRobot's own transform (the one the format applies to the other columns)
    # and array columns to gain on.
    transform = hf_dataset.format["format_kwargs"].get("transform")
    if transform is hf_transform_to_torch and has_array_columns(hf_dataset.data.schema):
        use_arrow_columns(hf_dataset, transform=hf_transform_to_torch)
    return hf_dataset


def install_dataset_query_patch() -> bool:
    """Idempotent; returns whether the patch is active."""
    global _ORIGINAL, _ORIGINAL_LOAD_HF_DATASET
    if os.environ.get("FLOWPOLICIES_DISABLE_DATASET_PATCH") == "1":
        return False
    from lerobot.datasets import dataset_reader

    reader = dataset_reader.DatasetReader
    if getattr(reader._query_hf_dataset, "_flowpolicies_patch", False):
        return True
    _ORIGINAL, _ORIGINAL_LOAD_HF_DATASET = reader._query_hf_dataset, reader._load_hf_dataset
    _query_hf_dataset_by_column._flowpolicies_patch = True
    reader._query_hf_dataset = _query_hf_dataset_by_column
    reader._load_hf_dataset = _load_hf_dataset_arrow_columns
    return True


# --- resume: the random stream goes on where the checkpoint left it ----------------------------
# LeRobot 0.6.1 restores the checkpoint's RNG state (load_training_state) before it builds the
# DataLoader, whose first batch then draws the loader's base seed from the global torch RNG
# (torch.utils.data `_BaseDataLoaderIter.__init__`). The uninterrupted run drew that seed at step 0,
# before the state was saved, so without a fix every random number after a resume (diffusion noise,
# timesteps, point sampling, codebook restarts) is one draw off and the resumed losses differ from
# the uninterrupted run's. The fix sets the restored state again once the first batch is drawn;
# a run that never resumes behaves exactly as stock LeRobot (tests/production/test_resume.py).
_ORIGINAL_LOAD_RNG_STATE = None
_ORIGINAL_CYCLE = None
_RESUMED_RNG_STATE: list[dict] = []  # the state a resume restored, until the first batch is drawn


def _load_rng_state_and_keep(training_state_dir) -> None:
    from lerobot.utils.random_utils import get_rng_state

    _ORIGINAL_LOAD_RNG_STATE(training_state_dir)
    _RESUMED_RNG_STATE[:] = [get_rng_state()]


def _cycle_keeping_resumed_rng(iterable):
    """LeRobot's `cycle`; after a resume, the first batch's draws are undone (see above)."""
    from lerobot.utils.random_utils import set_rng_state

    iterator = iter(iterable)
    while True:
        try:
            item = next(iterator)
        except StopIteration:
            iterator = iter(iterable)
            continue
        if _RESUMED_RNG_STATE:
            set_rng_state(_RESUMED_RNG_STATE.pop())
        yield item


def install_resume_rng_patch() -> bool:
    """Idempotent; returns whether the patch is active. FLOWPOLICIES_DISABLE_RESUME_RNG_PATCH=1 keeps LeRobot's.

    Replaces `load_rng_state` and `cycle` where LeRobot defines them (for modules imported later) and
    rebinds the names that `lerobot.common.train_utils` and `lerobot_train` (which runs as `__main__`
    under `python -m`) already imported: the plugin is imported from inside lerobot-train's `main()`.
    Imports nothing heavy, so other entry points (eval, record) load the plugin as fast as before.
    """
    global _ORIGINAL_LOAD_RNG_STATE, _ORIGINAL_CYCLE
    if os.environ.get("FLOWPOLICIES_DISABLE_RESUME_RNG_PATCH") == "1":
        return False
    import sys

    from lerobot.utils import random_utils, utils

    if _ORIGINAL_CYCLE is None:
        _ORIGINAL_LOAD_RNG_STATE, _ORIGINAL_CYCLE = random_utils.load_rng_state, utils.cycle
    replacements = {
        "load_rng_state": (_ORIGINAL_LOAD_RNG_STATE, _load_rng_state_and_keep),
        "cycle": (_ORIGINAL_CYCLE, _cycle_keeping_resumed_rng),
    }
    for name, module in list(sys.modules.items()):
        if module is None or not (name == "__main__" or name.startswith("lerobot.")):
            continue
        namespace = getattr(module, "__dict__", {})
        for attr, (original, replacement) in replacements.items():
            if namespace.get(attr) is original:
                setattr(module, attr, replacement)
    return True


# --- observation history for the keys that use it ----------------------------------------------
# LeRobot's `resolve_delta_timestamps` gives every `observation.*` key the config's
# `observation_delta_indices`. 3dfa needs nhist = 3 end-effector poses but encodes only the current
# RGB-D frame, so stock LeRobot decodes 3 images and 3 depth maps per sample to use one of each (a third
# of a 3dfa training step on ALOHA). A config that names `observation_history_keys` gets the history
# for those keys only; the other observation keys are read for the current frame (no time dim), exactly
# what the env gives at inference. A config that names `observation_current_frame_keys` instead keeps the
# history for every observation key but those (3dfdp: the scene-flow labels, whose current frame is the
# only one its loss reads, while state and cloud keep their n_obs_steps). Configs without either attribute
# (or with None) are untouched.
_ORIGINAL_RESOLVE_DELTA_TIMESTAMPS = None


def _resolve_delta_timestamps_for_history_keys(cfg, ds_meta):
    delta_timestamps = _ORIGINAL_RESOLVE_DELTA_TIMESTAMPS(cfg, ds_meta)
    if delta_timestamps is None:
        return None
    history_keys = getattr(cfg, "observation_history_keys", None)
    current_frame_keys = getattr(cfg, "observation_current_frame_keys", None) or ()
    if history_keys is None and not current_frame_keys:
        return delta_timestamps
    kept = {
        k: v
        for k, v in delta_timestamps.items()
        if not k.startswith("observation.")
        or ((history_keys is None or k in history_keys) and k not in current_frame_keys)
    }
    return kept or None


def install_history_keys_patch() -> bool:
    """Idempotent; returns whether the patch is active. FLOWPOLICIES_DISABLE_HISTORY_KEYS_PATCH=1 keeps LeRobot's.

    Rebinds the name in `lerobot.datasets.factory` (which `make_dataset` calls) and in `lerobot.datasets`
    (its re-export).
    """
    global _ORIGINAL_RESOLVE_DELTA_TIMESTAMPS
    if os.environ.get("FLOWPOLICIES_DISABLE_HISTORY_KEYS_PATCH") == "1":
        return False
    import lerobot.datasets as datasets_pkg
    from lerobot.datasets import factory

    if _ORIGINAL_RESOLVE_DELTA_TIMESTAMPS is None:
        _ORIGINAL_RESOLVE_DELTA_TIMESTAMPS = factory.resolve_delta_timestamps
    for module in (factory, datasets_pkg):
        if getattr(module, "resolve_delta_timestamps", None) is _ORIGINAL_RESOLVE_DELTA_TIMESTAMPS:
            module.resolve_delta_timestamps = _resolve_delta_timestamps_for_history_keys
    return True


# --- pandas and multi-dimensional array columns (three upstream `datasets` bugs) --------------------
# `datasets` 4.8.5's pandas extension for Array2D..Array5D columns declares `PandasArrayExtensionDtype.
# _metadata` as a string, which pandas 2.x iterates character by character, gives
# `PandasArrayExtensionArray` no `__arrow_array__`, and its `_concat_same_type` stacks parts only when their
# shapes are identical (else one object element per part), so LeRobot's dataset tools crashed on our
# point-cloud / calibration / scene-flow columns (`lerobot-edit-dataset --operation.type=delete_episodes|split`:
# "'PandasArrayExtensionDtype' object has no attribute 'v'"; `modify_tasks`: "Did not pass numpy.dtype
# object"; `merge` of recordings with different frame counts: "Shape of passed values is (2, 14), indices
# imply (157, 14)"). The fix lives in the top-level `_flowpolicies_startup` module, which
# `lerobot_policy_flowpolicies.pth` runs at interpreter start: `lerobot-edit-dataset` never imports plugins,
# so this on-import install covers only installs without the .pth and processes started before it.
def install_pandas_array_patch() -> bool:
    """Idempotent; returns whether the fix is active. FLOWPOLICIES_DISABLE_PANDAS_ARRAY_PATCH=1 keeps `datasets`' own."""
    try:
        import _flowpolicies_startup
    except ImportError:  # an install from before the module existed: reinstall to get the fix
        return False
    if os.environ.get(_flowpolicies_startup.DISABLE_VAR) == "1":
        return False
    from datasets.features import features

    _flowpolicies_startup.fix_pandas_array_dtype(features)
    array_cls = features.PandasArrayExtensionArray
    return (
        not isinstance(features.PandasArrayExtensionDtype._metadata, str)
        and hasattr(array_cls, "__arrow_array__")
        and _flowpolicies_startup.concat_keeps_rows(array_cls)
    )


# --- CPU DDP: a rank that hangs after its last step (gloo teardown) ----------------------------------
# At the end of `lerobot-train`, accelerate's `end_training` destroys the default process group, which
# leaves the DDP wrapper's C++ Reducer as the group's last owner. When `train()` returns and the wrapper
# is freed, the Reducer's destructor (bound without releasing the GIL) runs ProcessGroupGloo's, which
# joins gloo's worker threads; a worker still releasing its last collective's tensors waits for the GIL
# to drop their Python objects, and the main thread holds it: the rank never exits and the launcher
# waits for it (py-spy of a hung rank: the main thread in `thread::join` under `~ProcessGroupGloo` under
# `~Reducer`, a gloo thread in `gil_scoped_acquire` under `decref`). A busy box delays the worker often
# enough to hit it. The fix keeps a Python reference to every default group that is destroyed, until
# the interpreter's exit handlers run: the last owner is then the Python object, whose binding releases
# the GIL while the group is torn down. Nothing else changes: the group is out of torch's registry as
# before, only its threads live until exit.
_ORIGINAL_DESTROY_PROCESS_GROUP = None
_KEPT_PROCESS_GROUPS: list = []  # destroyed default groups, released at exit


def _destroy_process_group_keeping_it(group=None):
    import torch.distributed as dist

    if group is None and dist.is_initialized():
        if not _KEPT_PROCESS_GROUPS:
            atexit.register(_KEPT_PROCESS_GROUPS.clear)  # at exit, while the interpreter is still whole
        _KEPT_PROCESS_GROUPS.append(dist.group.WORLD)
    return _ORIGINAL_DESTROY_PROCESS_GROUP(group)


def install_ddp_teardown_patch() -> bool:
    """Idempotent; returns whether the fix is active. FLOWPOLICIES_DISABLE_DDP_TEARDOWN_PATCH=1 keeps torch's.

    Rebinds `torch.distributed.destroy_process_group`, the name accelerate calls at the end of training.
    """
    global _ORIGINAL_DESTROY_PROCESS_GROUP
    if (
        os.environ.get("FLOWPOLICIES_DISABLE_DDP_TEARDOWN_PATCH") == "1"
        or not torch.distributed.is_available()
    ):
        return False
    if torch.distributed.destroy_process_group is not _destroy_process_group_keeping_it:
        _ORIGINAL_DESTROY_PROCESS_GROUP = torch.distributed.destroy_process_group
        torch.distributed.destroy_process_group = _destroy_process_group_keeping_it
    return True
