//! Training throughput at the default configuration: episodes per second for imitation
//! learning and for PPO (il+rl), and where the time goes.
//!
//! `cargo bench -p vln-train --bench throughput` (full benchmark world, D = 2048, the bundled
//! model shape, batch 32). Set `VLN_BENCH_SMALL=1` for the small world (D = 64) and
//! `VLN_BENCH_ITERATIONS` to change the iterations per measurement (default 6).

use std::time::Instant;

use vln_model::ModelConfig;
use vln_train::data::{default_tokenizer, DataSource, Dataset};
use vln_train::trainer::{prepare, train, Init, RunOptions};
use vln_train::{Feedback, TrainConfig, TrainMode};

fn main() -> anyhow::Result<()> {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let small = std::env::var_os("VLN_BENCH_SMALL").is_some_and(|v| v != "0");
    let iterations: usize = std::env::var("VLN_BENCH_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(6);
    let clock = Instant::now();
    let tok = default_tokenizer(80)?;
    let data = Dataset::load(&DataSource::Benchmark { small, dir: None }, &tok)?;
    println!(
        "data: {} loaded in {:.1} s ({} threads)",
        data.description,
        clock.elapsed().as_secs_f64(),
        std::env::var("RAYON_NUM_THREADS").unwrap_or_default()
    );
    let model = ModelConfig {
        visual_feature_size: data.features.dim(),
        ..ModelConfig::default()
    };
    let dir = tempfile::tempdir()?;
    let cases = [
        ("IL teacher forcing", TrainMode::Il, Feedback::Teacher),
        (
            "IL sampling (student forcing)",
            TrainMode::Il,
            Feedback::Sample,
        ),
        ("PPO il+rl (2 epochs)", TrainMode::IlRl, Feedback::Teacher),
        ("PPO rl only (2 epochs)", TrainMode::Rl, Feedback::Teacher),
    ];
    for (name, mode, feedback) in cases {
        let cfg = TrainConfig {
            mode,
            il_feedback: feedback,
            iterations,
            warmup: 1,
            eval_every: 0,
            eval_episodes: 1,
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
            "{name:<32} {:>7.2} episodes/s (batch {}, {} iterations)\n    {}",
            report.episodes_per_second,
            cfg.batch_size,
            iterations,
            report.timings.breakdown()
        );
    }
    Ok(())
}
