"""The hostile-checkpoint corpus is reproducible, and its code-execution payloads are real: Python's own unpickler
runs them (in a throw-away directory), which is exactly what the Rust converter must never do. (The NEWOBJ files
only construct objects, which runs no code by itself; the converter refuses them all the same.)"""

import filecmp
import io
import os
import subprocess
import sys
import zipfile

import pytest

from conftest import ROOT
from trajgraph_ref.hostile import MARKER, write_corpus

CORPUS = os.path.join(os.path.dirname(os.path.dirname(ROOT)), "tools", "tests", "data", "hostile")


def test_corpus_regenerates_byte_identically(tmp_path):
    write_corpus(str(tmp_path))
    assert sorted(os.listdir(tmp_path)) == sorted(os.listdir(CORPUS))
    for f in os.listdir(tmp_path):
        assert filecmp.cmp(os.path.join(tmp_path, f), os.path.join(CORPUS, f), shallow=False), f


@pytest.mark.parametrize("name", ["reduce_os_system.pt", "reduce_builtins_eval.pt", "inst_os_system.pt",
                                  "obj_os_system.pt"])
def test_payloads_execute_under_pickle(tmp_path, name):
    with open(os.path.join(CORPUS, name), "rb") as f:
        pkl = zipfile.ZipFile(io.BytesIO(f.read())).read("archive/data.pkl")
    (tmp_path / "p.pkl").write_bytes(pkl)
    code = "import pickle, time; r = pickle.loads(open('p.pkl', 'rb').read()); getattr(r, 'wait', lambda: None)()"
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, timeout=60)
    assert (tmp_path / MARKER).exists(), f"{name}: the payload did not run under pickle.loads"
