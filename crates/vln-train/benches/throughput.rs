//! Training throughput at the default configuration: episodes per second for imitation
//! learning and for PPO (il+rl, rl), on one thread and on data-parallel workers, and where the
//! time goes.
//!
//! `cargo bench -p vln-train --bench throughput` (full benchmark world, D = 2048, the bundled
//! model shape, batch 32). Every case runs `VLN_BENCH_REPEATS` times (default 3) for each
//! thread count of `VLN_BENCH_THREADS` (default `1,2`), the thread counts interleaved so that
//! a change in the machine's load hits them alike; it prints every run and the medians, and
//! the speed-up of each thread count over the first. `VLN_BENCH_SMALL=1`: the small world
//! (D = 64); `VLN_BENCH_ITERATIONS`: iterations per run (default 6); `VLN_BENCH_CASES`: a
//! comma-separated subset of `il-teacher,il-sample,ppo-il-rl,ppo-rl,il-sample-noninskv` (the
//! last is not in the default set: the seed's non-insKV variant, `language_update`, for
//! Table 4's training cost against `il-sample`).

use std::time::Instant;

use vln_model::ModelConfig;
use vln_train::data::{default_tokenizer, DataSource, Dataset};
use vln_train::trainer::{prepare, train, Init, RunOptions};
use vln_train::{Feedback, TrainConfig, TrainMode};

fn env_list(name: &str, default: &str) -> Vec<String> {
    std::env::var(name)
        .unwrap_or_else(|_| default.to_string())
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

fn main() -> anyhow::Result<()> {
    // As the trainer binary: kernels single-threaded (the parallelism is the workers'), freed
    // buffers kept for reuse.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    vln_model::allocator::keep_freed_buffers();
    let small = std::env::var_os("VLN_BENCH_SMALL").is_some_and(|v| v != "0");
    let iterations: usize = std::env::var("VLN_BENCH_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(6);
    let repeats: usize = std::env::var("VLN_BENCH_REPEATS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3)
        .max(1);
    let threads: Vec<usize> = env_list("VLN_BENCH_THREADS", "1,2")
        .iter()
        .filter_map(|s| s.parse().ok())
        .filter(|&n| n > 0)
        .collect();
    let wanted = env_list("VLN_BENCH_CASES", "il-teacher,il-sample,ppo-il-rl,ppo-rl");
    let clock = Instant::now();
    let tok = default_tokenizer(80)?;
    let data = Dataset::load(&DataSource::Benchmark { small, dir: None }, &tok)?;
    println!(
        "data: {} loaded in {:.1} s; threads {threads:?}, {repeats} runs each, {iterations} \
         iterations per run",
        data.description,
        clock.elapsed().as_secs_f64(),
    );
    let model = ModelConfig {
        visual_feature_size: data.features.dim(),
        ..ModelConfig::default()
    };
    let dir = tempfile::tempdir()?;
    let cases = [
        (
            "il-teacher",
            "IL teacher forcing",
            TrainMode::Il,
            Feedback::Teacher,
            false,
        ),
        (
            "il-sample",
            "IL sampling (student forcing)",
            TrainMode::Il,
            Feedback::Sample,
            false,
        ),
        (
            "ppo-il-rl",
            "PPO il+rl (2 epochs)",
            TrainMode::IlRl,
            Feedback::Teacher,
            false,
        ),
        (
            "ppo-rl",
            "PPO rl only (2 epochs)",
            TrainMode::Rl,
            Feedback::Teacher,
            false,
        ),
        (
            "il-sample-noninskv",
            "IL sampling, non-insKV",
            TrainMode::Il,
            Feedback::Sample,
            true,
        ),
    ];
    let mut summary = Vec::new();
    for (key, name, mode, feedback, language_update) in cases {
        if !wanted.iter().any(|w| w == key) {
            continue;
        }
        let model = ModelConfig {
            language_update,
            ..model.clone()
        };
        let mut rates: Vec<Vec<f64>> = vec![Vec::new(); threads.len()];
        for r in 0..repeats {
            for (ti, &n) in threads.iter().enumerate() {
                let cfg = TrainConfig {
                    mode,
                    il_feedback: feedback,
                    iterations,
                    warmup: 1,
                    eval_every: 0,
                    eval_episodes: 1,
                    threads: n,
                    ..TrainConfig::default()
                };
                let prepared = prepare(&Init::Random, &model, 0)?;
                let opts = RunOptions {
                    out: dir.path().join("model"),
                    run_dir: dir.path().join("run"),
                    precision: vln_model::StoragePrecision::F16,
                    progress: false,
                    log_every: 0,
                    name: "bench".into(),
                    eval_batch_size: 64,
                    stop_after: None,
                    fresh_optimizer: false,
                };
                let report = train(prepared, &data, &cfg, &opts)?;
                println!(
                    "{name:<32} threads {n}, run {}: {:>7.2} episodes/s, {:.1} s / 1000 \
                     episodes (batch {}, {} iterations)\n    {}",
                    r + 1,
                    report.episodes_per_second,
                    1000.0 / report.episodes_per_second.max(1e-9),
                    cfg.batch_size,
                    iterations,
                    report.timings.breakdown()
                );
                rates[ti].push(report.episodes_per_second);
            }
        }
        summary.push((name, rates));
    }
    println!(
        "\nmedians (episodes/s; speed-up over {} thread(s)):",
        threads.first().unwrap_or(&1)
    );
    for (name, rates) in &summary {
        let base = median(&rates[0]);
        let cells: Vec<String> = threads
            .iter()
            .zip(rates)
            .map(|(n, r)| {
                let m = median(r);
                format!("{n} thread(s) {m:.2} ({:.2}x)", m / base)
            })
            .collect();
        println!("{name:<32} {}", cells.join("   "));
    }
    Ok(())
}
