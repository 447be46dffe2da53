import filecmp
import os

import numpy as np
from safetensors.numpy import load_file

from conftest import ROOT
from trajgraph_ref.cli import main

GOLDEN_DIR = os.path.join(os.path.dirname(os.path.dirname(ROOT)), "weights", "golden")

# PyTorch's CPU kernels round differently from one CPU to another (an AVX2 EPYC against the AVX-512 Xeon the
# fixtures were made on: at most 2.05e-6 x (1 + |r|) apart), so the reference's outputs are compared within ten
# times that, still 5 times tighter than the engine's parity tolerance (1e-4, tests/parity_golden.rs). Weights and
# graphs do not depend on the CPU and must match byte for byte.
OUTPUT_TOL = 2e-5


def test_golden_fixtures_regenerate_identically(tmp_path):
    assert main(["golden", "-o", str(tmp_path)]) == 0
    made = sorted(os.listdir(tmp_path))
    committed = sorted(f for f in os.listdir(GOLDEN_DIR) if f.endswith((".pt", ".safetensors")))
    # The .tgw files are the Rust converter's output (checked by tools/tests/convert.rs).
    assert made == committed
    for f in made:
        new, old = os.path.join(tmp_path, f), os.path.join(GOLDEN_DIR, f)
        if not f.endswith(".out.safetensors"):
            assert filecmp.cmp(new, old, shallow=False), f
            continue
        a, b = load_file(new), load_file(old)
        assert sorted(a) == sorted(b), f
        for k in a:
            assert a[k].shape == b[k].shape and a[k].dtype == b[k].dtype, (f, k)
            if a[k].size:
                err = np.max(np.abs(a[k].astype(np.float64) - b[k]) / (1.0 + np.abs(b[k].astype(np.float64))))
                assert err <= OUTPUT_TOL, (f, k, float(err))
