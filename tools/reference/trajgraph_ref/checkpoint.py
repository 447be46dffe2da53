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


def load_checkpoint(cfg: ModelConfig, path: str) -> TrajGraphModel:
    if path.endswith(".safetensors"):
        sd = load_file(path)
    else:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    model = TrajGraphModel(cfg)
    model.load_state_dict(sd, strict=True)
    model.eval()
    return model
