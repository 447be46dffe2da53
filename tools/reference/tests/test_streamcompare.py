"""`streamcompare`: the engine's streaming latency beside the reference's from-scratch forward, on the demo."""

import json
import os
import subprocess
import sys

import pytest

from conftest import CONFIG_DIR, ENGINE, ROOT, WEIGHTS, needs_engine


@needs_engine
@pytest.mark.parametrize("threads", [1, 2])
def test_streamcompare_on_the_demo_window(tmp_path, threads):
    out = tmp_path / "sc.json"
    env = dict(os.environ, PYTHONPATH=ROOT, PYTHONWARNINGS="ignore")
    r = subprocess.run([sys.executable, "-m", "trajgraph_ref", "streamcompare", "--engine", ENGINE,
                        "--map", os.path.join(WEIGHTS, "demo-map.osm"),
                        "--checkpoint", os.path.join(WEIGHTS, "demo.pt"),
                        "--config", os.path.join(CONFIG_DIR, "demo.json"),
                        "--tracks", os.path.join(WEIGHTS, "demo-tracks.csv"),
                        "--from-ms", "2000", "--to-ms", "6000", "--every", "10", "--threads", str(threads),
                        "--workdir", str(tmp_path / "work"), "--json", str(out)],
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PyTorch / engine" in r.stdout and "target (issue 10)" in r.stdout, r.stdout
    res = json.loads(out.read_text())
    e, p = res["engine"], res["pytorch"]
    # 2000..6000 ms at 10 Hz: 41 frames streamed; PyTorch from 4000 ms (the 2 s history full), every 10th.
    assert e["frames_streamed"] == 41 and e["warm_frames"] == 40
    # The engine ran on the threads asked for, and is judged against that thread count's target (5x, 10x).
    assert e["threads"] == threads and res["target"]["p99_ratio"] == {1: 5.0, 2: 10.0}[threads]
    assert p["frames"] == 3 and [f["t_ms"] for f in p["per_frame"]] == [4000, 5000, 6000]
    for k in ("p50_ms", "p99_ms", "max_ms"):
        assert e["total"][k] > 0 and p["total"][k] > 0
    assert e["stages"]["graph"]["p50_ms"] > 0 and e["stages"]["forward"]["p50_ms"] > 0
    assert res["ratio"]["p50"] > 0 and res["ratio"]["p99"] > 0
    assert all(f["agents"] > 0 and f["ms"] > 0 for f in p["per_frame"])
    # The work floor: the engine's counted matrix products at the FMA peak, and PyTorch's time against it.
    w = e["work"]
    assert w["peak_gflops"] > 0 and w["forward"]["macs_p50"] > 0, w
    assert 0 < w["encode_forward"]["floor_p50_ms"] <= w["encode_forward"]["floor_p99_ms"], w
    assert 0 < w["forward"]["efficiency_p50"], w
    assert "PyTorch / work floor" in r.stdout and "work floor:" in r.stdout, r.stdout
