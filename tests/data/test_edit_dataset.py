"""LeRobot's own dataset tools on a `flowpolicies-record` dataset: every `lerobot-edit-dataset` operation works
and keeps the 3D columns (point cloud, calibration, scene flow) value for value.

Without the `datasets` fix (``_flowpolicies_startup``) delete_episodes and split crash in pandas with
"'PandasArrayExtensionDtype' object has no attribute 'v'", modify_tasks in pyarrow with "Did not pass
numpy.dtype object", and a merge of recordings with different frame counts in pandas with "Shape of passed
values is (2, 14), indices imply (157, 14)".
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from tests.conftest import run_cli

ARRAY_COLUMNS = (
    "observation.point_cloud",
    "observation.intrinsics.corner2",
    "observation.extrinsics.corner2",
    "observation.scene_flow.query_points",
    "observation.scene_flow.displacements",
    "observation.scene_flow.valid",
)


def frames(root: Path) -> dict[str, np.ndarray]:
    """Every data file's array columns and episode/frame indices, in (episode, frame) order."""
    tables = [pq.read_table(p) for p in sorted((root / "data").glob("**/*.parquet"))]
    cols = ("episode_index", "frame_index", *[c for c in ARRAY_COLUMNS if c in tables[0].column_names])
    out = {
        c: np.concatenate([np.asarray(t.column(c).to_pylist(), dtype=np.float64) for t in tables])
        for c in cols
    }
    order = np.lexsort((out["frame_index"], out["episode_index"]))
    return {c: v[order] for c, v in out.items()}


def assert_same_frames(got: dict, want: dict, columns=ARRAY_COLUMNS):
    assert len(got["frame_index"]) == len(want["frame_index"])
    np.testing.assert_array_equal(got["frame_index"], want["frame_index"])
    for c in columns:
        np.testing.assert_array_equal(got[c], want[c], err_msg=c)


def episode(data: dict, index: int) -> dict:
    keep = data["episode_index"] == index
    return {c: v[keep] for c, v in data.items()}


def only_task(root: Path) -> str:
    (task,) = pq.read_table(root / "meta" / "tasks.parquet").to_pandas().index
    return task


def frame_tasks(root: Path) -> list[str]:
    """Every frame's task string, in (episode, frame) order, through the data files' task_index."""
    tasks = pq.read_table(root / "meta" / "tasks.parquet").to_pandas()
    names = dict(zip(tasks["task_index"], tasks.index))
    tables = [
        pq.read_table(p, columns=["episode_index", "frame_index", "task_index"])
        for p in sorted((root / "data").glob("**/*.parquet"))
    ]
    rows = sorted(
        (e, f, t) for tb in tables for e, f, t in zip(*(tb.column(c).to_pylist() for c in tb.column_names))
    )
    return [names[t] for _, _, t in rows]


def edit(*args: str) -> str:
    return run_cli(["lerobot-edit-dataset", *args], timeout=600).stdout


def edit_in_one_process(calls: list[list[str]]) -> str:
    """Several `lerobot-edit-dataset` calls through its own ``main`` in one interpreter (one LeRobot import);
    returns their stdout."""
    script = textwrap.dedent("""
        import json, sys
        from lerobot.scripts.lerobot_edit_dataset import main
        for argv in json.loads(sys.argv[1]):
            sys.argv = ["lerobot-edit-dataset", *argv]
            main()
    """)
    proc = subprocess.run(
        [sys.executable, "-c", script, json.dumps(calls)],
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ),
    )
    assert proc.returncode == 0, proc.stderr[-6000:]
    return proc.stdout


def test_every_edit_dataset_operation_keeps_the_3d_columns(metaworld_dataset, tmp_path):
    src = metaworld_dataset
    source = frames(src)
    assert set(np.unique(source["episode_index"])) == {0, 1}
    ds = ["--repo_id=local/mw_test", f"--root={src}"]

    # the console script itself once, then the other operations batched in one process
    edit(
        *ds,
        "--new_repo_id=local/del",
        f"--new_root={tmp_path / 'del'}",
        "--operation.type=delete_episodes",
        "--operation.episode_indices=[0]",
    )
    renamed = episode(source, 1)
    renamed["episode_index"] = np.zeros_like(renamed["episode_index"])
    assert_same_frames(frames(tmp_path / "del"), renamed)

    tasks_copy = tmp_path / "tasks"
    shutil.copytree(src, tasks_copy)
    # merge: two recordings of different lengths (2 episodes and 1) and tasks, what a multitask protocol merges;
    # upstream `datasets` concatenated their 3D columns only when the files had the same number of frames
    out = edit_in_one_process(
        [
            [
                *ds,
                f"--new_root={tmp_path / 'split'}",
                "--operation.type=split",
                '--operation.splits={"a":[0],"b":[1]}',
            ],
            [
                "--repo_id=local/mw_test",
                f"--root={tasks_copy}",
                "--operation.type=modify_tasks",
                "--operation.new_task=open the drawer",
            ],
            [
                "--new_repo_id=local/merged",
                f"--new_root={tmp_path / 'merged'}",
                "--operation.type=merge",
                "--operation.repo_ids=[local/mw_test_tasks,local/mw_test_b]",
                f"--operation.roots=[{tasks_copy},{tmp_path / 'split' / 'b'}]",
            ],
            [
                *ds,
                "--new_repo_id=local/removed",
                f"--new_root={tmp_path / 'removed'}",
                "--operation.type=remove_feature",
                "--operation.feature_names=[observation.scene_flow.valid]",
            ],
            [
                *ds,
                "--new_repo_id=local/stats",
                f"--new_root={tmp_path / 'stats'}",
                "--operation.type=recompute_stats",
            ],
            [*ds, "--operation.type=info", "--operation.show_features=true"],
        ]
    )
    assert "Total episode: 2" in out and '"observation.scene_flow.displacements"' in out

    for name, ep in (("a", 0), ("b", 1)):
        part = episode(source, ep)
        part["episode_index"] = np.zeros_like(part["episode_index"])
        assert_same_frames(frames(tmp_path / "split" / name), part)
    original_task = only_task(src)
    assert original_task != "open the drawer"
    third = episode(source, 1)
    third["episode_index"] = np.full_like(third["episode_index"], 2)
    want = {c: np.concatenate([source[c], third[c]]) for c in source}
    merged = frames(tmp_path / "merged")
    assert_same_frames(merged, want)
    np.testing.assert_array_equal(merged["episode_index"], want["episode_index"])
    assert frame_tasks(tmp_path / "merged") == (
        ["open the drawer"] * int((source["episode_index"] < 2).sum())
        + [original_task] * len(third["frame_index"])
    )
    removed = frames(tmp_path / "removed")
    assert "observation.scene_flow.valid" not in removed
    assert_same_frames(removed, source, [c for c in ARRAY_COLUMNS if c != "observation.scene_flow.valid"])
    info = json.loads((tmp_path / "removed" / "meta" / "info.json").read_text())
    assert "observation.scene_flow.valid" not in info["features"]
    assert info["features"]["observation.point_cloud"]["shape"] == [512, 6]
    assert_same_frames(frames(tasks_copy), source)
    tasks = pq.read_table(tasks_copy / "meta" / "tasks.parquet").to_pandas()
    assert list(tasks.index) == ["open the drawer"]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rewritten = LeRobotDataset("local/mw_test", root=tasks_copy)[5]  # a file pandas wrote loads as before
    np.testing.assert_array_equal(
        rewritten["observation.point_cloud"].numpy(), source["observation.point_cloud"][5]
    )
    assert rewritten["task"] == "open the drawer"
    assert_same_frames(frames(tmp_path / "stats"), source)
    stats = json.loads((tmp_path / "stats" / "meta" / "stats.json").read_text())
    cloud = source["observation.point_cloud"].reshape(-1, 6)
    np.testing.assert_allclose(
        np.asarray(stats["observation.point_cloud"]["max"]).reshape(-1, 6).max(axis=0),
        cloud.max(axis=0),
        rtol=1e-6,
    )


def test_the_fix_is_on_at_interpreter_start_and_has_an_off_switch():
    """The .pth hook fixes `datasets` in processes that never import the plugin; the switch keeps upstream's."""
    code = (
        "from datasets.features.features import PandasArrayExtensionDtype as D, PandasArrayExtensionArray as A\n"
        "import _flowpolicies_startup as s; print(repr(D._metadata), s.concat_keeps_rows(A))"
    )

    def fixed(**env) -> str:
        proc = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={**os.environ, **env},
            cwd="/",
        )
        return proc.stdout.strip()

    assert fixed() == "('value_type',) True"
    assert fixed(FLOWPOLICIES_DISABLE_PANDAS_ARRAY_PATCH="1") == "'value_type' False"


def test_fix_pandas_array_dtype_makes_a_string_metadata_a_tuple():
    from _flowpolicies_startup import fix_pandas_array_dtype

    class Dtype:
        _metadata = "value_type"

    module = types.SimpleNamespace(PandasArrayExtensionDtype=Dtype)
    assert fix_pandas_array_dtype(module) is True and Dtype._metadata == ("value_type",)
    assert fix_pandas_array_dtype(module) is False  # already fixed (or fixed upstream): untouched
    assert fix_pandas_array_dtype(types.SimpleNamespace()) is False


def test_fixed_pandas_arrays_convert_back_to_the_datasets_extension_type():
    """What ``DataFrame.to_parquet`` does with a column read from one of our files: the same type and values."""
    import pandas as pd
    import pyarrow as pa
    from datasets.features.features import Array3DExtensionType, PandasArrayExtensionArray

    data = np.arange(2 * 16 * 5 * 3, dtype=np.float32).reshape(2, 16, 5, 3)
    table = pa.Table.from_pandas(pd.DataFrame({"flow": pd.Series(PandasArrayExtensionArray(data))}))
    column = table.column("flow")
    assert isinstance(column.type, Array3DExtensionType) and column.type.shape == (16, 5, 3)
    np.testing.assert_array_equal(np.asarray(column.to_pylist(), dtype=np.float32), data)
    back = table.to_pandas()["flow"]
    assert back.dtype == back.dtype and len({back.dtype, back.dtype}) == 1  # __eq__ / __hash__ work


def test_fixed_pandas_arrays_concatenate_parts_of_different_lengths():
    """``pd.concat`` of two files' 3D columns (1 and 2 frames): 3 rows, in order; other parts keep upstream's."""
    import pandas as pd
    from datasets.features.features import PandasArrayExtensionArray

    first = np.arange(1 * 4 * 3, dtype=np.float32).reshape(1, 4, 3)
    second = -np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3)
    joined = pd.concat(
        [pd.DataFrame({"cloud": pd.Series(PandasArrayExtensionArray(d))}) for d in (first, second)],
        ignore_index=True,
    )
    assert joined.shape == (3, 1)
    np.testing.assert_array_equal(np.asarray(joined["cloud"].array._data), np.concatenate([first, second]))
    np.testing.assert_array_equal(joined["cloud"][2], second[1])

    other = PandasArrayExtensionArray(np.zeros((2, 5, 3), dtype=np.float32))  # trailing shape differs
    mixed = PandasArrayExtensionArray._concat_same_type([PandasArrayExtensionArray(first), other])
    assert mixed._data.dtype == object and len(mixed) == 2  # upstream's result, unchanged
