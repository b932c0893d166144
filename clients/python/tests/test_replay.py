"""`python -m grvln replay` against vln-client replay on the same server and files:
the same trajectories, step for step, and the same metrics."""

from __future__ import annotations

import json
import subprocess
import sys

from grvln.r2r import Connectivity, load_r2r, score_trajectories

from conftest import CONNECTIVITY, run_vln_client

KEYS = ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw", "episodes")


def py_replay(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "grvln", "replay", *args, "--json"], capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1, out.stdout
    return json.loads(lines[0])


def rust_replay(*args: str) -> dict:
    return json.loads(run_vln_client("replay", *args, "--json").stdout.strip().splitlines()[-1])


def assert_same(py: dict, rs: dict, py_out, rs_out):
    assert set(KEYS) <= set(py), py
    for k in KEYS:
        assert py[k] == rs[k], (k, py[k], rs[k])
    assert py["steps"] == rs["steps"]
    a, b = json.loads(py_out.read_text()), json.loads(rs_out.read_text())
    assert [e["instr_id"] for e in a] == [e["instr_id"] for e in b]
    for x, y in zip(a, b):
        assert x == y, f"{x['instr_id']}: {x['trajectory']} != {y['trajectory']}"


def test_by_reference_200_val_unseen_episodes(server, val_unseen, tmp_path):
    py_out, rs_out = tmp_path / "py.json", tmp_path / "rs.json"
    common = ["--episodes", str(val_unseen), "--by-reference", "--limit", "200", "--concurrency", "8"]
    py = py_replay("--server", server.target, "--connectivity", str(CONNECTIVITY), *common, "--out", str(py_out))
    rs = rust_replay(
        "--server", f"http://{server.target}", "--connectivity", str(CONNECTIVITY), *common, "--out", str(rs_out)
    )
    assert py["episodes"] == 200 and py["sr"] > 0.3  # a trained model, not a random walk
    assert_same(py, rs, py_out, rs_out)
    # Each side scored its own trajectories (grvln.r2r in Python, vln-env in Rust): equal
    # trajectories and equal metrics check the two scorers against each other too.


def test_by_value_from_a_standard_tsv(server, val_unseen, benchmark_dir, tmp_path):
    # The episodes of three val_unseen scans, their features exported as a standard TSV.
    episodes = load_r2r(val_unseen)
    scans = sorted({e.scan for e in episodes})[:3]
    paths = [p for p in json.loads(val_unseen.read_text()) if p["scan"] in scans][:12]
    subset = tmp_path / "subset.json"
    subset.write_text(json.dumps(paths))
    tsv, store = tmp_path / "features.tsv", tmp_path / "features.store"
    run_vln_client(
        "features",
        "export",
        "--store",
        str(benchmark_dir / "features.f16.store"),
        "--out",
        str(tsv),
        "--scans",
        ",".join(scans),
    )
    run_vln_client("features", "convert", "--tsv", str(tsv), "--out", str(store))
    py_out, rs_out = tmp_path / "py.json", tmp_path / "rs.json"
    common = ["--episodes", str(subset), "--connectivity", str(CONNECTIVITY), "--concurrency", "4"]
    py = py_replay("--server", server.target, *common, "--features", str(tsv), "--out", str(py_out))
    rs = rust_replay("--server", f"http://{server.target}", *common, "--features", str(store), "--out", str(rs_out))
    assert py["episodes"] == len(paths) * 3
    assert_same(py, rs, py_out, rs_out)
    # and the same as by reference on the server's store
    ref_out = tmp_path / "ref.json"
    ref = py_replay("--server", server.target, *common, "--by-reference", "--out", str(ref_out))
    assert_same(py, ref, py_out, ref_out)


def test_scoring_a_submission_in_python(val_unseen, tmp_path):
    subset = tmp_path / "eps.json"
    subset.write_text(json.dumps(json.loads(val_unseen.read_text())[:10]))
    episodes = load_r2r(subset)
    conn = Connectivity.load_dir(CONNECTIVITY, {e.scan for e in episodes})
    # the reference paths score perfectly
    perfect = [{"instr_id": e.instr_id, "trajectory": [[v, 0.0, 0.0] for v in e.path]} for e in episodes]
    s, _ = score_trajectories(episodes, conn, perfect)
    assert (s.sr, s.spl, s.ne, s.ndtw) == (1.0, 1.0, 0.0, 1.0)
    # the first hop of each path, then a step back: vln-client's scorer gives the same figures
    walks = [
        {"instr_id": e.instr_id, "trajectory": [[v, 0.0, 0.0] for v in (e.path[0], e.path[1], e.path[0])]}
        for e in episodes
    ]
    sub = tmp_path / "walks.json"
    sub.write_text(json.dumps(walks))
    s, _ = score_trajectories(episodes, conn, walks)
    rs = json.loads(
        run_vln_client(
            "score",
            "--episodes",
            str(subset),
            "--connectivity",
            str(CONNECTIVITY),
            "--trajectories",
            str(sub),
            "--json",
        ).stdout
    )
    assert s.tl > 0
    for k in KEYS:
        assert abs(rs[k] - s.as_dict()[k]) < 1e-12, k
