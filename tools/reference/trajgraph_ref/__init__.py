"""PyTorch reference implementation of trajgraph's model contract (docs/model-config.md, MODEL.md)."""

from .config import ConfigError, ModelConfig, load_config, parse_config
from .graphio import GraphError, load_graph, save_graph, validate_graph
from .model import TrajGraphModel, init_model

__all__ = ["ConfigError", "GraphError", "ModelConfig", "TrajGraphModel", "init_model", "load_config",
           "load_graph", "parse_config", "save_graph", "validate_graph"]
