"""The analysis scripts' shared CLI: argument errors are explained, results land where asked."""

import json

import pytest

from lerobot_flowpolicies.integration.checkpoint_cli import (
    dataset_options,
    emit_json,
    int_list,
    parse_checkpoint_args,
)


def test_parse_checkpoint_args(capsys):
    ckpt, opts = parse_checkpoint_args(["ck", "--dataset.root=/d", "--episodes=1,2", "--note=a=b"], "usage")
    assert ckpt == "ck" and opts == {"dataset.root": "/d", "episodes": "1,2", "note": "a=b"}
    assert int_list(opts["episodes"]) == [1, 2] and int_list(None) is None
    assert dataset_options(opts, batch_size=8) == {
        "dataset_root": "/d",
        "repo_id": "local/dataset",
        "episodes": [1, 2],
        "max_frames": None,
        "batch_size": 8,
        "seed": 0,
        "device": "cpu",
    }
    with pytest.raises(SystemExit) as e:
        parse_checkpoint_args(["--dataset.root=/d"], "usage: CKPT --dataset.root=DIR")
    assert e.value.code == 2 and "usage: CKPT" in capsys.readouterr().err
    with pytest.raises(SystemExit, match=r"--key=value, got \['episodes'\]"):
        parse_checkpoint_args(["ck", "--dataset.root=/d", "episodes"], "usage")
    with pytest.raises(SystemExit, match="--dataset.root=DIR .* is required"):
        parse_checkpoint_args(["ck", "--episodes=1"], "usage")


def test_emit_json_prints_and_writes(tmp_path, capsys):
    out = tmp_path / "r.json"
    emit_json({"a": 1.5}, {"output": str(out)})
    assert json.loads(capsys.readouterr().out) == {"a": 1.5} == json.loads(out.read_text())
