"""Saving and loading reference checkpoints (.pt state dicts and .safetensors)."""

from __future__ import annotations

import json
import os
import tempfile
from typing import Dict

import torch
from safetensors.torch import load_file, save_file

from .config import ModelConfig
from .model import TrajGraphModel
from .ptfile import save_reproducible


def state_dict_of(model: TrajGraphModel) -> Dict[str, torch.Tensor]:
    return {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}


def save_pt(model: TrajGraphModel, path: str) -> None:
    save_reproducible(model.state_dict(), path)


def save_safetensors(model: TrajGraphModel, cfg: ModelConfig, path: str) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".safetensors", dir=d)
    os.close(fd)
    try:
        save_file(state_dict_of(model), tmp, metadata={"trajgraph.config": json.dumps(cfg.raw, sort_keys=True)})
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class CheckpointError(ValueError):
    """A checkpoint that is no state dict or does not fit its configuration; the message names the first mismatched
    tensor."""


# A .pt may hold its state dict under one of these keys (training states, other trainers' checkpoints).
NESTED_KEYS = ("state_dict", "model")


def read_state_dict(path: str) -> tuple[Dict[str, torch.Tensor], str | None]:
    """The tensors of a .safetensors or .pt checkpoint, and the key they were nested under (None: a flat state dict,
    the only kind `trajgraph convert` reads)."""
    if path.endswith(".safetensors"):
        return load_file(path), None
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: not a state dict but a {type(obj).__name__}")
    for key in NESTED_KEYS:
        if isinstance(obj.get(key), dict):
            return obj[key], key
    return obj, None


def check_fit(model: TrajGraphModel, sd: Dict[str, torch.Tensor], source: str) -> None:
    """Raises CheckpointError naming the first tensor (in the model's order, then the file's) that is missing,
    unexpected or of another shape."""
    want = model.state_dict()
    problems = []
    for k, v in want.items():
        got = sd.get(k)
        if got is None:
            problems.append(f"{k} is missing from the checkpoint")
        elif not isinstance(got, torch.Tensor):
            problems.append(f"{k} is a {type(got).__name__}, not a tensor")
        elif tuple(got.shape) != tuple(v.shape):
            problems.append(f"{k} has shape {list(got.shape)} in the checkpoint, {list(v.shape)} in the configuration")
    problems += [f"{k} is in the checkpoint but not in the configuration's model" for k in sd if k not in want]
    if problems:
        more = f" (and {len(problems) - 1} more mismatched tensors)" if len(problems) > 1 else ""
        raise CheckpointError(f"{source} does not fit configuration {model.cfg.name!r}: {problems[0]}{more}")


def model_from_state_dict(cfg: ModelConfig, sd: Dict[str, torch.Tensor], source: str) -> TrajGraphModel:
    model = TrajGraphModel(cfg)
    check_fit(model, sd, source)
    model.load_state_dict(sd, strict=True)
    model.eval()
    return model


def load_checkpoint(cfg: ModelConfig, path: str) -> TrajGraphModel:
    """The model of a checkpoint (flat or nested, see read_state_dict) in eval mode; CheckpointError if it does not
    fit `cfg`."""
    sd, _ = read_state_dict(path)
    return model_from_state_dict(cfg, sd, path)
