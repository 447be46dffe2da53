import os
import sys
import warnings

import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
warnings.filterwarnings("ignore", category=FutureWarning)

from trajgraph_ref.config import load_config  # noqa: E402

CONFIG_DIR = os.path.join(ROOT, "configs")
GOLDEN = ["golden_full", "golden_hg", "golden_mixed"]
REPO = os.path.dirname(os.path.dirname(ROOT))
WEIGHTS = os.path.join(REPO, "weights")
# The engine binary: $TRAJGRAPH (as in tools/interaction/*.sh) or the release build; tests that run it are skipped
# without it.
ENGINE = os.environ.get("TRAJGRAPH", os.path.join(REPO, "target", "release", "trajgraph"))
needs_engine = pytest.mark.skipif(not os.access(ENGINE, os.X_OK),
                                  reason=f"no engine binary at {ENGINE} (cargo build --release, or set TRAJGRAPH)")


def config(name):
    return load_config(os.path.join(CONFIG_DIR, name + ".json"))


def tiny_training_set(tmp_path, seeds):
    """A trainer's inputs in tmp_path: cfg.json (golden_hg without the map autoencoder, batches of 12 agents) and
    train/ with one random 8-agent scene per seed. Returns the parsed configuration."""
    import copy
    import json
    from trajgraph_ref.config import parse_config
    from trajgraph_ref.graphio import save_graph
    from trajgraph_ref.random_graph import random_graph
    raw = copy.deepcopy(config("golden_hg").raw)
    raw["variant"]["map_ae"] = False
    raw["train"]["batch"] = 12
    (tmp_path / "cfg.json").write_text(json.dumps(raw))
    cfg = parse_config(raw)
    os.makedirs(tmp_path / "train")
    for i, s in enumerate(seeds):
        save_graph(str(tmp_path / "train" / f"sample-{i:06d}.safetensors"), random_graph(cfg, s, agents=8, segments=40))
    return cfg


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
