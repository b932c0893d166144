//! In-process reference for the loopback benchmark: the server's own model adapter
//! (`Backend::step_batch`, the call the compute thread makes for one batch) on the same model
//! directory and the same episodes as `vln-client load`, with no gRPC, no sessions and no
//! batcher. B agents walk their episodes in lockstep (each restarts on the next episode at STOP
//! or after `--max-steps`, as the load client does); every lockstep round is ONE batched call.
//! Only the batched calls are timed (building observations and encoding instructions are not),
//! so steps/s here is the ceiling the server can reach at that batch size.
//!
//! `cargo bench -p vln-server --bench inprocess -- --model DIR [--world DIR] [--batches 1,16,64]
//! [--seconds S] [--max-steps N] [--ignore-stop] [--json]`
//!
//! `--ignore-stop` moves to the most probable candidate where the model says STOP (as
//! `vln-client load --ignore-stop`), so that an untrained model's episodes run `--max-steps`.
//!
//! `--world` is a folder with `R2R_val_unseen.json` and `features.f16.store` (what
//! `vln-client benchmark generate --small --dim 2048 --out DIR` writes; default
//! `.cache/bench-2048`). With `--json`, one JSON object per batch size on its own line:
//! `{"batch":B,"steps":N,"calls":C,"steps_per_s":X,"p50_ms":Y,"p99_ms":Z,
//! "steps_per_s_with_language":W}` (p50/p99: per batched call; the last figure also charges the
//! language passes of the episodes started during the measurement, which the server pays too).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use vln_client::sim::{Walker, World};
use vln_server::backend::Backend;
use vln_server::batcher::{StepBackend, StepJob};
use vln_server::{step, validate};

struct Agent {
    walker: Walker,
    job_instruction: Arc<vln_server::backend::Instruction>,
    state: Vec<f32>,
    steps: usize,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut model = root.join("models/default");
    let mut world_dir = root.join(".cache/bench-2048");
    let mut batches = vec![1usize, 16, 64];
    let mut seconds = 3.0f64;
    let mut max_steps = 15usize;
    let mut json = false;
    let mut ignore_stop = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--model" => model = it.next().map(PathBuf::from).expect("--model DIR"),
            "--world" => world_dir = it.next().map(PathBuf::from).expect("--world DIR"),
            "--batches" => {
                batches = it
                    .next()
                    .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
                    .expect("--batches 1,16,64")
            }
            "--seconds" => seconds = it.next().and_then(|s| s.parse().ok()).expect("--seconds S"),
            "--max-steps" => {
                max_steps = it
                    .next()
                    .and_then(|s| s.parse().ok())
                    .expect("--max-steps N")
            }
            "--json" => json = true,
            "--ignore-stop" => ignore_stop = true,
            _ => {} // cargo passes --bench
        }
    }
    // The server's default precision (`--precision auto`: bf16 where the CPU has a bf16 unit),
    // not the model crate's f32 default, so both halves of compare.sh / overhead.sh run the
    // same arithmetic; VLN_PRECISION overrides it for both.
    let precision = std::env::var("VLN_PRECISION")
        .ok()
        .filter(|p| !p.is_empty())
        .unwrap_or_else(|| "auto".into());
    let backend =
        Backend::load_with_precision(&model, &precision).unwrap_or_else(|e| panic!("{e}"));
    let dim = backend.description().feature_size;
    let world = World::open(
        &vln_env::data::bundled_connectivity_dir(),
        &world_dir.join("features.f16.store"),
    )
    .expect("opening the benchmark world (make it with `vln-client benchmark generate --small --dim 2048 --out DIR`)");
    assert_eq!(
        world.dim(),
        dim,
        "feature size of the world and the model differ"
    );
    let episodes = vln_env::load_r2r(&world_dir.join("R2R_val_unseen.json"), &world.connectivity)
        .expect("loading the episodes");
    assert!(!episodes.is_empty(), "no episodes");
    if !json {
        let d = backend.description();
        println!(
            "in-process Backend::step_batch, model {} (hidden {}, {} layers, {} heads, {}), {} episodes, {seconds} s per batch size",
            d.name,
            d.hidden_size,
            d.num_layers,
            d.num_heads,
            d.compute_path,
            episodes.len()
        );
        println!("| batch | steps | calls | per-call p50 (ms) | per-call p99 (ms) | steps/s | steps/s incl. language pass |");
        println!("|---:|---:|---:|---:|---:|---:|---:|");
    }
    let mut next = 0usize;
    let new_agent = |next: &mut usize| -> (Agent, Duration) {
        let ep = &episodes[*next % episodes.len()];
        *next += 1;
        let t = Instant::now();
        let tokens = backend.tokenize(&ep.instruction).expect("tokenize");
        let enc = backend.encode(&tokens.ids).expect("encode");
        let agent = Agent {
            walker: Walker::start(&world, ep).expect("walker"),
            job_instruction: enc.instruction,
            state: enc.initial_state,
            steps: 0,
        };
        (agent, t.elapsed())
    };
    for &b in &batches {
        let mut agents: Vec<Agent> = (0..b).map(|_| new_agent(&mut next).0).collect();
        let budget = Duration::from_secs_f64(seconds);
        let mut calls = Vec::new();
        let mut steps = 0usize;
        let mut timed = Duration::ZERO;
        let mut encoding = Duration::ZERO;
        let mut round = 0usize;
        let started = Instant::now();
        while round < 4 || started.elapsed() < budget {
            let jobs: Vec<StepJob<_>> = agents
                .iter_mut()
                .enumerate()
                .map(|(i, a)| {
                    let obs = a.walker.observation().expect("observation");
                    let observation = std::sync::Arc::new(
                        validate::observation(Some(obs), dim, None).expect("valid"),
                    );
                    StepJob {
                        episode_id: format!("e{i}"),
                        instruction: a.job_instruction.clone(),
                        state: a.state.clone(),
                        observation,
                    }
                })
                .collect();
            let refs: Vec<&StepJob<_>> = jobs.iter().collect();
            let t = Instant::now();
            let results = backend.step_batch(&refs).expect("step_batch");
            let dt = t.elapsed();
            // The first two rounds warm up (allocations, packed weights' caches).
            if round >= 2 {
                timed += dt;
                steps += b;
                calls.push(dt.as_secs_f64() * 1e3);
            }
            round += 1;
            for (i, r) in results.into_iter().enumerate() {
                let a = &mut agents[i];
                let mut action = step::argmax(&r.probabilities);
                let moves = a.walker.candidates().len();
                if ignore_stop && action == moves && moves > 0 {
                    // As `vln-client load --ignore-stop`: the most probable move instead.
                    action = step::argmax(&r.probabilities[..moves]);
                }
                a.state = r.state;
                a.steps += 1;
                let stopped = a.walker.apply(action).expect("apply");
                if stopped || a.steps >= max_steps {
                    let (agent, dt) = new_agent(&mut next);
                    agents[i] = agent;
                    if round > 2 {
                        encoding += dt;
                    }
                }
            }
        }
        calls.sort_by(|a, b| a.total_cmp(b));
        let sps = steps as f64 / timed.as_secs_f64();
        let sps_lang = steps as f64 / (timed + encoding).as_secs_f64();
        let (p50, p99) = (percentile(&calls, 50.0), percentile(&calls, 99.0));
        if json {
            println!(
                "{{\"batch\":{b},\"steps\":{steps},\"calls\":{},\"steps_per_s\":{sps:.2},\"p50_ms\":{p50:.4},\"p99_ms\":{p99:.4},\"steps_per_s_with_language\":{sps_lang:.2}}}",
                calls.len()
            );
        } else {
            println!(
                "| {b} | {steps} | {} | {p50:.3} | {p99:.3} | {sps:.1} | {sps_lang:.1} |",
                calls.len()
            );
        }
    }
}
