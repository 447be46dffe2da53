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


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
