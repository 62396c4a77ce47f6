"""Run LeRobot's own `lerobot-train` with the Hugging Face Hub replaced by a local folder.

`--policy.push_to_hub=true` makes lerobot-train call, through `huggingface_hub.HfApi`,
`create_repo` + `upload_folder` once for the policy (weights, config, README model card, train
config; `PreTrainedPolicy.push_model_to_hub`) and once each for the pre- and postprocessor
(`HubMixin.push_to_hub`), and `ModelCard.validate` posts the card's YAML to the Hub. Those three
methods are the network boundary: here they are patched so that every upload is copied, with the
same allow/ignore filtering the Hub client applies, into `<capture_dir>/<repo_id>/` (later commits
add to earlier ones, as on the Hub), each commit is appended to `<capture_dir>/commits.jsonl`, and
each returns the kind of object the real call returns. The train entry point itself is unchanged.
With `FLOWPOLICIES_STEP_LOG` set, every step is also recorded as `record_train.py` does.

    python -m tests.production.hub_capture CAPTURE_DIR --policy.type=3dfdp --policy.push_to_hub=true ...
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

from huggingface_hub import CommitInfo, HfApi, ModelCardData
from huggingface_hub.hf_api import RepoUrl
from huggingface_hub.repocard import RepoCard
from huggingface_hub.utils import filter_repo_objects

ENDPOINT = "https://huggingface.co"


def install(capture_dir: Path) -> None:
    capture_dir.mkdir(parents=True, exist_ok=True)
    log = capture_dir / "commits.jsonl"

    def create_repo(self, repo_id: str, *, private=None, exist_ok=False, repo_type=None, **kwargs):
        (capture_dir / repo_id).mkdir(parents=True, exist_ok=True)
        return RepoUrl(f"{ENDPOINT}/{repo_id}", endpoint=ENDPOINT)

    def upload_folder(
        self,
        *,
        repo_id,
        folder_path,
        commit_message=None,
        repo_type=None,
        allow_patterns=None,
        ignore_patterns=None,
        path_in_repo=None,
        **kwargs,
    ):
        src = Path(folder_path)
        files = sorted(str(p.relative_to(src)) for p in src.rglob("*") if p.is_file())
        kept = list(
            filter_repo_objects(files, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns)
        )
        dest = capture_dir / repo_id / (path_in_repo or "")
        for rel in kept:
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / rel, dest / rel)
        oid = hashlib.sha1("\n".join(kept).encode() + (commit_message or "").encode()).hexdigest()
        with log.open("a") as f:
            f.write(
                json.dumps(
                    {"repo_id": repo_id, "repo_type": repo_type, "message": commit_message, "files": kept}
                )
                + "\n"
            )
        return CommitInfo(
            commit_url=f"{ENDPOINT}/{repo_id}/commit/{oid}",
            commit_message=commit_message or "",
            commit_description="",
            oid=oid,
            _endpoint=ENDPOINT,
        )

    def validate(self, repo_type=None):
        """Offline stand-in for the Hub's YAML check: the metadata must parse back into card data."""
        ModelCardData(**RepoCard(str(self)).data.to_dict())

    HfApi.create_repo = create_repo
    HfApi.upload_folder = upload_folder
    RepoCard.validate = validate


def main() -> None:
    capture_dir, train_args = Path(sys.argv[1]), sys.argv[2:]
    install(capture_dir)
    if os.environ.get("FLOWPOLICIES_STEP_LOG"):  # the resume tests read this run's steps as well
        from tests.production.record_train import install_step_recorder

        install_step_recorder()
    # what the console script would see, so the model card records the command as users type it
    sys.argv = [str(Path(sys.executable).parent / "lerobot-train"), *train_args]
    from lerobot.scripts.lerobot_train import main as train_main

    train_main()


if __name__ == "__main__":
    main()
