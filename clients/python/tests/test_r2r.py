"""grvln.r2r against hand-worked examples (the same cases crates/vln-env checks by hand)."""

from __future__ import annotations

import gzip
import json
import math

import numpy as np
import pytest

from grvln.r2r import (
    Connectivity,
    FeatureTsv,
    ScanGraph,
    Walker,
    closest_view,
    dtw,
    load_r2r,
    navigable,
    parse_r2r,
    score_episode,
    tsv_line,
    view_elevation,
    view_heading,
)


def connectivity_json(ids, positions, edges) -> str:
    n = len(ids)
    nodes = []
    for i, (vid, (x, y, z)) in enumerate(zip(ids, positions)):
        unob = [False] * n
        for a, b in edges:
            if a == i:
                unob[b] = True
        pose = [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]
        nodes.append({"image_id": vid, "pose": pose, "included": True, "unobstructed": unob, "height": 1.5})
    return json.dumps(nodes)


def line() -> ScanGraph:
    """a(0) - b(2) - c(4) - d(6) along x, and a spur b - e(2, 3) of length 3."""
    return ScanGraph.from_json(
        "line",
        connectivity_json(
            ["a", "b", "c", "d", "e"],
            [(0, 0, 0), (2, 0, 0), (4, 0, 0), (6, 0, 0), (2, 3, 0)],
            [(0, 1), (1, 2), (2, 3), (1, 4)],
        ),
    )


A, B, C, D, E = range(5)


def test_perfect_and_detour_scores_by_hand():
    g = line()
    s = score_episode(g, [A, B, C, D], [A, B, C, D])
    assert (s.tl, s.ne, s.osr, s.sr, s.spl, s.ndtw, s.sdtw) == (6.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    # a b e b c d: TL 12, SPL 6/12; DTW 3 (b-e) -> nDTW exp(-3 / 12)
    s = score_episode(g, [A, B, C, D], [A, B, E, B, C, D])
    assert math.isclose(s.tl, 12.0) and math.isclose(s.spl, 0.5)
    assert math.isclose(s.ndtw, math.exp(-0.25)) and math.isclose(s.sdtw, math.exp(-0.25))


def test_thresholds_and_oracle_by_hand():
    g = line()
    s = score_episode(g, [A, B, C, D], [A, B])
    assert (s.tl, s.ne, s.sr, s.osr, s.spl) == (2.0, 4.0, 0.0, 0.0, 0.0)
    assert math.isclose(s.ndtw, math.exp(-0.5))
    s = score_episode(g, [B, E], [B])  # NE = 3 exactly: not a success (strict)
    assert (s.ne, s.sr, s.osr) == (3.0, 0.0, 0.0)
    s = score_episode(g, [A, B, C], [A, B, C, D])  # overshoot by 2 m: success, SPL 4/6
    assert (s.sr, s.osr) == (1.0, 1.0) and math.isclose(s.spl, 4 / 6)
    assert math.isclose(s.ndtw, math.exp(-2 / 9))
    s = score_episode(g, [A, B, C], [A, B, C, B, A])
    assert (s.sr, s.osr, s.spl) == (0.0, 1.0, 0.0)
    s = score_episode(g, [A, B, C], [A, A, B, B, B, C, C])  # turning in place costs nothing
    assert (s.tl, s.ne, s.spl, s.ndtw) == (4.0, 0.0, 1.0, 1.0)


def test_dtw_matches_a_full_matrix():
    r = [0.0, 1.5, 3.0, 2.0, 7.0]
    q = [0.5, 0.5, 4.0, 6.0, 6.5, 7.0, 1.0]

    def naive(r, q):
        t = [[math.inf] * (len(q) + 1) for _ in range(len(r) + 1)]
        t[0][0] = 0.0
        for i in range(1, len(r) + 1):
            for j in range(1, len(q) + 1):
                t[i][j] = abs(r[i - 1] - q[j - 1]) + min(t[i - 1][j], t[i][j - 1], t[i - 1][j - 1])
        return t[-1][-1]

    for n in range(1, len(r) + 1):
        for m in range(1, len(q) + 1):
            assert math.isclose(dtw(n, m, lambda i, j: abs(r[i] - q[j])), naive(r[:n], q[:m]))


def test_views_and_rounding():
    deg = math.radians
    for v in range(36):
        assert closest_view(view_heading(v), view_elevation(v)) == v
    assert closest_view(deg(14), 0) == 12 and closest_view(deg(16), 0) == 13
    assert closest_view(deg(350), 0) == 12 and closest_view(deg(-20), 0) == 23
    assert closest_view(0, deg(-80)) == 0 and closest_view(0, deg(20)) == 24 and closest_view(0, deg(10)) == 12
    # Exactly half a view (pi/12 over pi/6 is 0.5 in floating point): halves round away from
    # zero, as Rust's f64::round does; Python's round() would give view 12, and level 1 below.
    assert closest_view(math.pi / 12, 0) == 13
    assert closest_view(0, -math.pi / 12) == 0


def test_candidates_relative_to_the_agent():
    # o at the centre, e 2 m east (+x), n north (+y) and 1 m up; sorted by id: e, n
    g = ScanGraph.from_json(
        "s", connectivity_json(["o", "n", "e"], [(0, 0, 0), (0, 1, 1), (2, 0, 0)], [(0, 1), (0, 2)])
    )
    c = navigable(g, 0, math.radians(90))  # facing east
    assert [x.viewpoint_id for x in c] == ["e", "n"]
    assert abs(c[0].heading) < 1e-12 and c[0].view_index == 15 and c[0].distance == 2.0
    assert math.isclose(c[1].heading, -math.pi / 2) and math.isclose(c[1].elevation, math.pi / 4)
    assert c[1].view_index == 24 and math.isclose(c[1].distance, math.sqrt(2))


def test_walker_moves_and_keeps_the_trajectory(tmp_path):
    (tmp_path / "line_connectivity.json").write_text(
        connectivity_json(
            ["a", "b", "c", "d", "e"],
            [(0, 0, 0), (2, 0, 0), (4, 0, 0), (6, 0, 0), (2, 3, 0)],
            [(0, 1), (1, 2), (2, 3), (1, 4)],
        )
    )
    conn = Connectivity.load_dir(tmp_path)
    (episode,) = parse_r2r(
        json.dumps([{"scan": "line", "path_id": 7, "path": ["a", "b"], "heading": 7.0, "instructions": ["go"]}]),
        connectivity=conn,
    )
    w = Walker(conn, episode)
    assert math.isclose(w.heading, 7.0 - 2 * math.pi)
    obs = w.observe()
    assert [c.viewpoint_id for c in obs.candidates] == ["b"]
    assert obs.step_kwargs()["viewpoint"] == ("line", "a")
    assert not w.apply(0)
    assert math.isclose(w.heading, math.pi / 2)  # facing b, due east
    assert [c.viewpoint_id for c in w.observe().candidates] == ["a", "c", "e"]
    assert w.apply(3)  # STOP
    with pytest.raises(ValueError, match="already stopped"):
        w.apply(0)
    assert [t[0] for t in w.entry()["trajectory"]] == ["a", "b"]


def test_r2r_files_are_checked(tmp_path):
    (tmp_path / "line_connectivity.json.gz").write_bytes(
        gzip.compress(connectivity_json(["a", "b", "c"], [(0, 0, 0), (2, 0, 0), (4, 0, 0)], [(0, 1), (1, 2)]).encode())
    )
    conn = Connectivity.load_dir(tmp_path)
    ok = [{"scan": "line", "path_id": 1, "path": ["a", "b", "c"], "heading": 0.0, "instructions": ["x", "y"]}]
    f = tmp_path / "eps.json.gz"
    f.write_bytes(gzip.compress(json.dumps(ok).encode()))
    eps = load_r2r(tmp_path / "eps.json", conn)  # falls back to .json.gz
    assert [e.instr_id for e in eps] == ["1_0", "1_1"] and eps[0].goal == "c"
    cases = [
        ({"path": ["a", "c"]}, "not connected"),
        ({"path": ["a", "zz"]}, "'zz' is not an included viewpoint"),
        ({"scan": "nope"}, "scan 'nope' is not loaded"),
        ({"path": []}, "empty path"),
        ({"heading": float("inf")}, "not finite"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            parse_r2r(json.dumps([{**ok[0], **change}]), connectivity=conn)
    with pytest.raises(ValueError, match="more than once"):
        parse_r2r(json.dumps(ok + ok), connectivity=conn)


def test_feature_tsv_reads_plain_and_gzipped(tmp_path):
    rng = np.random.default_rng(1)
    rows = {("s1", "a"): rng.standard_normal((36, 5)), ("s2", "b"): rng.standard_normal((36, 5))}
    text = "scanId\tviewpointId\timage_w\timage_h\tvfov\tfeatures\n" + "".join(
        tsv_line(s, v, f) for (s, v), f in rows.items()
    )
    plain = tmp_path / "f.tsv"
    plain.write_text(text)
    gz = tmp_path / "f.tsv.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    for path in (plain, gz):
        t = FeatureTsv(path)
        assert len(t) == 2 and t.dim == 5
        for key, f in rows.items():
            np.testing.assert_array_equal(t.get(*key), f.astype(np.float32))
        with pytest.raises(KeyError, match="'zz'"):
            t.get("s1", "zz")
        only = FeatureTsv(path, scans=["s2"])
        assert list(only.keys()) == [("s2", "b")]
    bad = tmp_path / "bad.tsv.gz"
    bad.write_bytes(gzip.compress(b"s\ta\t640\t480\t60\tAAAA\n"))
    with pytest.raises(ValueError, match="feature bytes"):
        FeatureTsv(bad)
