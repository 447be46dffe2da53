"""PyTorch reference implementation of trajgraph's model contract (docs/model-config.md, docs/model.md)."""

import warnings

# torch_geometric (2.8) calls torch.jit.script at import, which torch 2.15 deprecates with a FutureWarning on every
# command; the reference never scripts a model, so that one warning is silenced (every other warning stays).
warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated", category=FutureWarning)

from .config import ConfigError, ModelConfig, load_config, parse_config
from .graphio import GraphError, load_graph, save_graph, validate_graph
from .model import TrajGraphModel, init_model

__all__ = ["ConfigError", "GraphError", "ModelConfig", "TrajGraphModel", "init_model", "load_config",
           "load_graph", "parse_config", "save_graph", "validate_graph"]
