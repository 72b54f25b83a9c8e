"""Builds the official PyTorch TDCNet at run time, for same-machine timing baselines.

The official code is read from a checkout or bare git mirror of XianghuiFan/TDCNet
into a temporary package; nothing of it is stored in this repository.
"""

from __future__ import annotations

import importlib
import pathlib
import subprocess
import sys
import tempfile

DEFAULT_OFFICIAL_REPO = "/work/.mirror/XianghuiFan+TDCNet/repo"
OFFICIAL_FILES = ("model.py", "resnet.py", "swin_transformer.py")


def read_official(repo: str, name: str) -> str:
    path = pathlib.Path(repo)
    if (path / "models" / name).is_file():  # a work tree
        return (path / "models" / name).read_text()
    try:  # a bare mirror
        return subprocess.run(["git", "-C", repo, "show", f"HEAD:models/{name}"], check=True,
                              capture_output=True, text=True).stdout
    except (subprocess.CalledProcessError, FileNotFoundError) as e:
        raise SystemExit(f"--official_repo {repo}: cannot read models/{name} ({e})") from e


def official_model_class(repo: str):
    """The official ``TDCNet`` class (needs torch and einops)."""
    tmp = tempfile.mkdtemp(prefix="tdcnet_official_")
    pkg = pathlib.Path(tmp) / "tdcnet_official_models"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in OFFICIAL_FILES:
        (pkg / name).write_text(read_official(repo, name))
    sys.path.insert(0, tmp)
    return importlib.import_module("tdcnet_official_models.model").TDCNet
