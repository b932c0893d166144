"""Fixtures: real vln-server processes on ephemeral ports (the release binaries of the Rust
workspace), the benchmark world they and vln-client share, and the bundled graphs.

The binaries come from ``$VLN_BIN_DIR`` or ``<target>/release`` (``$CARGO_TARGET_DIR`` or the
repository's ``target``); build them first with ``cargo build --release --workspace --bins``.
The tests import the *installed* package (``pip install ./clients/python``), never the source
tree: conftest refuses to run from it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Optional

import pytest

import grvln

REPO = Path(__file__).resolve().parents[3]
SOURCE = REPO / "clients" / "python" / "src"

if Path(grvln.__file__).resolve().is_relative_to(SOURCE):
    raise RuntimeError(
        f"grvln was imported from the source tree ({grvln.__file__}); "
        "install it into a venv: pip install ./clients/python"
    )


def bin_dir() -> Path:
    if os.environ.get("VLN_BIN_DIR"):
        return Path(os.environ["VLN_BIN_DIR"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    return target / "release"


def binary(name: str) -> Path:
    path = bin_dir() / name
    if not path.is_file():
        pytest.fail(f"{path} is missing: run `cargo build --release --workspace --bins` first")
    return path


CONNECTIVITY = REPO / "data" / "r2r" / "connectivity"


class Server:
    """A vln-server process; its gRPC and metrics addresses are read from its JSON log."""

    def __init__(self, *args: str, env: Optional[dict] = None, listen: str = "127.0.0.1:0") -> None:
        self.args = list(args)
        self.log = tempfile.NamedTemporaryFile(prefix="vln-server-", suffix=".log", delete=False)
        cmd = [
            str(binary("vln-server")),
            "--listen",
            listen,
            "--metrics-listen",
            "127.0.0.1:0",
            "--log-format",
            "json",
            *self.args,
        ]
        full_env = {**os.environ, "RUST_LOG": "info", **(env or {})}
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, env=full_env)
        self.addr = self._wait_for("serving vln.v1.Navigator")
        self.metrics_addr = self._wait_for("metrics on")

    def _wait_for(self, message: str, seconds: float = 60.0) -> str:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            for line in Path(self.log.name).read_text().splitlines():
                if message in line:
                    try:
                        return json.loads(line)["fields"]["addr"]
                    except (ValueError, KeyError):
                        continue
            if self.proc.poll() is not None:
                raise RuntimeError(f"vln-server exited ({self.proc.returncode}):\n{self.log_text()}")
            time.sleep(0.05)
        raise RuntimeError(f"vln-server did not log {message!r} within {seconds} s:\n{self.log_text()}")

    @property
    def target(self) -> str:
        return self.addr

    @property
    def port(self) -> int:
        return int(self.addr.rsplit(":", 1)[1])

    def log_text(self) -> str:
        return Path(self.log.name).read_text()

    def metric(self, name: str) -> float:
        """The sum of a Prometheus counter or gauge over its labels."""
        import urllib.request

        with urllib.request.urlopen(f"http://{self.metrics_addr}/metrics", timeout=5) as r:
            text = r.read().decode()
        total = 0.0
        for line in text.splitlines():
            if line.startswith(name) and (len(line) == len(name) or line[len(name)] in " {"):
                total += float(line.rsplit(" ", 1)[1])
        return total

    def kill(self) -> None:
        """SIGKILL: the replica is lost with its sessions."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()
        os.unlink(self.log.name)


@pytest.fixture(scope="session")
def benchmark_dir() -> Path:
    """The benchmark world (episodes, feature store) that vln-client uses by default."""
    out = subprocess.run(
        [str(binary("vln-client")), "benchmark", "generate"], capture_output=True, text=True, timeout=600
    )
    if out.returncode != 0:
        pytest.fail(f"vln-client benchmark generate failed:\n{out.stderr}")
    base = Path(os.environ.get("VLN_BENCHMARK_DIR", REPO / ".cache"))
    world = base / "benchmark"
    assert (world / "features.f16.store").is_file(), out.stdout
    return world


@pytest.fixture(scope="session")
def server(benchmark_dir: Path) -> Iterator[Server]:
    """The bundled model with the benchmark's feature store (observations by reference too)
    and a resume secret."""
    s = Server(
        "--features", str(benchmark_dir / "features.f16.store"), "--resume-secret", "a-test-resume-secret-of-32-bytes"
    )
    yield s
    s.stop()


@pytest.fixture()
def start_server() -> Iterator:
    """Starts servers with extra flags; stops them after the test."""
    started: list[Server] = []

    def start(*args: str, env: Optional[dict] = None, listen: str = "127.0.0.1:0") -> Server:
        s = Server(*args, env=env, listen=listen)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


@pytest.fixture(scope="session")
def val_unseen(benchmark_dir: Path) -> Path:
    return benchmark_dir / "R2R_val_unseen.json"


def run_vln_client(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    out = subprocess.run([str(binary("vln-client")), *args], capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        raise AssertionError(f"vln-client {' '.join(args)} failed:\n{out.stderr}")
    return out
