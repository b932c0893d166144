//! `write_relayout`: the training houses laid afresh on their own graphs. A variant's paths lie
//! only in re-laid training scans, join no standard start-goal pair, walk the base scan's
//! graph, and see features that differ from the world's own; the standard files are not
//! touched, and a variant is a deterministic function of the configuration. A mirrored variant
//! walks the mirror images of the training graphs.

use std::collections::{BTreeSet, HashSet};
use std::f64::consts::PI;
use std::path::Path;

use vln_env::benchmark::{
    add_relayout_graphs, generate, mirrored_file, mirrored_scan_id, relaid_scan, relayout_base,
    relayout_file, relayout_scan_id, split_file, write_mirrored_relayout, write_relayout,
    BenchmarkConfig, Split, FEATURES_FILE, MIRROR_ID_BASE,
};
use vln_env::{
    heading_elevation, load_r2r, normalize_angle, Connectivity, Episode, FeatureSource,
    FeatureStore,
};

fn small() -> BenchmarkConfig {
    BenchmarkConfig {
        aug_paths: 0,
        ..BenchmarkConfig::small()
    }
}

fn episodes(dir: &Path, name: &str, conn: &Connectivity) -> Vec<Episode> {
    load_r2r(&dir.join(format!("R2R_{name}.json")), conn).expect(name)
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .expect("dir")
        .map(|e| e.expect("entry").path())
        .map(|p| {
            let name = p.file_name().expect("name").to_string_lossy().into_owned();
            (name, std::fs::read(&p).expect("read"))
        })
        .collect();
    out.sort();
    out
}

#[test]
fn a_variant_lays_new_paths_in_re_laid_training_scans_only() {
    let tmp = tempfile::tempdir().expect("tmp");
    let config = small();
    let world = tmp.path().join("world");
    generate(&config, &world).expect("generate");
    let before = files(&world);

    let name = relayout_file(2);
    let r = write_relayout(&config, 2, 150, &name, &world).expect("relayout");
    assert_eq!(r.stats.split, name);
    assert_eq!(r.stats.paths, 150);
    assert_eq!(r.stats.instructions, 450);
    assert!(
        r.stats.counting_paths > 0,
        "the counting clauses are laid too"
    );

    // the standard files are byte for byte what the world had
    let after = files(&world);
    for (file, bytes) in &before {
        let now = after.iter().find(|(f, _)| f == file).expect("still there");
        assert_eq!(&now.1, bytes, "{file} changed");
    }
    assert_eq!(after.len(), before.len() + 2, "one R2R file and one store");

    let mut conn = Connectivity::load_bundled().expect("graphs");
    let standard: Vec<Episode> = Split::ALL
        .iter()
        .flat_map(|s| load_r2r(&split_file(&world, *s), &conn).expect("split"))
        .collect();
    let train_scans: BTreeSet<String> = episodes(&world, "train", &conn)
        .into_iter()
        .map(|e| e.scan)
        .collect();
    let unseen_scans: BTreeSet<String> = load_r2r(&split_file(&world, Split::ValUnseen), &conn)
        .expect("unseen")
        .into_iter()
        .map(|e| e.scan)
        .collect();
    let store = FeatureStore::open(&r.store).expect("store");
    let store_scans: BTreeSet<&str> = store.keys().map(|(s, _)| s).collect();
    let added = add_relayout_graphs(&mut conn, store_scans.iter().copied());
    assert_eq!(added, store_scans.len());
    assert_eq!(
        add_relayout_graphs(&mut conn, store_scans.iter().copied()),
        0
    );

    let relaid = episodes(&world, &name, &conn);
    let pairs: HashSet<(String, String, String)> = standard
        .iter()
        .map(|e| {
            let last = e.path.last().expect("goal").clone();
            (e.scan.clone(), e.path[0].clone(), last)
        })
        .collect();
    for e in &relaid {
        let (base, k) = relayout_base(&e.scan).expect("a re-laid scan id");
        assert_eq!(k, 2);
        assert!(
            train_scans.contains(base),
            "{}: not a training scan",
            e.scan
        );
        assert!(!unseen_scans.contains(base), "{}: an unseen scan", e.scan);
        let key = (
            base.to_string(),
            e.path[0].clone(),
            e.path.last().expect("goal").clone(),
        );
        assert!(
            !pairs.contains(&key),
            "{}: repeats a standard pair",
            e.instr_id
        );
        // the re-laid graph is the base scan's
        let (g, b) = (
            conn.get(&e.scan).expect("re-laid graph"),
            conn.get(base).expect("base"),
        );
        assert_eq!(g.viewpoints(), b.viewpoints());
        for vp in &e.path {
            assert!(
                store.contains(&e.scan, vp),
                "{}: no features for {vp}",
                e.scan
            );
        }
    }
    // the store holds exactly the re-laid training scans, every viewpoint of each
    let want: BTreeSet<String> = train_scans.iter().map(|s| relayout_scan_id(s, 2)).collect();
    let got: BTreeSet<String> = store_scans.iter().map(|s| s.to_string()).collect();
    assert_eq!(got, want);
    for scan in &store_scans {
        let g = conn.get(scan).expect("graph");
        assert_eq!(store.keys().filter(|(s, _)| s == scan).count(), g.len());
    }
    assert_eq!(r.viewpoints, store.len());

    // the same viewpoint looks different in its re-laid house
    let own = FeatureStore::open(&world.join(FEATURES_FILE)).expect("own store");
    let mut compared = 0;
    for (scan, vp) in store.keys() {
        let (base, _) = relayout_base(scan).expect("re-laid id");
        let a = own.view_features(base, vp).expect("own row");
        let b = store.view_features(scan, vp).expect("re-laid row");
        assert_ne!(
            a.as_ref(),
            b.as_ref(),
            "{scan}/{vp}: the same features as its base"
        );
        compared += 1;
    }
    assert_eq!(compared, store.len());
}

#[test]
fn variants_are_reproducible_and_distinct() {
    let tmp = tempfile::tempdir().expect("tmp");
    let config = small();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    write_relayout(&config, 1, 60, "train_relayout1", &a).expect("1");
    write_relayout(&config, 1, 60, "train_relayout1", &b).expect("1 again");
    write_relayout(&config, 2, 60, "train_relayout1", &c).expect("2 under 1's name");
    assert_eq!(
        files(&a),
        files(&b),
        "a variant is a function of the configuration"
    );
    let (fa, fc) = (files(&a), files(&c));
    for ((name, x), (_, y)) in fa.iter().zip(&fc) {
        assert_ne!(x, y, "{name}: variants 1 and 2 are the same");
    }
}

#[test]
fn bad_variants_and_names_are_refused_by_field() {
    let tmp = tempfile::tempdir().expect("tmp");
    let config = small();
    let e = write_relayout(&config, 0, 10, "train_relayout0", tmp.path()).expect_err("variant 0");
    assert!(e.to_string().contains("variant"), "{e}");
    let e = write_relayout(&config, 1000, 10, "x", tmp.path()).expect_err("variant 1000");
    assert!(e.to_string().contains("variant"), "{e}");
    let e = write_relayout(&config, 1, 0, "x", tmp.path()).expect_err("no paths");
    assert!(e.to_string().contains("paths"), "{e}");
    for name in [
        "train",
        "val_seen",
        "val_unseen",
        "train_aug",
        "",
        "../x",
        "A",
    ] {
        let e = write_relayout(&config, 1, 10, name, tmp.path()).expect_err(name);
        assert!(e.to_string().contains("name"), "{name:?}: {e}");
    }
    assert_eq!(
        std::fs::read_dir(tmp.path()).expect("dir").count(),
        0,
        "nothing written"
    );
}

#[test]
fn a_mirrored_variant_walks_the_training_graphs_mirror_images() {
    let tmp = tempfile::tempdir().expect("tmp");
    let config = small();
    let world = tmp.path().join("world");
    generate(&config, &world).expect("generate");
    let r = write_mirrored_relayout(&config, 2, 90, &mirrored_file(2), &world).expect("mirror");
    assert!(r.mirrored);
    assert_eq!(
        (r.stats.split.as_str(), r.stats.paths),
        ("train_mirror2", 90)
    );
    let plain = write_relayout(&config, 2, 90, &relayout_file(2), &world).expect("plain");
    assert!(!plain.mirrored);

    let mut conn = Connectivity::load_bundled().expect("graphs");
    let train_scans: BTreeSet<String> = episodes(&world, "train", &conn)
        .into_iter()
        .map(|e| e.scan)
        .collect();
    let store = FeatureStore::open(&r.store).expect("store");
    let plain_store = FeatureStore::open(&plain.store).expect("plain store");
    let scans: BTreeSet<&str> = store.keys().map(|(s, _)| s).collect();
    let want: BTreeSet<String> = train_scans.iter().map(|s| mirrored_scan_id(s, 2)).collect();
    assert_eq!(
        scans.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>(),
        want
    );
    assert_eq!(
        add_relayout_graphs(&mut conn, scans.iter().copied()),
        scans.len()
    );

    // each mirrored graph is its base with x negated: the same viewpoints, edges and lengths
    for scan in &scans {
        let relaid = relaid_scan(scan).expect("a mirrored id");
        assert!(relaid.mirrored && relaid.variant == 2, "{scan}");
        let (m, b) = (
            conn.get(scan).expect("mirrored"),
            conn.get(relaid.base).expect("base"),
        );
        assert_eq!(m.len(), b.len());
        assert_eq!(m.edge_count(), b.edge_count());
        for (vm, vb) in m.viewpoints().iter().zip(b.viewpoints()) {
            assert_eq!(vm.id, vb.id);
            assert_eq!(
                vm.position,
                [-vb.position[0], vb.position[1], vb.position[2]]
            );
        }
    }

    let first_id = MIRROR_ID_BASE + 2 * 1_000_000;
    let relaid = episodes(&world, "train_mirror2", &conn);
    assert_eq!(relaid.len(), 270);
    let mut turned = 0;
    for e in &relaid {
        assert!(
            (first_id..first_id + 1_000_000).contains(&e.path_id),
            "{}: path id {} outside mirrored variant 2's range",
            e.instr_id,
            e.path_id
        );
        let base = relaid_scan(&e.scan).expect("mirrored id").base;
        assert!(
            train_scans.contains(base),
            "{}: not a training scan",
            e.scan
        );
        let (m, b) = (
            conn.get(&e.scan).expect("mirrored"),
            conn.get(base).expect("base"),
        );
        for w in e.path.windows(2) {
            let (i, j) = (
                m.index_of(&w[0]).expect("viewpoint"),
                m.index_of(&w[1]).expect("viewpoint"),
            );
            assert!(
                m.has_edge(i, j),
                "{}: {} -> {} is no edge",
                e.instr_id,
                w[0],
                w[1]
            );
            // every hop's heading is the base graph's mirrored: h -> 2 pi - h
            let (hm, _) = heading_elevation(m.viewpoint(i).position, m.viewpoint(j).position);
            let (hb, _) = heading_elevation(b.viewpoint(i).position, b.viewpoint(j).position);
            let d = normalize_angle(hm + hb);
            assert!(
                d.abs() < 1e-9,
                "{}: heading {hm} is not the mirror of {hb}",
                e.instr_id
            );
            turned += usize::from((hb - PI).abs() > 1e-6 && hb.abs() > 1e-6);
        }
        for vp in &e.path {
            // a mirrored house is not plain variant 2's: it looks different there
            let a = store.view_features(&e.scan, vp).expect("mirrored row");
            let p = plain_store
                .view_features(&relayout_scan_id(base, 2), vp)
                .expect("plain row");
            assert_ne!(
                a.as_ref(),
                p.as_ref(),
                "{}/{vp}: plain variant 2's row",
                e.scan
            );
        }
    }
    assert!(turned > 0, "some hop turns, so mirroring changed a heading");

    // reproducible: the same variant again is byte for byte the same files
    let again = tmp.path().join("again");
    write_mirrored_relayout(&config, 2, 90, &mirrored_file(2), &again).expect("again");
    let (a, b) = (files(&world), files(&again));
    for (name, bytes) in &b {
        let (_, first) = a.iter().find(|(n, _)| n == name).expect("same file names");
        assert_eq!(first, bytes, "{name} differs between two runs");
    }
}
