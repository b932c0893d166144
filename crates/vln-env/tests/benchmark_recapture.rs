//! `write_recapture`: the training scans rendered again through another draw of the sensor
//! noise. Without noise a recapture is the world's own store, row for row; with it, each
//! capture is a fresh, reproducible draw of the configured size, and no unseen scan is ever
//! written.

use std::collections::BTreeSet;
use std::path::Path;

use vln_env::benchmark::{generate, split_file, write_recapture, BenchmarkConfig, Split};
use vln_env::{load_r2r, Connectivity, FeatureStore};

fn small(noise: f32) -> BenchmarkConfig {
    BenchmarkConfig {
        aug_paths: 0,
        noise,
        ..BenchmarkConfig::small()
    }
}

fn scans_of(dir: &Path, split: Split) -> BTreeSet<String> {
    let conn = Connectivity::load_bundled().expect("graphs");
    load_r2r(&split_file(dir, split), &conn)
        .expect("split")
        .into_iter()
        .map(|e| e.scan)
        .collect()
}

fn store_scans(store: &FeatureStore) -> BTreeSet<String> {
    store.keys().map(|(s, _)| s.to_string()).collect()
}

#[test]
fn a_noise_free_recapture_is_the_worlds_own_store_on_the_training_scans() {
    let tmp = tempfile::tempdir().expect("tmp");
    let config = small(0.0);
    let world = tmp.path().join("world");
    generate(&config, &world).expect("generate");
    let out = tmp.path().join("capture1.store");
    let r = write_recapture(&config, 1, &out).expect("recapture");

    let own = FeatureStore::open(&world.join("features.f16.store")).expect("own");
    let cap = FeatureStore::open(&out).expect("capture");
    let train = scans_of(&world, Split::Train);
    let unseen = scans_of(&world, Split::ValUnseen);
    assert_eq!(store_scans(&cap), train, "exactly the training scans");
    assert!(store_scans(&cap).is_disjoint(&unseen));
    assert_eq!(r.scans.iter().cloned().collect::<BTreeSet<_>>(), train);
    assert_eq!(r.viewpoints, cap.len());
    let mut rows = 0;
    for (scan, vp) in own.keys().filter(|(s, _)| train.contains(*s)) {
        let a = own.read_vec(scan, vp).expect("own row");
        let b = cap.read_vec(scan, vp).expect("captured row");
        assert_eq!(a, b, "{scan}/{vp}: without noise nothing may change");
        rows += 1;
    }
    assert_eq!(rows, cap.len());
}

#[test]
fn each_capture_is_a_fresh_reproducible_draw_of_the_noise() {
    let tmp = tempfile::tempdir().expect("tmp");
    let config = small(0.3);
    let world = tmp.path().join("world");
    generate(&config, &world).expect("generate");
    let path = |name: &str| tmp.path().join(name);
    write_recapture(&config, 1, &path("c1")).expect("capture 1");
    write_recapture(&config, 1, &path("c1-again")).expect("capture 1 again");
    write_recapture(&config, 2, &path("c2")).expect("capture 2");
    assert_eq!(
        std::fs::read(path("c1")).expect("c1"),
        std::fs::read(path("c1-again")).expect("c1 again"),
        "a capture is a deterministic function of the configuration"
    );

    let own = FeatureStore::open(&world.join("features.f16.store")).expect("own");
    let c1 = FeatureStore::open(&path("c1")).expect("c1");
    let c2 = FeatureStore::open(&path("c2")).expect("c2");
    // Where a value is positive in both, ReLU passed both draws, so the difference is the
    // difference of two independent N(0, 0.3^2) draws: standard deviation 0.3 * sqrt(2).
    let diff_sd = |a: &FeatureStore, b: &FeatureStore| -> f64 {
        let (mut n, mut s, mut s2) = (0f64, 0f64, 0f64);
        for (scan, vp) in b.keys() {
            let x = a.read_vec(scan, vp).expect("row a");
            let y = b.read_vec(scan, vp).expect("row b");
            for (p, q) in x.iter().zip(&y) {
                if *p > 0.0 && *q > 0.0 {
                    let d = f64::from(p - q);
                    n += 1.0;
                    s += d;
                    s2 += d * d;
                }
            }
        }
        assert!(n > 10_000.0, "too few values compared: {n}");
        let mean = s / n;
        assert!(mean.abs() < 0.01, "the draws are centred: mean {mean}");
        (s2 / n - mean * mean).sqrt()
    };
    let want = 0.3 * 2f64.sqrt();
    for (name, sd) in [
        ("own vs capture 1", diff_sd(&own, &c1)),
        ("capture 1 vs capture 2", diff_sd(&c1, &c2)),
    ] {
        // Truncation by the ReLU on both sides narrows it a little; a repeated draw gives 0.
        assert!(
            (0.75 * want..1.05 * want).contains(&sd),
            "{name}: sd of the difference {sd}, expected about {want}"
        );
    }
}

#[test]
fn capture_zero_is_refused_by_name() {
    let tmp = tempfile::tempdir().expect("tmp");
    let e = write_recapture(&small(0.3), 0, &tmp.path().join("x"))
        .expect_err("capture 0 is the world's own store");
    assert!(e.to_string().contains("capture"), "{e}");
}
