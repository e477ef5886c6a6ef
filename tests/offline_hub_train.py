"""Run the real ``lerobot-train`` with the Hub upload boundary replaced by a local folder.

    python tests/offline_hub_train.py HUB_DIR <lerobot-train args...>

LeRobot's push path (policy, preprocessor and postprocessor) reaches the network in three calls:
``HfApi.create_repo``, ``HfApi.upload_folder`` and ``RepoCard.validate`` (the model card's YAML check).
Here the uploads copy each folder into ``HUB_DIR/<repo_id>`` and the card check is skipped, so the test
can check what would have been pushed and load it back as a Hub-layout folder.
"""

import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import huggingface_hub
import huggingface_hub.repocard

hub_dir = Path(sys.argv.pop(1))


def create_repo(self, repo_id, **kwargs):
    (hub_dir / repo_id).mkdir(parents=True, exist_ok=True)
    return SimpleNamespace(repo_id=repo_id)


def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, **kwargs):
    dest = hub_dir / repo_id
    for path in Path(folder_path).rglob("*"):
        if path.is_file():
            target = dest / path.relative_to(folder_path)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
    return SimpleNamespace(repo_url=SimpleNamespace(url=f"file://{dest}"), commit_url=f"file://{dest}")


huggingface_hub.HfApi.create_repo = create_repo
huggingface_hub.HfApi.upload_folder = upload_folder
huggingface_hub.repocard.RepoCard.validate = lambda self, repo_type=None: None

from lerobot.scripts.lerobot_train import main  # noqa: E402

sys.exit(main())
