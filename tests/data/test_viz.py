import pytest

from tests.conftest import run_cli


@pytest.mark.slow
def test_viz_writes_rrd_and_png(metaworld_dataset, tmp_path):
    run_cli(
        [
            "flowpolicies-viz",
            "--repo_id=local/mw_test",
            f"--root={metaworld_dataset}",
            "--episode=1",
            "--snapshot_frame=3",
            f"--output_dir={tmp_path}",
        ],
        timeout=600,
    )
    rrd, png = tmp_path / "episode_1.rrd", tmp_path / "episode_1_frame_3.png"
    assert rrd.stat().st_size > 10_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import rerun as rr  # the recording must be readable back, not just a file of bytes

    if hasattr(rr, "dataframe"):
        recording = rr.dataframe.load_recording(str(rrd))
        assert "/world/point_cloud" in str(recording.schema())


def test_viz_rejects_missing_episode(metaworld_dataset, tmp_path, monkeypatch):
    from lerobot_flowpolicies.tools.viz import main

    argv = [
        "--repo_id=local/mw_test",
        f"--root={metaworld_dataset}",
        "--episode=7",
        f"--output_dir={tmp_path}",
    ]
    monkeypatch.setattr("sys.argv", ["flowpolicies-viz", *argv])  # the console script's main, in process
    with pytest.raises(ValueError, match=r"episode 7 does not exist: local/mw_test has episodes 0\.\.1"):
        main()


def test_viz_says_no_dataset_is_there(tmp_path, monkeypatch):
    """A --root without a dataset is named as such (LeRobot would fall back to the Hub, offline)."""
    from lerobot_flowpolicies.tools.viz import check_local_dataset, main

    missing = tmp_path / "no_such_dataset"
    argv = ["--repo_id=local/x", f"--root={missing}", f"--output_dir={tmp_path}"]
    monkeypatch.setattr("sys.argv", ["flowpolicies-viz", *argv])
    with pytest.raises(FileNotFoundError) as err:
        main()
    assert f"--root={missing}: no such folder" in str(err.value) and "offline" not in str(err.value).lower()
    with pytest.raises(
        FileNotFoundError, match=f"--root={tmp_path} is not a LeRobot dataset: .*info.json does not exist"
    ):
        check_local_dataset("local/x", str(tmp_path))
