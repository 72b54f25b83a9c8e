"""Official PyTorch TDCNet weights -> Flax variables (the command: ``tdcnet_jax.commands.convert``).

    python -m tdcnet_jax.convert --torch TransCG_checkpoint.7z --out checkpoints/transcg_official
    python -m tdcnet_jax.convert --torch checkpoint.tar --out DIR     # .tar / .pth / .pt / .npz

The mapping is by name: every used key of the official ``TDCNet(lambda_val=1, res=True)``
state_dict maps to one Flax leaf, with the layout changes below. Keys the official forward never
uses (``resnet.fc``, ``encoder.head``, ``encoder.norm``) are dropped by name, as are the
``num_batches_tracked`` counters; each ``relative_position_index`` buffer is checked against the
one this implementation computes, then dropped. Anything else missing or unexpected is refused
with its names.

Layouts: Conv2d (O, I, kH, kW) -> (kH, kW, I, O); grouped Conv2d (O, I/groups, kH, kW) -> (kH, kW,
I/groups, O); 1x1 Conv2d and Linear -> Dense (I, O); ConvTranspose2d (I, O, kH, kW) -> flax
``ConvTranspose`` layout ``w.transpose(2, 3, 0, 1)[::-1, ::-1]``; BatchNorm weight/bias/running_*
-> params scale/bias and batch_stats mean/var; LayerNorm weight -> scale.
"""

from __future__ import annotations

import pathlib
import re
import shutil
import tempfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from tdcnet_jax.checkpoints import model_files
from tdcnet_jax.errors import UserError
from tdcnet_jax.models import TDCNet, abstract_variables, model_config_dict
from tdcnet_jax.models.swin import relative_position_index

# The official model's settings that go with its weights (its configs; docs/preprocessing.md).
OFFICIAL_DATA_CONFIG = {
    "image_size": [240, 320],
    "depth_min": 0.0,
    "depth_max": 10.0,
    "depth_norm": 1.0,
}
UNUSED_PREFIXES = ("resnet.fc.", "encoder.head.", "encoder.norm.")

_LEAF_NAMES = {"kernel": "weight", "scale": "weight", "bias": "bias", "mean": "running_mean",
               "var": "running_var"}
_MODULE_RULES = [  # (flax module-path regex, torch module path), applied to the joined flax path
    (r"^resnet/(conv1|bn1)$", r"resnet.\1"),
    (r"^resnet/layer(\d)_(\d+)/(conv1|bn1|conv2|bn2)$", r"resnet.layer\1.\2.\3"),
    (r"^resnet/layer(\d)_(\d+)/downsample_conv$", r"resnet.layer\1.\2.downsample.0"),
    (r"^resnet/layer(\d)_(\d+)/downsample_bn$", r"resnet.layer\1.\2.downsample.1"),
    (r"^swin/patch_embed/(proj|norm)$", r"encoder.patch_embed.\1"),
    (r"^swin/layers_(\d)_downsample/(norm|reduction)$", r"encoder.layers.\1.downsample.\2"),
    (r"^swin/layers_(\d)_blocks_(\d+)/(norm1|norm2)$", r"encoder.layers.\1.blocks.\2.\3"),
    (r"^swin/layers_(\d)_blocks_(\d+)/attn/(qkv|proj)$", r"encoder.layers.\1.blocks.\2.attn.\3"),
    (r"^swin/layers_(\d)_blocks_(\d+)/attn$", r"encoder.layers.\1.blocks.\2.attn"),
    (r"^swin/layers_(\d)_blocks_(\d+)/(fc1|fc2)$", r"encoder.layers.\1.blocks.\2.mlp.\3"),
    (r"^fusion/MFFM(\d)/sa/conv$", r"decoder.MFFM\1.fusionmoudle.sa.sa"),
    (r"^fusion/MFFM(\d)/ca/fc1$", r"decoder.MFFM\1.fusionmoudle.ca.ca.0"),
    (r"^fusion/MFFM(\d)/ca/fc2$", r"decoder.MFFM\1.fusionmoudle.ca.ca.2"),
    (r"^fusion/MFFM(\d)/pa$", r"decoder.MFFM\1.fusionmoudle.pa.pa2"),
    (r"^fusion/MFFM(\d)/conv$", r"decoder.MFFM\1.fusionmoudle.conv"),
    (r"^decoder/up(\d)/conv1$", r"decoder.up\1._net.0"),
    (r"^decoder/up(\d)/bn1$", r"decoder.up\1._net.1"),
    (r"^decoder/up(\d)/conv2$", r"decoder.up\1._net.3"),
    (r"^decoder/up(\d)/bn2$", r"decoder.up\1._net.4"),
    (r"^decoder/up(\d)/up$", r"decoder.up\1.up_net.0"),
    (r"^decoder/up(\d)/up_bn$", r"decoder.up\1.up_net.1"),
    (r"^final/conv1$", "final.0"),
    (r"^final/bn$", "final.1"),
    (r"^final/conv2$", "final.3"),
]


class ConversionError(UserError):
    """An official checkpoint that cannot be read, or whose state_dict does not match the model
    (the message names the file or the offending keys)."""


def torch_name(path: tuple[str, ...]) -> str:
    """The official state_dict key of a Flax leaf path (e.g. ('resnet', 'bn1', 'mean'))."""
    module, leaf = "/".join(path[:-1]), path[-1]
    for pattern, replacement in _MODULE_RULES:
        if re.match(pattern, module):
            torch_module = re.sub(pattern, replacement, module)
            return f"{torch_module}.{_LEAF_NAMES.get(leaf, leaf)}"
    raise ConversionError(f"no official name for Flax parameter {'/'.join(path)}")


def _to_flax_layout(path: tuple[str, ...], value: np.ndarray, want: tuple[int, ...]) -> np.ndarray:
    if path[-1] == "kernel":
        if len(want) == 2:  # Linear (O, I) or 1x1 Conv2d (O, I, 1, 1) -> Dense (I, O)
            value = value.reshape(value.shape[0], -1).T
        elif path[-2] == "up":  # ConvTranspose2d (I, O, kH, kW)
            value = value.transpose(2, 3, 0, 1)[::-1, ::-1]
        else:  # Conv2d (O, I/groups, kH, kW)
            value = value.transpose(2, 3, 1, 0)
    return np.ascontiguousarray(value, dtype=np.float32)


def _some(names: list[str], shown: int = 8) -> str:
    return ", ".join(names[:shown]) + (f", ... ({len(names) - shown} more)"
                                       if len(names) > shown else "")


def from_torch_state_dict(state_dict: Mapping[str, Any], model: TDCNet | None = None) -> dict:
    """Maps an official state_dict (arrays or tensors by key) to ``{'params', 'batch_stats'}``.

    Raises ConversionError naming every missing key, unexpected key or shape mismatch.
    """
    model = model or TDCNet()
    sd = {k: np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v)
          for k, v in state_dict.items()}
    expected = {}
    for collection, tree in abstract_variables(model).items():
        for path, leaf in traverse_util.flatten_dict(tree).items():
            expected[torch_name(path)] = (collection, path, tuple(leaf.shape))

    errors, unexpected = [], []
    window = model.branch_options("swin")["window_size"]
    for key, value in sd.items():
        if key in expected:
            continue
        if key.startswith(UNUSED_PREFIXES) or key.endswith(".num_batches_tracked"):
            continue
        if key.endswith(".attn.relative_position_index"):
            if not np.array_equal(value, relative_position_index(window)):
                errors.append(f"{key}: does not match the window size {window}")
            continue
        unexpected.append(key)
    missing = sorted(k for k in expected if k not in sd)
    if missing:
        errors.append(f"missing keys ({len(missing)}): {_some(missing)}")
    if unexpected:
        errors.append(f"unexpected keys ({len(unexpected)}): {_some(sorted(unexpected))}")

    flat = {"params": {}, "batch_stats": {}}
    for key, (collection, path, want) in expected.items():
        if key not in sd:
            continue
        value = _to_flax_layout(path, sd[key], want)
        if value.shape != want:
            errors.append(f"{key}: shape {tuple(sd[key].shape)} does not fit Flax "
                          f"{'/'.join(path)} {want}")
            continue
        flat[collection][path] = jnp.asarray(value)
    if errors:
        raise ConversionError("state_dict does not match TDCNet: " + "; ".join(errors))
    return {c: traverse_util.unflatten_dict(f) for c, f in flat.items()}


def official_config(model: TDCNet | None = None) -> dict:
    """The checkpoint config stored with converted weights."""
    return {"model": model_config_dict(model or TDCNet()), "data": dict(OFFICIAL_DATA_CONFIG)}


# ---------------------------------------------------------------- reading official files


class InputFileError(ConversionError):
    """An official checkpoint file that cannot be read (the message names it and says why)."""


_INTERRUPTED = "the download was probably interrupted or saved wrongly: download it again"
_MAGIC = {b"PK\x03\x04": "a zip archive", b"7z\xbc\xaf\x27\x1c": "a 7z archive",
          b"\x93NUMPY": "a single .npy array", b"\x80": "a Python pickle"}


def _looks_like(path: pathlib.Path) -> str:
    """What the file's first bytes say it is (for messages)."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        return "the file is empty"
    text = head.lstrip().lower()
    if text.startswith((b"<!doctype html", b"<html", b"<?xml", b"<")):
        return "it is an HTML/XML page (a web page saved in place of the file?)"
    for magic, what in _MAGIC.items():
        if head.startswith(magic):
            return f"it starts like {what}"
    if len(head) > 262 and head[257:262] == b"ustar":
        return "it starts like a tar archive"
    return f"its first bytes are {head[:8]!r}"


def _refuse(path: pathlib.Path, what: str, error: BaseException | str) -> InputFileError:
    reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    if "pickled" in reason:  # numpy's advice to load it unsafely is not ours
        reason = "not an archive of arrays"
    return InputFileError(f"{path}: not a readable {what} ({reason}; {_looks_like(path)}); "
                          f"{_INTERRUPTED}")


def _load_torch_file(path: pathlib.Path) -> Mapping[str, Any]:
    try:
        import torch
    except ImportError as e:
        raise InputFileError(f"reading {path} needs PyTorch; install it with "
                             f"`pip install 'tdcnet_jax[torch]'` (or convert it to .npz "
                             f"elsewhere)") from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for bad files
        if "weights_only" in str(e) or "Unsupported global" in str(e):
            raise InputFileError(
                f"{path}: torch.load(weights_only=True) could not read it: it holds pickled "
                f"Python objects besides tensors, which are not unpickled (they could run "
                f"code); an official TDCNet checkpoint holds tensors only") from e
        raise InputFileError(
            f"{path}: torch.load(weights_only=True) could not read it "
            f"({str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}; "
            f"{_looks_like(path)}); the file must be an official TDCNet checkpoint (a dict "
            f"with 'model_state_dict' or a bare state_dict of tensors); {_INTERRUPTED}") from e
    if isinstance(obj, Mapping) and "model_state_dict" in obj:
        obj = obj["model_state_dict"]
    if not isinstance(obj, Mapping):
        raise InputFileError(f"{path} holds a {type(obj).__name__}, not a state_dict")
    bad = [k for k, v in obj.items() if not hasattr(v, "numpy")]
    if bad:
        raise InputFileError(f"{path}: state_dict entry {bad[0]!r} is a "
                             f"{type(obj[bad[0]]).__name__}, not a tensor")
    # Checkpoints saved from nn.DataParallel prefix every key with "module.".
    return {k.removeprefix("module."): v for k, v in obj.items()}


def _unpack_7z(path: pathlib.Path, into: pathlib.Path) -> pathlib.Path:
    try:
        import py7zr
    except ImportError as e:
        raise InputFileError(f"unpacking {path} needs py7zr (`pip install py7zr`), or unpack "
                             f"it yourself (`7z x {path.name}`) and pass the .tar inside") from e
    try:
        with py7zr.SevenZipFile(path, "r") as archive:
            archive.extractall(into)
    except Exception as e:  # py7zr: Bad7zFile, CrcError, EOFError, lzma errors, ...
        raise _refuse(path, ".7z archive", f"{type(e).__name__}: {e}") from e
    found = sorted(p for p in into.rglob("*") if p.suffix in (".tar", ".pth", ".pt", ".npz"))
    if not found:
        raise InputFileError(f"{path} holds no .tar/.pth/.pt/.npz checkpoint")
    return found[0]


def _load_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
    import zipfile

    try:
        f = np.load(path, allow_pickle=False)
        if not hasattr(f, "files"):
            raise InputFileError(f"{path}: holds one array, not an archive of arrays by "
                                 f"state_dict key (np.savez(path, **state_dict))")
        with f:
            out = {}
            for key in f.files:
                try:
                    out[key] = f[key]
                except ValueError as e:  # object arrays need pickle
                    raise InputFileError(
                        f"{path}: array {key!r} holds pickled Python objects, which are not "
                        f"loaded (they could run code); a state_dict .npz holds one numeric "
                        f"array per key") from e
    except InputFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, zipfile.LargeZipFile) as e:
        raise _refuse(path, ".npz archive", f"{type(e).__name__}: {e}") from e
    for key, value in out.items():
        if value.dtype.kind not in "fiub":
            raise InputFileError(f"{path}: array {key!r} has dtype {value.dtype}; expected "
                                 f"numbers (a state_dict .npz holds weights by key)")
    return out


def read_state_dict(path: str | pathlib.Path) -> Mapping[str, Any]:
    """Reads an official checkpoint: .tar/.pth/.pt (torch), .npz (arrays by key) or .7z.

    Raises InputFileError (one line naming the file and the likely cause) for a file that is
    missing, cut short, not of its kind, or holds something else than weights.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputFileError(f"checkpoint file {path} does not exist" if not path.exists()
                             else f"{path} is not a file")
    if path.suffix == ".7z":
        with tempfile.TemporaryDirectory() as tmp:
            return read_state_dict_loaded(_unpack_7z(path, pathlib.Path(tmp)))
    return read_state_dict_loaded(path)


def read_state_dict_loaded(path: pathlib.Path) -> Mapping[str, Any]:
    if path.suffix == ".npz":
        return _load_npz(path)
    return {k: np.asarray(v.numpy()) for k, v in _load_torch_file(path).items()}


def convert_file(source: str | pathlib.Path, out: str | pathlib.Path) -> int:
    """The official checkpoint file ``source`` as our model checkpoint in the folder ``out``
    (replacing it); returns the number of parameters.

    Written beside ``out``, then moved into place: an old checkpoint is replaced only by a
    complete new one. Raises InputFileError / ConversionError naming ``source``.
    """
    source, out = pathlib.Path(source), pathlib.Path(out)
    state_dict = read_state_dict(source)
    try:
        variables = from_torch_state_dict(state_dict)
    except ConversionError as e:
        raise ConversionError(f"{source}: {e}") from None
    config = official_config()
    config["source"] = str(source.resolve())
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        model_files.save_model(staging / "checkpoint", variables, config)
        if out.exists():
            shutil.rmtree(out)
        (staging / "checkpoint").rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return sum(x.size for x in jax.tree.leaves(variables["params"]))
