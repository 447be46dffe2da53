"""What a user sees from the reference's commands: `init` says what it wrote, and no FutureWarning from
torch_geometric's import-time torch.jit.script appears on any command."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(*args, tmp):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("PYTHONWARNINGS", None)  # CI silences warnings globally; this test is about them
    return subprocess.run([sys.executable, "-m", "trajgraph_ref", *args], cwd=tmp, env=env,
                          capture_output=True, text=True, timeout=300)


def test_init_reports_what_it_wrote_and_warns_nothing(tmp_path):
    r = run("init", "--config", str(ROOT / "configs" / "golden_hg.json"), "--seed", "3", "-o", "m.pt",
            "--safetensors", "m.safetensors", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr == "", r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("m.pt: ") and "parameters of config golden_hg, seed 3" in lines[0], r.stdout
    assert lines[1].startswith("m.safetensors: "), r.stdout
    assert (tmp_path / "m.pt").stat().st_size > 0 and (tmp_path / "m.safetensors").stat().st_size > 0
