"""The ALOHA data-stack README section is rendered from its JSON, and a partial JSON still renders."""

from lerobot_flowpolicies.studies.aloha_data_stack import readme_section
from lerobot_flowpolicies.studies.data_stack import update_readme


def _result(**stages):
    return {
        "date": "2026-12-13",
        "machine": {"cpu": "Test CPU", "cores": 2},
        "commit": "0123456789abcdef",
        "command": "python -m lerobot_flowpolicies.studies.aloha_data_stack",
        **stages,
    }


def test_section_reports_ratio_acceptance_and_recordings():
    result = _result(
        step_time=[
            {
                "task": "AlohaTransferCube-v0",
                "stock_aloha_step_ms": 500.0,
                "aloha_3d": {"step_ms": 100.0},
                "speedup": 5.0,
            }
        ],
        expert_acceptance=[
            {"task": "AlohaTransferCube-v0", "control": "ee", "accepted": 97, "num_seeds": 100}
        ],
        recording=[
            {
                "repo_id": "local/x",
                "control": "joint",
                "episodes": 50,
                "frames": 12345,
                "frames_per_s": 9.5,
                "num_workers": 2,
                "load_average_at_start": 3.0,
                "flow_within_2mm": 0.961,
                "flow_points_checked": 4000,
                "action_dim": 14,
            }
        ],
        lerobot_check=[
            {
                "repo_id": "local/x",
                "commands": ["lerobot-train --policy.type=act"],
                "train_returncode": 0,
                "eval_returncode": 1,
                "train_wall_s": 30.0,
            }
        ],
    )
    text = readme_section(result)
    row = next(line for line in text.splitlines() if line.startswith("| AlohaTransferCube-v0"))
    assert row == "| AlohaTransferCube-v0 | 100.0 | 500.0 | 5.0x | 97/100 | - |"
    assert (
        "| `local/x` | joint | 50 | 12345 | 9.5 (2 workers, load 3.0) | 96.1% of 4000 | ok, action dim 14 |"
        in text
    )
    assert "(FAILED)" in text and "lerobot-train --policy.type=act" in text


def test_update_readme_replaces_only_the_marked_section(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("a\n<!-- aloha-data:start -->\nSTALE-TEXT\n<!-- aloha-data:end -->\nb\n")
    assert update_readme(readme_section(_result()), name="aloha-data", readme=readme)
    text = readme.read_text()
    assert text.startswith("a\n<!-- aloha-data:start -->\nMeasured 2026-12-13") and text.endswith(
        "<!-- aloha-data:end -->\nb\n"
    )
    assert "STALE-TEXT" not in text
    assert not update_readme("x", name="missing", readme=readme)
