//! The trainer's offline evaluation (`vln-train eval`) and the client's replay against a
//! running server (`vln-client replay`) walk the same trajectories and report the same numbers:
//! one model folder, the small benchmark world's val_unseen split, f32 on both sides.

use std::sync::Arc;

use vln_client::rpc::{self, Transport};
use vln_client::sim::World;
use vln_env::benchmark::{self, BenchmarkConfig, Split};
use vln_model::weights::{is_layer_norm_weight, random_tensors, StoragePrecision};
use vln_model::{InferenceOptions, ModelConfig, ModelMetadata, Navigator, StateUpdate};
use vln_server::{Backend, ServerConfig};
use vln_train::data::{default_tokenizer, DataSource, Dataset};

/// A small random model whose weights are 20x BERT's initial scale, so its action scores are
/// far apart and a last-bit difference between two batchings cannot flip an argmax.
fn model_dir(feature_size: usize) -> tempfile::TempDir {
    let cfg = ModelConfig {
        hidden_size: 32,
        num_attention_heads: 2,
        num_hidden_layers: 2,
        intermediate_size: 64,
        visual_feature_size: feature_size,
        critic_hidden_size: 32,
        state_update: StateUpdate::Gru,
        ..ModelConfig::default()
    };
    let mut tensors = random_tensors(&cfg, 11, StoragePrecision::F32).expect("weights");
    for (name, t) in tensors.iter_mut() {
        if !is_layer_norm_weight(name) && !name.ends_with("bias") {
            *t = (&*t * 20.0).expect("scale");
        }
    }
    let tokenizer = default_tokenizer(cfg.max_instruction_tokens).expect("bundled vocabulary");
    let meta = ModelMetadata {
        name: "eval-replay-test".into(),
        version: "0".into(),
        trained: false,
        extra: Default::default(),
    };
    let nav = Navigator::from_parts_with_options(
        cfg,
        tokenizer,
        meta,
        tensors,
        "none".into(),
        InferenceOptions::default(),
    )
    .expect("model");
    let dir = tempfile::tempdir().expect("temp dir");
    nav.save(dir.path(), StoragePrecision::F32).expect("save");
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn trainer_eval_and_client_replay_report_the_same_numbers() {
    let world_config = BenchmarkConfig::small();
    let world_dir = benchmark::ensure_bundled(&world_config).expect("small benchmark world");
    let model = model_dir(world_config.dim);

    // Offline, as `vln-train eval --small --model DIR --split val_unseen`.
    let nav = Navigator::load_with_options(model.path(), InferenceOptions::default())
        .expect("model loads");
    let data = Dataset::load(
        &DataSource::Benchmark {
            small: true,
            dir: None,
        },
        nav.tokenizer(),
    )
    .expect("small world data");
    let offline =
        vln_train::eval::evaluate(nav.model(), &data, "val_unseen", 16, 15, 0).expect("eval");

    // Online, as `vln-client replay --split val_unseen` against `vln-server --model DIR`.
    let config = ServerConfig {
        listen: "127.0.0.1:0".parse().expect("address"),
        metrics_listen: "off".into(),
        model: Some(model.path().to_path_buf()),
        precision: vln_server::config::PrecisionArg::F32,
        ..ServerConfig::default()
    };
    let backend: Arc<Backend> = vln_server::load_backend(&config).expect("backend");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = vln_server::start_with_backend(config, backend, async move {
        let _ = stopped.await;
    })
    .await
    .expect("server starts");
    let client = rpc::connect(&format!("http://{}", server.addr))
        .await
        .expect("client connects");
    let world = World::open(
        &vln_env::bundled_connectivity_dir(),
        &world_dir.join(benchmark::FEATURES_FILE),
    )
    .expect("world");
    let episodes = vln_env::load_r2r(
        &benchmark::split_file(&world_dir, Split::ValUnseen),
        &world.connectivity,
    )
    .expect("episodes");
    let online = vln_client::replay::replay(
        &client,
        &world,
        &episodes,
        4,
        15,
        Transport::Unary,
        &indicatif::ProgressBar::hidden(),
    )
    .await
    .expect("replay");
    let _ = stop.send(());

    assert_eq!(online.entries.len(), offline.trajectories.len());
    let moved = offline
        .trajectories
        .iter()
        .filter(|t| t.trajectory.len() > 1)
        .count();
    assert!(
        moved * 2 > offline.trajectories.len(),
        "most episodes should move ({moved} of {})",
        offline.trajectories.len()
    );
    for (a, b) in online.entries.iter().zip(&offline.trajectories) {
        assert_eq!(a.instr_id, b.instr_id);
        let path = |e: &vln_env::TrajectoryEntry| -> Vec<String> {
            e.trajectory.iter().map(|(v, _, _)| v.clone()).collect()
        };
        assert_eq!(path(a), path(b), "{}: the walks differ", a.instr_id);
    }
    let (s, o) = (&online.summary, &offline.summary);
    eprintln!(
        "{} episodes, {moved} moved: replay SR {:.3} SPL {:.3} TL {:.2}; eval SR {:.3} SPL {:.3} TL {:.2}",
        offline.trajectories.len(),
        s.sr,
        s.spl,
        s.tl,
        o.sr,
        o.spl,
        o.tl
    );
    for (name, x, y) in [
        ("TL", s.tl, o.tl),
        ("NE", s.ne, o.ne),
        ("OSR", s.osr, o.osr),
        ("SR", s.sr, o.sr),
        ("SPL", s.spl, o.spl),
        ("nDTW", s.ndtw, o.ndtw),
        ("SDTW", s.sdtw, o.sdtw),
    ] {
        assert!((x - y).abs() < 1e-9, "{name}: replay {x} against eval {y}");
    }
}
