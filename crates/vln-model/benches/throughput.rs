//! Step and language-pass benchmark: step time and steps/s at batch 1, 8, 32, 64 for the default
//! and the bert-base configuration (80 instruction tokens, 14 candidates + STOP) and the
//! two-stream PREVALENT configuration (9 language + 4 cross-modal layers at hidden 768; 80
//! tokens, 36 candidates + STOP as upstream pads), achieved GFLOP/s, next to the f32 matmul
//! peak (2048^3) and the memory bandwidth measured with candle in the same run. Every episode
//! of a batch has its own 80-token instruction (its own key/value caches) and its own
//! candidates' features, as the episodes of a server's batch do.
//!
//! `cargo bench -p vln-model --bench throughput [-- default|bert-base|prevalent] [--batches 1,8] [--seconds S]
//! [--no-baseline] [--linear] [--kernels] [--wake] [--steps-only] [--paths amx-bf16,avx512-f32]`
//! (`--linear` adds single dense layers, candle matmul vs the packed kernel; `--kernels` the
//! packed f32 / bf16 kernels on 2048^3 and the step's skinny products; `--steps-only` times the
//! language pass only once; `--no-baseline` skips the matmul/bandwidth measurements, e.g. for
//! profiling; `--paths` picks the compute paths, default the f32 kernel and every bf16 kernel;
//! `--system-malloc` leaves glibc's malloc thresholds as they are, see `vln_model::allocator`;
//! `--cpu-clock` times each call by the process's CPU time instead of the wall clock: with
//! `RAYON_NUM_THREADS=1` that is the work a call costs, whatever else the machine runs, for
//! comparing two builds on a busy machine; `--batches x` skips the steps; `--wake` how long an
//! idle worker of a two-thread pool takes to pick up a task after the pool was idle).

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use vln_model::kernels::huge::WeightBuf;
use vln_model::kernels::{Bf16Kernel, PackedLinear, PackedPrecision};
use vln_model::weights::{random_tensors, StoragePrecision};
use vln_model::{
    Architecture, CandidateInput, ComputePath, InferenceOptions, InstructionTokenizer, ModelConfig,
    ModelMetadata, Navigator, StepInput,
};

const TOKENS: usize = 80;
/// Candidates per step (plus STOP) for the single-stream configurations.
const CANDIDATES: usize = 14;
/// Candidates per step (plus STOP) for the two-stream configuration: upstream pads to 36.
const PREVALENT_CANDIDATES: usize = 36;

/// Candidates per step of a configuration.
fn candidates_for(cfg: &ModelConfig) -> usize {
    match cfg.architecture {
        Architecture::SingleStream => CANDIDATES,
        Architecture::TwoStream => PREVALENT_CANDIDATES,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Runs `f` once to warm up, then until `budget` has passed (at least 3 times); median seconds.
/// Set by `--cpu-clock`: time calls by the process's CPU time instead of the wall clock.
static CPU_CLOCK: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Seconds of CPU time used by every thread of the process so far.
fn process_cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write; the clock id is a constant libc knows.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Median seconds per call of `f` (wall clock, or CPU time with `--cpu-clock`).
fn time(budget: Duration, mut f: impl FnMut()) -> f64 {
    let cpu = CPU_CLOCK.load(std::sync::atomic::Ordering::Relaxed);
    let clock = || {
        if cpu {
            process_cpu_seconds()
        } else {
            0.0
        }
    };
    f();
    let start = Instant::now();
    let mut samples = Vec::new();
    while samples.len() < 3 || (start.elapsed() < budget && samples.len() < 200) {
        let (t, c) = (Instant::now(), clock());
        f();
        samples.push(if cpu {
            clock() - c
        } else {
            t.elapsed().as_secs_f64()
        });
    }
    median(samples)
}

fn matmul_peak(budget: Duration) -> f64 {
    let n = 2048;
    let a = Tensor::randn(0f32, 1.0, (n, n), &Device::Cpu).unwrap();
    let b = Tensor::randn(0f32, 1.0, (n, n), &Device::Cpu).unwrap();
    let t = time(budget, || {
        a.matmul(&b).unwrap();
    });
    2.0 * (n as f64).powi(3) / t / 1e9
}

/// Read bandwidth: summing a 512 MiB f32 tensor (GB/s).
/// Memory read bandwidth in GB/s, summing 512 MiB of u32 (larger than the last-level cache
/// share): `(one thread on 4 KiB pages, all threads on 4 KiB pages, all threads on the weights'
/// buffers)`. The last is what the packed weights get: 2 MiB-aligned and advised for huge pages
/// (`kernels::huge`), which lifts sequential reads where transparent huge pages are enabled.
fn bandwidth(budget: Duration) -> (f64, f64, f64) {
    use rayon::prelude::*;
    let n = 128 << 20;
    let plain: Vec<u32> = (0..n as u32).collect();
    let huge = WeightBuf::copy_of(&plain);
    let sum = |x: &[u32]| x.iter().fold(0u32, |a, &v| a.wrapping_add(v));
    let read = |x: &[u32], parallel: bool| {
        let t = time(budget, || {
            let s = if parallel {
                x.par_chunks(1 << 20)
                    .map(sum)
                    .reduce(|| 0, u32::wrapping_add)
            } else {
                sum(x)
            };
            std::hint::black_box(s);
        });
        (n * 4) as f64 / t / 1e9
    };
    (read(&plain, false), read(&plain, true), read(&huge, true))
}

/// Floating-point operations of one episode's step (multiply-add = 2), language K/V cached.
fn step_flops(cfg: &ModelConfig, tokens: usize, candidates: usize) -> f64 {
    let (h, i, l) = (
        cfg.hidden_size as f64,
        cfg.intermediate_size as f64,
        cfg.step_layers() as f64,
    );
    let c = (candidates + 1) as f64; // + STOP
    let q = 1.0 + c;
    let lang = (tokens - 1) as f64;
    let per_layer = match cfg.architecture {
        // Queries over [language ; own] keys in one attention.
        Architecture::SingleStream => {
            2.0 * q * (4.0 * h * h + 2.0 * h * i) + 4.0 * q * (lang + q) * h
        }
        // Cross-attention (query, output), self-attention (q, k, v, output), feed-forward.
        Architecture::TwoStream => {
            2.0 * q * (6.0 * h * h + 2.0 * h * i) + 4.0 * q * lang * h + 4.0 * q * q * h
        }
    };
    let inputs = 2.0 * c * cfg.candidate_input_size() as f64 * h
        + 2.0 * (h + cfg.angle_feature_size as f64) * h;
    let heads = 2.0 * h * h + 4.0 * h * h + 12.0 * h * h; // pooler, state_proj, GRU
    l * per_layer + inputs + heads
}

/// Bytes of the weights one step reads.
fn step_weight_bytes(cfg: &ModelConfig) -> f64 {
    let (h, i, l) = (
        cfg.hidden_size as f64,
        cfg.intermediate_size as f64,
        cfg.step_layers() as f64,
    );
    let per_layer_hh = match cfg.architecture {
        Architecture::SingleStream => 4.0,
        Architecture::TwoStream => 6.0,
    };
    let floats = l * (per_layer_hh * h * h + 2.0 * h * i)
        + cfg.candidate_input_size() as f64 * h
        + (h + cfg.angle_feature_size as f64) * h
        + 9.0 * h * h;
    floats * 4.0
}

fn navigator(cfg: &ModelConfig, path: ComputePath) -> Navigator {
    let vocab = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/r2r/bert-base-uncased-vocab.txt.gz");
    let tok = InstructionTokenizer::from_vocab(&vocab, cfg.max_instruction_tokens).unwrap();
    let meta = ModelMetadata {
        name: "bench".into(),
        version: "0".into(),
        trained: false,
        extra: Default::default(),
    };
    let tensors = random_tensors(cfg, 1, StoragePrecision::F32).unwrap();
    Navigator::from_parts_with_options(
        cfg.clone(),
        tok,
        meta,
        tensors,
        String::new(),
        InferenceOptions::for_path(path),
    )
    .unwrap()
}

#[allow(clippy::too_many_arguments)]
fn bench_config(
    name: &str,
    cfg: &ModelConfig,
    batches: &[usize],
    budget: Duration,
    peak: f64,
    bw: f64,
    steps_only: bool,
    paths: &[ComputePath],
) {
    for &path in paths {
        bench_path(name, cfg, batches, budget, peak, bw, steps_only, path);
    }
}

#[allow(clippy::too_many_arguments)]
fn bench_path(
    name: &str,
    cfg: &ModelConfig,
    batches: &[usize],
    budget: Duration,
    peak: f64,
    bw: f64,
    steps_only: bool,
    path: ComputePath,
) {
    let nav = navigator(cfg, path);
    let n_cands = candidates_for(cfg);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let max_b = batches.iter().copied().max().unwrap_or(1);
    // Every episode of a batch its own instruction and its own candidates' features, as in a
    // server's batch: the step reads each episode's key/value caches and features from memory,
    // not the same few from cache.
    let ids: Vec<Vec<u32>> = (0..max_b.max(8))
        .map(|_| {
            let mut v = vec![101u32];
            v.extend((0..TOKENS - 2).map(|_| rng.random_range(1000..29000)));
            v.push(102);
            v
        })
        .collect();
    let lang_t = time(if steps_only { Duration::ZERO } else { budget }, || {
        nav.encode_instruction(&ids[0]).unwrap();
    });
    let refs: Vec<&[u32]> = ids.iter().take(8).map(|v| v.as_slice()).collect();
    let lang_batched_t = time(if steps_only { Duration::ZERO } else { budget }, || {
        nav.encode_instructions(&refs).unwrap();
    }) / refs.len() as f64;
    let caches: Vec<_> = ids
        .iter()
        .map(|i| nav.encode_instruction(i).unwrap())
        .collect();
    let d = cfg.visual_feature_size;
    let feats: Vec<Vec<Vec<f32>>> = (0..max_b)
        .map(|_| {
            (0..n_cands)
                .map(|_| (0..d).map(|_| rng.random_range(0.0..1.0)).collect())
                .collect()
        })
        .collect();
    let cands: Vec<Vec<CandidateInput>> = feats
        .iter()
        .map(|episode| {
            episode
                .iter()
                .enumerate()
                .map(|(j, f)| CandidateInput {
                    feature: f,
                    heading: j as f32 * 0.4 - 3.0,
                    elevation: 0.0,
                })
                .collect()
        })
        .collect();
    let states: Vec<Vec<f32>> = caches.iter().map(|c| c.initial_state()).collect();
    let flops = step_flops(cfg, TOKENS, n_cands);
    let wbytes = step_weight_bytes(cfg) / if path.is_bf16() { 2.0 } else { 1.0 };
    println!(
        "\n## {name} [{path}]: {}, hidden {}, {} language / {} step layers, {} heads, intermediate {}; {TOKENS} tokens, {n_cands} candidates + STOP",
        cfg.architecture, cfg.hidden_size, cfg.num_hidden_layers, cfg.step_layers(), cfg.num_attention_heads, cfg.intermediate_size
    );
    println!(
        "language pass (one instruction, incl. K/V cache): {:.2} ms; {} in one call: {:.2} ms per instruction; step work {:.3} GFLOP/episode; step weights {:.1} MB (streaming once at {bw:.1} GB/s: {:.2} ms)",
        lang_t * 1e3,
        refs.len(),
        lang_batched_t * 1e3,
        flops / 1e9,
        wbytes / 1e6,
        wbytes / (bw * 1e9) * 1e3
    );
    println!("dense layers: {}", nav.compute_path());
    println!("| batch | step time (ms) | steps/s | GFLOP/s | % of matmul peak |");
    println!("|---:|---:|---:|---:|---:|");
    for &b in batches {
        let inputs: Vec<StepInput> = (0..b)
            .map(|i| StepInput {
                instruction: &caches[i % caches.len()],
                state: &states[i % caches.len()],
                heading: 0.1,
                elevation: 0.0,
                candidates: &cands[i],
            })
            .collect();
        let t = time(budget, || {
            nav.step(&inputs).unwrap();
        });
        let gflops = flops * b as f64 / t / 1e9;
        println!(
            "| {b} | {:.2} | {:.1} | {:.1} | {:.0}% |",
            t * 1e3,
            b as f64 / t,
            gflops,
            100.0 * gflops / peak
        );
    }
}

/// One dense layer `[m, k] x [k, n]`: candle's matmul against the packed kernel (GFLOP/s).
fn bench_linear(m: usize, k: usize, n: usize, budget: Duration) {
    let w = Tensor::randn(0f32, 0.02, (n, k), &Device::Cpu).unwrap();
    let b = Tensor::zeros(n, DType::F32, &Device::Cpu).unwrap();
    let x = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu).unwrap();
    let flops = 2.0 * (m * k * n) as f64;
    let plain = vln_model::nn::Linear::new(w.clone(), Some(b.clone()));
    let t_plain = time(budget, || {
        plain.forward(&x).unwrap();
    });
    let mut packed = vln_model::nn::Linear::new(w, Some(b));
    packed.pack_for_inference().unwrap();
    let t_packed = time(budget, || {
        packed.forward(&x).unwrap();
    });
    println!(
        "| {m} x {k} @ {k} x {n} | {:.3} ms ({:.1} GFLOP/s) | {} |",
        t_plain * 1e3,
        flops / t_plain / 1e9,
        if packed.is_packed() {
            format!(
                "{:.3} ms ({:.1} GFLOP/s)",
                t_packed * 1e3,
                flops / t_packed / 1e9
            )
        } else {
            "no AVX-512".to_string()
        }
    );
}

/// Packed-kernel throughput on `[m, k] x [k, n]` (GFLOP/s).
/// `--cold-weights MB`: the kernel table's weights cycle through this many MiB of copies.
static COLD_WEIGHTS_MB: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

fn packed_gflops(
    m: usize,
    k: usize,
    n: usize,
    precision: PackedPrecision,
    budget: Duration,
) -> Option<(f64, &'static str)> {
    if !PackedLinear::supported() {
        return None;
    }
    let w: Vec<f32> = (0..n * k)
        .map(|i| ((i % 251) as f32 - 125.0) * 1e-3)
        .collect();
    let x: Vec<f32> = (0..m * k)
        .map(|i| ((i % 241) as f32 - 120.0) * 1e-2)
        .collect();
    // With `--cold-weights MB`, the calls cycle through enough copies of the weights to
    // fill MB, as a pass over many layers streams them, instead of one copy held in cache.
    let cold = COLD_WEIGHTS_MB.load(std::sync::atomic::Ordering::Relaxed);
    let packed = PackedLinear::pack_with(&w, None, n, k, precision);
    let copies = (cold << 20).div_ceil(packed.weight_bytes().max(1)).max(1);
    let ps: Vec<PackedLinear> = std::iter::once(packed)
        .chain((1..copies).map(|_| PackedLinear::pack_with(&w, None, n, k, precision)))
        .collect();
    let mut out = vec![0f32; m * n];
    // Timed on a pool thread, as the model calls its products: called from outside a pool,
    // every product would also pay for handing itself to a worker and waking the caller.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(rayon::current_num_threads())
        .build()
        .ok()?;
    let mut i = 0;
    let t = pool.install(|| {
        time(budget, || {
            ps[i % ps.len()].forward(&x, m, &mut out);
            i += 1;
        })
    });
    Some((2.0 * (m * k * n) as f64 / t / 1e9, ps[0].kernel_name()))
}

/// How long an idle rayon worker takes to pick up work: after the pool has been idle for a
/// gap, a worker joins a 2 ms busy task with a task that records when it started and where.
/// A second half still on the first thread after 2 ms was never taken by the other worker.
/// This bounds what two threads can give a call of a millisecond or two after a pause.
fn bench_wake() {
    let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(2).build() else {
        return;
    };
    println!(
        "\n| pool idle before | second half taken by the other worker | median wait when taken |"
    );
    println!("|---:|---:|---:|");
    for gap_us in [0u64, 100, 1000, 5000, 20000] {
        let mut waits = Vec::new();
        let rounds = 40;
        for _ in 0..rounds {
            std::thread::sleep(Duration::from_micros(gap_us));
            let wait = pool.install(|| {
                let start = Instant::now();
                let me = rayon::current_thread_index();
                let (_, (waited, by)) = rayon::join(
                    || {
                        let end = Instant::now() + Duration::from_millis(2);
                        while Instant::now() < end {
                            std::hint::spin_loop();
                        }
                    },
                    || (start.elapsed(), rayon::current_thread_index()),
                );
                (by != me).then_some(waited.as_secs_f64() * 1e6)
            });
            waits.extend(wait);
        }
        let taken = waits.len();
        let median = if waits.is_empty() {
            "-".to_string()
        } else {
            format!("{:.0} us", median(waits))
        };
        println!("| {gap_us} us | {taken} of {rounds} | {median} |");
    }
}

/// The packed kernels' rates on 2048^3 and on the step's skinny products.
fn bench_kernels(budget: Duration, only: &[(usize, usize, usize)]) {
    let mut kinds = vec![PackedPrecision::F32];
    for k in [Bf16Kernel::Amx, Bf16Kernel::Avx512] {
        if k.available() {
            kinds.push(PackedPrecision::Bf16(k));
        }
    }
    // Split bf16 (what a bf16 model runs its near-f32 products on), on the fastest kernel.
    if let Some(k) = Bf16Kernel::best() {
        kinds.push(PackedPrecision::Bf16x3(k));
    }
    let shapes = [
        (2048, 2048, 2048),
        (16, 768, 3072),
        (16, 3072, 768),
        (37, 768, 3072),
        (512, 768, 3072),
        (80, 768, 768),
        // bert-base's step at batch 32 (32 x (15 + 2) rows): QKV, output, FFN up and down.
        (544, 768, 2304),
        (544, 768, 768),
        (544, 768, 3072),
        (544, 3072, 768),
        // The default model's language pass (80 tokens, hidden 192): QKV, FFN up and down,
        // one step layer's cached keys/values, and all four layers' stacked.
        (80, 192, 576),
        (80, 192, 768),
        (80, 768, 192),
        (79, 192, 384),
        (79, 192, 1344),
    ];
    let shapes: Vec<_> = if only.is_empty() {
        shapes.to_vec()
    } else {
        only.to_vec()
    };
    println!(
        "\n| packed kernel, GFLOP/s | {} |",
        shapes
            .iter()
            .map(|(m, k, n)| format!("{m}x{k} @ {k}x{n}"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!("|---|{}", "---:|".repeat(shapes.len()));
    for kind in kinds {
        let mut row = Vec::new();
        let mut name = "";
        for &(m, k, n) in &shapes {
            match packed_gflops(m, k, n, kind, budget) {
                Some((g, nm)) => {
                    name = nm;
                    row.push(format!("{g:.1}"));
                }
                None => row.push("-".into()),
            }
        }
        println!("| {name} | {} |", row.join(" | "));
    }
}

/// `MxKxN` as `(m, k, n)`.
fn parse_shape(s: &str) -> Option<(usize, usize, usize)> {
    let mut it = s.split('x').map(|v| v.trim().parse().ok());
    Some((it.next()??, it.next()??, it.next()??))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if !args.iter().any(|a| a == "--system-malloc") {
        vln_model::allocator::keep_freed_buffers();
    }
    let mut which = Vec::new();
    let mut batches = vec![1usize, 8, 32, 64];
    let mut seconds = 2.0f64;
    let mut baseline = true;
    let mut linear = false;
    let mut steps_only = false;
    let mut kernels = false;
    let mut wake = false;
    let mut shapes = Vec::new();
    let mut paths: Option<Vec<ComputePath>> = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--batches" => {
                batches = it
                    .next()
                    .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
                    .unwrap_or(batches)
            }
            "--no-baseline" => baseline = false,
            "--linear" => linear = true,
            "--steps-only" => steps_only = true,
            "--cpu-clock" => CPU_CLOCK.store(true, std::sync::atomic::Ordering::Relaxed),
            "--kernels" => kernels = true,
            "--wake" => wake = true,
            "--cold-weights" => {
                let mb = it.next().and_then(|s| s.parse().ok()).unwrap_or(0);
                COLD_WEIGHTS_MB.store(mb, std::sync::atomic::Ordering::Relaxed)
            }
            // `--shapes MxKxN,..`: the kernel table's shapes instead of its own list.
            "--shapes" => {
                shapes = it
                    .next()
                    .map(|s| s.split(',').filter_map(parse_shape).collect())
                    .unwrap_or_default()
            }
            "--paths" => {
                let all = ComputePath::available();
                paths = it.next().map(|s| {
                    s.split(',')
                        .filter_map(|x| all.iter().copied().find(|p| p.name() == x))
                        .collect()
                })
            }
            "--seconds" => seconds = it.next().and_then(|s| s.parse().ok()).unwrap_or(seconds),
            "default" | "bert-base" | "prevalent" => which.push(a.clone()),
            _ => {} // cargo passes --bench
        }
    }
    if which.is_empty() {
        which = vec!["default".into(), "bert-base".into()];
    }
    let budget = Duration::from_secs_f64(seconds);
    let (peak, (bw1, bw_plain, bw)) = if baseline {
        (matmul_peak(budget), bandwidth(budget))
    } else {
        (f64::NAN, (f64::NAN, f64::NAN, f64::NAN))
    };
    println!(
        "candle f32 matmul 2048^3: {peak:.1} GFLOP/s; memory read bandwidth (sum of 512 MiB): \
         {bw1:.1} GB/s on one thread, {bw_plain:.1} on {threads} (4 KiB pages), {bw:.1} on {threads} \
         in the weights' buffers (huge pages where enabled; the streaming figures below use this)",
        threads = rayon::current_num_threads()
    );
    if linear {
        println!("\n| dense layer | candle matmul | packed kernel |\n|---|---:|---:|");
        for &(m, k, n) in &[
            (16, 768, 768),
            (16, 768, 3072),
            (16, 3072, 768),
            (512, 768, 3072),
            (1024, 768, 768),
        ] {
            bench_linear(m, k, n, budget);
        }
    }
    if kernels {
        bench_kernels(budget, &shapes);
    }
    if wake {
        bench_wake();
    }
    // Default: the f32 kernel and the best bf16 kernel (and AVX512-BF16 beside AMX).
    let paths = paths.unwrap_or_else(|| {
        ComputePath::available()
            .into_iter()
            .filter(|p| {
                matches!(
                    p,
                    ComputePath::Avx512F32 | ComputePath::AmxBf16 | ComputePath::Avx512Bf16
                )
            })
            .collect()
    });
    for w in which {
        let cfg = match w.as_str() {
            "default" => ModelConfig::default(),
            "prevalent" => ModelConfig::prevalent(),
            _ => ModelConfig::bert_base(),
        };
        bench_config(&w, &cfg, &batches, budget, peak, bw, steps_only, &paths);
    }
}
