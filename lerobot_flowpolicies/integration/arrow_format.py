"""A `datasets` format that reads fixed-shape numeric columns straight from their Arrow buffers.

Why: LeRobot formats every sample through `datasets`' per-value machinery (Arrow -> Python lists or a
NumPy extractor that deserialises each ``Array2D`` cell, then one ``torch.tensor`` per value). On our
recordings a sample's 1024x6 point cloud, 16x100x3 scene flow and calibration matrices went through it
for every frame, and that was the largest part of 3dfdp's data loading. Here a column whose type is a
number, a fixed-size list of numbers or an ``Array2D..5D`` of numbers becomes one NumPy reshape of its
buffer and one tensor when it holds at least MIN_VALUES_PER_ROW numbers per row; every other column (images, video timestamps' neighbours, strings, language rows)
goes through the formatter the dataset had before, LeRobot's transform or `datasets`' torch formatter.

The tensors are the ones that formatter returns, dtypes and container types included (integers as
int64, floats as float32, bools as bool; lists of per-row tensors where LeRobot's transform returns
lists), so LeRobot's code sees no difference (tests/test_lerobot_patches.py). The format is registered
when this module is imported, and a formatted dataset's pickled format arguments name a function of this
module, so a DataLoader worker started with ``spawn`` imports it (and registers the format) before it
reads a sample.
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import torch
from datasets.features.features import _ArrayXDExtensionType
from datasets.formatting import _register_formatter
from datasets.formatting.formatting import CustomFormatter, Formatter
from datasets.formatting.torch_formatter import TorchFormatter

FORMAT_TYPE = "flowpolicies_arrow"
MIN_VALUES_PER_ROW = (
    64  # columns with fewer values per row (states, actions, indices) keep the other formatter
)


def ensure_registered() -> None:
    """Registering happens on import; a dataset's format arguments hold this function so that unpickling
    one imports this module first."""


def _numeric_leaf(typ: pa.DataType) -> bool:
    return typ != pa.uint64() and (
        pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_boolean(typ)
    )


def plain_shape(typ: pa.DataType) -> tuple[int, ...] | None:
    """The per-row shape of a fixed-shape numeric column type, else None; decided from the type alone."""
    if isinstance(typ, _ArrayXDExtensionType):
        if any(d is None for d in typ.shape):
            return None
        leaf = typ.storage_type
        for _ in typ.shape:
            if not (
                pa.types.is_list(leaf) or pa.types.is_large_list(leaf) or pa.types.is_fixed_size_list(leaf)
            ):
                return None
            leaf = leaf.value_type
        return tuple(typ.shape) if _numeric_leaf(leaf) else None
    if pa.types.is_fixed_size_list(typ):
        return (typ.list_size,) if _numeric_leaf(typ.value_type) else None
    return () if _numeric_leaf(typ) else None


def plain_column_tensor(column: pa.ChunkedArray | pa.Array, float_dtype: torch.dtype) -> torch.Tensor | None:
    """(rows, *shape) tensor of a fixed-shape numeric column without nulls, else None (the caller's formatter)."""
    typ = column.type
    shape = plain_shape(typ)
    if shape is None:
        return None
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    if isinstance(typ, _ArrayXDExtensionType):
        chunks, typ = [c.storage for c in chunks], typ.storage_type
    values = pa.chunked_array(chunks, typ).combine_chunks() if len(chunks) != 1 else chunks[0]
    for _ in shape:
        if values.null_count:
            return None
        values = values.flatten()
    rows = len(column)
    if values.null_count or len(values) != rows * math.prod(shape):  # nulls, or ragged after all
        return None
    array = values.to_numpy(zero_copy_only=False).reshape(rows, *shape)
    leaf = values.type
    if pa.types.is_integer(leaf):
        dtype = torch.int64
    elif pa.types.is_floating(leaf):
        dtype = float_dtype
    else:
        dtype = torch.bool
    return torch.tensor(np.ascontiguousarray(array), dtype=dtype)


class ArrowColumnsFormatter(Formatter):
    """Plain columns from their buffers; the rest through ``transform`` (LeRobot's) or `datasets`' torch format."""

    def __init__(
        self, features=None, token_per_repo_id=None, transform=None, ensure_registered=None, **kwargs
    ):
        super().__init__(features=features, token_per_repo_id=token_per_repo_id)
        self.per_row_lists = transform is not None
        self.rest = (
            CustomFormatter(transform, features=features, token_per_repo_id=token_per_repo_id)
            if transform is not None
            else TorchFormatter(features=features, token_per_repo_id=token_per_repo_id, **kwargs)
        )
        # LeRobot's transform calls torch.tensor on Python floats (the default dtype); the torch format
        # asks for float32.
        self.float_dtype = torch.get_default_dtype() if transform is not None else torch.float32

    def _split(self, pa_table: pa.Table) -> tuple[dict[str, torch.Tensor], list[str]]:
        plain, rest = {}, []
        for name, typ in zip(pa_table.column_names, pa_table.schema.types, strict=True):
            shape = plain_shape(typ)
            # A handful of numbers is cheaper as Python values than as Arrow calls.
            tensor = (
                None
                if shape is None or math.prod(shape) < MIN_VALUES_PER_ROW
                else plain_column_tensor(pa_table.column(name), self.float_dtype)
            )
            if tensor is None:
                rest.append(name)
            else:
                plain[name] = tensor
        return plain, rest

    def format_row(self, pa_table: pa.Table) -> dict:
        plain, rest = self._split(pa_table)
        if not plain:
            return self.rest.format_row(pa_table)
        others = self.rest.format_row(pa_table.select(rest)) if rest else {}
        return {name: plain[name][0] if name in plain else others[name] for name in pa_table.column_names}

    def format_batch(self, pa_table: pa.Table) -> dict:
        plain, rest = self._split(pa_table)
        if not plain:
            return self.rest.format_batch(pa_table)
        others = self.rest.format_batch(pa_table.select(rest)) if rest else {}
        return {
            name: (list(plain[name].unbind(0)) if self.per_row_lists else plain[name])
            if name in plain
            else others[name]
            for name in pa_table.column_names
        }

    def format_column(self, pa_table: pa.Table):
        name = pa_table.column_names[0]
        tensor = plain_column_tensor(pa_table.column(name), self.float_dtype)
        if tensor is None:
            return self.rest.format_column(pa_table)
        return list(tensor.unbind(0)) if self.per_row_lists else tensor


def has_array_columns(schema: pa.Schema) -> bool:
    """Whether any column is one this format reads from its buffers (otherwise it would only add calls)."""
    return any(
        (shape := plain_shape(t)) is not None and math.prod(shape) >= MIN_VALUES_PER_ROW for t in schema.types
    )


def use_arrow_columns(hf_dataset, transform=None) -> None:
    """Format ``hf_dataset`` with ArrowColumnsFormatter, the rest of its columns by ``transform`` (None: torch)."""
    hf_dataset.set_format(FORMAT_TYPE, transform=transform, ensure_registered=ensure_registered)


_register_formatter(ArrowColumnsFormatter, FORMAT_TYPE)
