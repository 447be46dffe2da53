#!/usr/bin/env python3
"""Every shell command block of README.md and docs/*.md, classified and, where it can run here, run.

A command block is a code block (indented by four spaces, or fenced without a language or as sh/bash/console)
with a line that starts with a command (trajgraph, cargo, python, make, tools/...). The line before each such
block must be one of these markers, so that no command block goes unchecked:

    <!-- doc-commands: run -->         run as it stands (on the shipped demo files) in a fresh directory
    <!-- doc-commands: data -->        the same, on the external data under $TRAJGRAPH_DATA; skipped with one
                                       line when it is absent, a failure when TRAJGRAPH_REQUIRE_DATA is set
    <!-- doc-commands: synopsis -->    a synopsis with placeholders; tools/demo/readme_commands.sh runs each
                                       command of it with concrete arguments
    <!-- doc-commands: manual WHY -->  not run by CI, for the reason given (hours of training, another target)

A block runs as one bash script (set -euo pipefail) in a new temporary directory that links the repository's
weights/, tools/, target/ and examples/; `trajgraph` is the built binary, `python` the reference's interpreter
($TRAJGRAPH_PYTHON, else the one running this script; tools/reference on PYTHONPATH). `cargo build ...` lines
are skipped (the test command has built the binary) and `cargo run --release -p trajgraph-tools --` runs the
built binary.

    tools/demo/doc_commands.py [--list] [--engine target/release/trajgraph]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COMMAND = re.compile(r"^(trajgraph|cargo|python3?|\.venv/bin/|make|tools/|D=|\$TRAJGRAPH_PYTHON)\b")
MARKER = re.compile(r"^<!-- doc-commands: (run|data|synopsis|manual)( [^>]*)?-->$")
SHELL_FENCES = {"", "sh", "bash", "console", "shell"}


@dataclass
class Block:
    path: Path
    line: int  # 1-based line of the block's first line
    lines: list[str]
    marker: str | None
    reason: str


def blocks_of(path: Path) -> list[Block]:
    text = path.read_text(encoding="utf-8").split("\n")
    out: list[Block] = []
    i = 0
    while i < len(text):
        line = text[i]
        start = i
        body: list[str] = []
        if line.startswith("```"):
            lang = line[3:].strip()
            i += 1
            while i < len(text) and not text[i].startswith("```"):
                body.append(text[i])
                i += 1
            i += 1
            if lang not in SHELL_FENCES:
                continue
        elif line.startswith("    ") and (start == 0 or text[start - 1].strip() == "" or MARKER.match(text[start - 1])):
            while i < len(text) and (text[i].startswith("    ") or (text[i].strip() == "" and i + 1 < len(text)
                                                                    and text[i + 1].startswith("    "))):
                body.append(text[i][4:])
                i += 1
        else:
            i += 1
            continue
        if not any(COMMAND.match(b.strip()) for b in body):
            continue
        prev = text[start - 1] if start > 0 else ""
        m = MARKER.match(prev.strip())
        out.append(Block(path, start + 1, body, m.group(1) if m else None, (m.group(2) or "").strip() if m else ""))
    return out


def script_of(block: Block, engine: Path) -> str:
    lines = []
    for raw in block.lines:
        s = raw.rstrip()
        if re.match(r"^cargo build\b", s.strip()):
            lines.append(f": skipped, built by the test command: {s.strip()!r}")
            continue
        s = re.sub(r"^(\s*)cargo run --release -p trajgraph-tools --", r"\1trajgraph", s)
        lines.append(s)
    py = os.environ.get("TRAJGRAPH_PYTHON") or sys.executable
    head = [
        "set -euo pipefail",
        f"trajgraph() {{ {shquote(str(engine))} \"$@\"; }}",
        f"python() {{ {shquote(py)} \"$@\"; }}",
        f"export PYTHONPATH={shquote(str(ROOT / 'tools' / 'reference'))}",
        "set -x",
    ]
    return "\n".join(head + lines) + "\n"


def shquote(s: str) -> str:
    return "'" + s.replace("'", "'\\''") + "'"


def data_dir() -> Path:
    return Path(os.environ.get("TRAJGRAPH_DATA") or ROOT.parent / "shared" / "data")


def run_block(block: Block, engine: Path) -> bool:
    where = f"{block.path.relative_to(ROOT)}:{block.line}"
    env = dict(os.environ)
    if block.marker == "data":
        d = data_dir()
        if not (d / "interaction").is_dir():
            if os.environ.get("TRAJGRAPH_REQUIRE_DATA"):
                print(f"FAILED: {where}: needs the external data (TRAJGRAPH_DATA), not found at {d}")
                return False
            print(f"SKIPPED: {where}: needs the external data; set TRAJGRAPH_DATA to the folder that holds it")
            return True
        env["TRAJGRAPH_DATA"] = str(d)
    with tempfile.TemporaryDirectory(prefix="trajgraph-doc-") as tmp:
        for name in ("weights", "tools", "target", "examples"):
            os.symlink(ROOT / name, Path(tmp) / name)
        r = subprocess.run(["bash", "-c", script_of(block, engine)], cwd=tmp, env=env,
                           capture_output=True, text=True)
    if r.returncode != 0:
        print(f"FAILED: {where} (exit {r.returncode})")
        print(r.stdout[-4000:], r.stderr[-4000:], sep="\n")
        return False
    print(f"ok: {where} ({sum(1 for l in block.lines if COMMAND.match(l.strip()))} commands)")
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true", help="list the blocks and their markers; run nothing")
    ap.add_argument("--engine", default=str(ROOT / "target" / "release" / "trajgraph"))
    a = ap.parse_args()
    files = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
    blocks = [b for f in files for b in blocks_of(f)]
    unmarked = [b for b in blocks if b.marker is None]
    manual_without_reason = [b for b in blocks if b.marker == "manual" and not b.reason]
    for b in blocks if a.list else []:
        print(f"{b.path.relative_to(ROOT)}:{b.line}: {b.marker or 'UNMARKED'} {b.reason}".rstrip())
    bad = 0
    for b in unmarked:
        print(f"FAILED: {b.path.relative_to(ROOT)}:{b.line}: a command block without a `<!-- doc-commands: ... -->` "
              f"marker on the line before it (run, data, synopsis or manual WHY)")
        bad += 1
    for b in manual_without_reason:
        print(f"FAILED: {b.path.relative_to(ROOT)}:{b.line}: `manual` needs a reason")
        bad += 1
    if a.list:
        return 1 if bad else 0
    engine = Path(a.engine).resolve()
    for b in blocks:
        if b.marker in ("run", "data") and not run_block(b, engine):
            bad += 1
    counts = {k: sum(1 for b in blocks if b.marker == k) for k in ("run", "data", "synopsis", "manual")}
    print(f"doc commands: {len(blocks)} blocks ({', '.join(f'{v} {k}' for k, v in counts.items())}), "
          f"{bad} failed")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
