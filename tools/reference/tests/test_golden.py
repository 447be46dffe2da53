import filecmp
import os

from conftest import ROOT
from trajgraph_ref.cli import main

GOLDEN_DIR = os.path.join(os.path.dirname(os.path.dirname(ROOT)), "weights", "golden")


def test_golden_fixtures_regenerate_byte_identically(tmp_path):
    assert main(["golden", "-o", str(tmp_path)]) == 0
    made = sorted(os.listdir(tmp_path))
    committed = sorted(f for f in os.listdir(GOLDEN_DIR) if f.endswith((".pt", ".safetensors")))
    # The .tgw files are the Rust converter's output (checked by tools/tests/convert.rs).
    assert made == committed
    for f in made:
        assert filecmp.cmp(os.path.join(tmp_path, f), os.path.join(GOLDEN_DIR, f), shallow=False), f
