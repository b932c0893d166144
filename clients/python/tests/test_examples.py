"""The examples run against a real server."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import CONNECTIVITY

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(*args: str) -> str:
    out = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_the_ten_line_loop(server):
    lines = run(str(EXAMPLES / "episode_loop.py"), server.target).splitlines()
    assert lines and lines[0].startswith("step 1:")
    assert (EXAMPLES / "episode_loop.py").read_text().count("\n") <= 20


def test_the_upstream_agent_pattern(server, val_unseen):
    out = run(
        str(EXAMPLES / "upstream_agent.py"),
        "--server",
        server.target,
        "--episodes",
        str(val_unseen),
        "--connectivity",
        str(CONNECTIVITY),
        "--limit",
        "2",
    ).splitlines()
    assert len(out) == 2 and all(" moves, " in line for line in out), out
