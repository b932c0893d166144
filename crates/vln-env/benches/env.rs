//! Benchmarks of the navigation world: loading the 90 Matterport3D graphs (with and without
//! all-pairs shortest paths), feature-store lookups (f32 and f16, D = 2048), and scoring
//! 10,000 R2R trajectories.
//!
//! `cargo bench -p vln-env --bench env -- --warm-up-time 1 --measurement-time 3`

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vln_env::data::bundled_r2r_dir;
use vln_env::{
    load_r2r, score_submission, Connectivity, Episode, FeatureSource, FeatureStore,
    FeatureStoreWriter, StorePrecision, TrajectoryEntry, VIEWS,
};

const STORE_VIEWPOINTS: usize = 2_000;
const DIM: usize = 2048;
const TRAJECTORIES: usize = 10_000;

fn graphs(c: &mut Criterion) {
    // one-off figures: the all-pairs table's size and the cost of filling it
    let conn = Connectivity::load_bundled().expect("bundled graphs");
    let entries: usize = conn.graphs().map(|g| g.len() * g.len()).sum();
    let largest = conn.graphs().map(|g| g.len()).max().unwrap_or(0);
    let t = Instant::now();
    for g in conn.graphs() {
        g.precompute_all();
    }
    eprintln!(
        "all-pairs: {entries} entries ({:.1} MiB at 12 bytes each), largest scan {largest} \
         viewpoints, filled in {:.1} ms",
        entries as f64 * 12.0 / (1 << 20) as f64,
        t.elapsed().as_secs_f64() * 1e3
    );

    let mut group = c.benchmark_group("graphs");
    group.sample_size(10);
    group.bench_function("load_90_scans_lazy", |b| {
        b.iter(|| black_box(Connectivity::load_bundled().expect("bundled graphs")))
    });
    group.bench_function("load_90_scans_all_pairs", |b| {
        b.iter(|| {
            let conn = Connectivity::load_bundled().expect("bundled graphs");
            for g in conn.graphs() {
                g.precompute_all();
            }
            black_box(conn)
        })
    });
    group.finish();
}

fn write_store(path: &std::path::Path, precision: StorePrecision) {
    let mut w = FeatureStoreWriter::create(path, DIM, precision).expect("create store");
    let mut row = vec![0f32; VIEWS * DIM];
    for i in 0..STORE_VIEWPOINTS {
        for (k, x) in row.iter_mut().enumerate() {
            *x = ((i * 31 + k) % 997) as f32 / 997.0;
        }
        w.add(&format!("scan{}", i % 50), &format!("{i:032x}"), &row)
            .expect("add row");
    }
    w.finish().expect("finish store");
}

fn features(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let keys: Vec<(String, String)> = (0..4096)
        .map(|_| {
            let i = rng.random_range(0..STORE_VIEWPOINTS);
            (format!("scan{}", i % 50), format!("{i:032x}"))
        })
        .collect();
    let mut group = c.benchmark_group("features");
    group.throughput(Throughput::Elements(1));
    for precision in [StorePrecision::F32, StorePrecision::F16] {
        let path = dir.path().join(format!("{precision:?}.bin"));
        write_store(&path, precision);
        let store = FeatureStore::open(&path).expect("open store");
        // read every row once so the figures are for a warm page cache and mapping
        let all: Vec<(String, String)> = store
            .keys()
            .map(|(s, v)| (s.to_string(), v.to_string()))
            .collect();
        for (s, v) in &all {
            black_box(
                store
                    .view_features(s, v)
                    .expect("row")
                    .iter()
                    .step_by(512)
                    .sum::<f32>(),
            );
        }
        let mut buf = vec![0f32; VIEWS * DIM];
        let mut k = 0;
        group.bench_function(format!("lookup_{precision:?}"), |b| {
            b.iter(|| {
                let (s, v) = &keys[k % keys.len()];
                k += 1;
                let row = store.view_features(s, v).expect("row");
                black_box(row[row.len() - 1])
            })
        });
        let mut k = 0;
        group.bench_function(format!("lookup_copy_into_batch_{precision:?}"), |b| {
            b.iter(|| {
                let (s, v) = &keys[k % keys.len()];
                k += 1;
                store.read_into(s, v, &mut buf).expect("row");
                black_box(buf[buf.len() - 1])
            })
        });
    }
    group.finish();
}

/// 10,000 episodes (val_seen repeated) with random walks of 0 to 8 steps from each start.
fn trajectories(conn: &Connectivity) -> (Vec<Episode>, Vec<TrajectoryEntry>) {
    let base = load_r2r(&bundled_r2r_dir().join("R2R_val_seen.json"), conn).expect("val_seen");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut episodes = Vec::with_capacity(TRAJECTORIES);
    let mut subs = Vec::with_capacity(TRAJECTORIES);
    for i in 0..TRAJECTORIES {
        let mut e = base[i % base.len()].clone();
        e.instr_id = format!("{}_r{}", e.instr_id, i / base.len());
        let g = conn.get(&e.scan).expect("scan");
        let mut v = g.index_of(e.start()).expect("start");
        let mut walk = vec![(g.viewpoint(v).id.clone(), e.heading, 0.0)];
        for _ in 0..rng.random_range(0..=8) {
            let n = g.neighbours(v);
            if n.is_empty() {
                break;
            }
            v = n[rng.random_range(0..n.len())].0;
            walk.push((g.viewpoint(v).id.clone(), 0.0, 0.0));
        }
        subs.push(TrajectoryEntry {
            instr_id: e.instr_id.clone(),
            trajectory: walk,
        });
        episodes.push(e);
    }
    (episodes, subs)
}

fn scoring(c: &mut Criterion) {
    let conn = Connectivity::load_bundled().expect("bundled graphs");
    let (episodes, subs) = trajectories(&conn);
    let t = Instant::now();
    let (summary, _) = score_submission(&episodes, &conn, &subs).expect("score");
    eprintln!(
        "scoring {TRAJECTORIES} random walks, cold (shortest-path rows computed on the way): \
         {:.1} ms; SR {:.3}",
        t.elapsed().as_secs_f64() * 1e3,
        summary.sr
    );
    let mut group = c.benchmark_group("scoring");
    group.sample_size(10);
    group.throughput(Throughput::Elements(TRAJECTORIES as u64));
    group.bench_function("score_10k_trajectories_warm", |b| {
        b.iter(|| black_box(score_submission(&episodes, &conn, &subs).expect("score")))
    });
    group.finish();
}

criterion_group!(benches, graphs, features, scoring);
criterion_main!(benches);
