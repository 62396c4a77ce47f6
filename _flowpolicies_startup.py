"""Run at interpreter start by ``lerobot_policy_flowpolicies.pth``: a fix for `datasets` in every process.

Why at start-up: LeRobot's own dataset tools (``lerobot-edit-dataset``) never import plugins, so a fix
installed when ``lerobot_flowpolicies`` is imported would not reach them. This module is stdlib only
and does nothing until ``datasets.features.features`` is imported; then it applies
`fix_pandas_array_dtype` (three upstream bugs, see there). The same fix is installed on plugin import
(``lerobot_flowpolicies.integration.lerobot_patches.install_pandas_array_patch``) for installs without the
``.pth``. FLOWPOLICIES_DISABLE_PANDAS_ARRAY_PATCH=1 turns both off.
"""

import os
import sys

TARGET = "datasets.features.features"
DISABLE_VAR = "FLOWPOLICIES_DISABLE_PANDAS_ARRAY_PATCH"


def fix_pandas_array_dtype(features_module) -> bool:
    """Fix `datasets`' pandas extension for ``Array2D``..``Array5D`` columns; True when something was fixed.

    Three upstream bugs (`datasets` 4.8.5 with pandas 2.x and pyarrow >= 14), all hit by every
    LeRobot dataset with a multi-dimensional column (ours: point clouds, calibration matrices, scene flow):

    - ``PandasArrayExtensionDtype._metadata = "value_type"`` is a string, and pandas'
      ``ExtensionDtype.__eq__``/``__hash__`` iterate it character by character, so taking rows of such a
      column raises "'PandasArrayExtensionDtype' object has no attribute 'v'" (LeRobot's
      ``delete_episodes``, ``split``);
    - ``PandasArrayExtensionArray`` has no ``__arrow_array__``, so ``DataFrame.to_parquet`` hands pyarrow
      its pandas dtype and fails with "Did not pass numpy.dtype object" (LeRobot's ``modify_tasks``);
    - ``PandasArrayExtensionArray._concat_same_type`` stacks the parts only when their shapes are
      identical (frame counts included); otherwise it builds an object array with one element per part,
      so ``pd.concat`` of two data files of different lengths fails with "Shape of passed values is
      (2, 14), indices imply (157, 14)" (LeRobot's ``merge`` of recordings with different frame counts).

    The first becomes a one-element tuple; the second gets the ``ArrayND`` extension array `datasets`
    itself writes, so a rewritten file keeps the column's type and values; the third concatenates along
    the row axis whenever the parts' trailing shapes and dtypes match (other parts keep upstream's
    result). Each part is a no-op once upstream fixes it.
    """
    dtype_cls = getattr(features_module, "PandasArrayExtensionDtype", None)
    array_cls = getattr(features_module, "PandasArrayExtensionArray", None)
    fixed = False
    metadata = None if dtype_cls is None else dtype_cls.__dict__.get("_metadata")
    if isinstance(metadata, str):
        dtype_cls._metadata = (metadata,)
        fixed = True
    if array_cls is not None and not hasattr(array_cls, "__arrow_array__"):
        array_cls.__arrow_array__ = _arrow_array_method(features_module)
        fixed = True
    concat = None if array_cls is None else array_cls.__dict__.get("_concat_same_type")
    if isinstance(concat, classmethod) and not concat_keeps_rows(array_cls):
        array_cls._concat_same_type = _concat_same_type_method(concat.__func__)
        fixed = True
    return fixed


def concat_keeps_rows(array_cls) -> bool:
    """Whether concatenating a 1-row and a 2-row array gives 3 rows (False on `datasets` 4.8.5)."""
    import numpy as np

    if getattr(array_cls.__dict__.get("_concat_same_type"), "_flowpolicies_fix", False):
        return True
    try:
        parts = [array_cls(np.zeros((n, 1, 1), dtype=np.float32)) for n in (1, 2)]
        return len(array_cls._concat_same_type(parts)) == 3
    except Exception:  # noqa: BLE001 (upstream's failure mode: the fix is needed)
        return False


def _concat_same_type_method(original):
    def _concat_same_type(cls, to_concat):
        import numpy as np

        datas = [va._data for va in to_concat]
        if datas and all(
            d.ndim >= 1 and d.shape[1:] == datas[0].shape[1:] and d.dtype == datas[0].dtype for d in datas
        ):
            return cls(np.concatenate(datas, axis=0), copy=False)
        return original(cls, to_concat)

    _concat_same_type._flowpolicies_fix = True
    return classmethod(_concat_same_type)


def _arrow_array_method(features):
    extension_types = {
        2: features.Array2DExtensionType,
        3: features.Array3DExtensionType,
        4: features.Array4DExtensionType,
        5: features.Array5DExtensionType,
    }

    def __arrow_array__(self, type=None):  # noqa: A002, N807 (pyarrow's protocol names it so)
        data = self._data
        pa = features.pa
        if isinstance(type, features._ArrayXDExtensionType):
            ext = type
        elif data.dtype != object and data.ndim - 1 in extension_types:
            ext = extension_types[data.ndim - 1](shape=tuple(data.shape[1:]), dtype=str(data.dtype))
        else:  # ragged rows: plain nested lists
            return pa.array([None if x is None else x.tolist() for x in data], type=type)
        return pa.ExtensionArray.from_storage(ext, features.to_pyarrow_listarray(data, ext))

    return __arrow_array__


class _FixOnImport:
    """A meta-path finder that only wraps the loader of ``datasets.features.features``."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != TARGET:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                break
        else:
            return None
        loader = spec.loader
        original = getattr(loader, "exec_module", None)
        if original is None:
            return spec

        def exec_module(module):
            original(module)
            fix_pandas_array_dtype(module)

        loader.exec_module = exec_module
        return spec


def install() -> None:
    """Called from the ``.pth`` file; never raises (a failing start-up hook would break every interpreter)."""
    try:
        if os.environ.get(DISABLE_VAR) == "1" or any(isinstance(f, _FixOnImport) for f in sys.meta_path):
            return
        module = sys.modules.get(TARGET)
        if module is not None:
            fix_pandas_array_dtype(module)
        else:
            sys.meta_path.insert(0, _FixOnImport())
    except Exception:  # noqa: BLE001
        pass
