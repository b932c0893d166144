//! Resident memory against the session accounting: starts a server in this process on a model
//! directory, opens N sessions through gRPC (StartEpisode with T-token instructions), and
//! compares the growth of the process's resident memory (VmRSS in /proc/self/status) with the
//! bytes the server accounts for them (`GetModelInfo.session_memory_bytes`, what
//! `--max-session-memory` is checked against).
//!
//! `cargo bench -p vln-server --bench session_memory -- --model DIR [--sessions N]
//! [--tokens T] [--precision f32|bf16|auto] [--json]`
//!
//! `--sizing` only prints the bytes one session holds at several instruction lengths (what
//! the server accounts: its instruction, its state, its bookkeeping with a server-assigned id),
//! without starting any: the rows of the sizing table in server/README.md.
//!
//! Defaults: the bundled model, 200 sessions, the model's longest instruction
//! (`max_instruction_tokens`), f32. `server/bench/session_memory.sh` makes the bert-base model
//! and runs this for it and for the bundled model. The baseline is taken after a few episodes
//! were started and ended (weights paged in, thread pools and allocator arenas warm), so the
//! growth is the sessions' and the transient buffers of a language pass that the allocator
//! keeps. With `--json`, one object: `{"model":..,"sessions":N,"tokens":T,
//! "accounted_bytes":A,"rss_growth_bytes":G,"accounted_per_session":..,
//! "rss_per_session":..,"rss_over_accounted":R}`.

use std::path::PathBuf;
use std::time::Duration;

use vln_api::navigator_client::NavigatorClient;
use vln_api::{EndEpisodeRequest, GetModelInfoRequest, StartEpisodeRequest};
use vln_server::memory::MemoryBudget;
use vln_server::{Backend, ServerConfig};

/// Resident memory of this process, bytes (VmRSS).
fn rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("reading /proc/self/status");
    let line = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .expect("VmRSS in /proc/self/status");
    let kb: u64 = line
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .expect("VmRSS value in kB");
    kb * 1024
}

fn mib(b: f64) -> String {
    format!("{:.1} MiB", b / (1024.0 * 1024.0))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut model = root.join("models/default");
    let mut sessions = 200usize;
    let mut tokens: Option<usize> = None;
    let mut precision = "f32".to_string();
    let mut json = false;
    let mut sizing = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--model" => model = it.next().map(PathBuf::from).expect("--model DIR"),
            "--sessions" => {
                sessions = it
                    .next()
                    .and_then(|s| s.parse().ok())
                    .expect("--sessions N")
            }
            "--tokens" => {
                tokens = Some(it.next().and_then(|s| s.parse().ok()).expect("--tokens T"))
            }
            "--precision" => precision = it.next().cloned().expect("--precision f32|bf16|auto"),
            "--json" => json = true,
            "--sizing" => sizing = true,
            _ => {} // cargo passes --bench
        }
    }
    if sizing {
        print_sizing(&model, &precision);
        return;
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("tokio runtime");
    runtime.block_on(run(model, sessions, tokens, precision, json));
}

/// Bytes per session at several lengths, and how many fit in 1 GiB.
fn print_sizing(model: &std::path::Path, precision: &str) {
    let backend = Backend::load_with_precision(model, precision).unwrap_or_else(|e| panic!("{e}"));
    let d = backend.description();
    let id = vln_server::sessions::new_episode_id();
    println!("| model | H | L | tokens | bytes per session | sessions per GiB | 4096 sessions |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    let mut lengths = vec![12, 40, 80, d.max_tokens];
    lengths.retain(|&t| t >= 3 && t <= d.max_tokens);
    lengths.dedup();
    for t in lengths {
        let bytes = backend.session_bytes_for(t)
            + vln_server::sessions::SessionStore::<vln_server::backend::Instruction>::bookkeeping_bytes(&id);
        println!(
            "| {} ({}) | {} | {} | {t} | {bytes} ({}) | {} | {:.1} GiB |",
            d.name,
            model.display(),
            d.hidden_size,
            d.num_layers,
            bytesize::ByteSize(bytes as u64).display().iec(),
            (1u64 << 30) / bytes as u64,
            4096.0 * bytes as f64 / (1u64 << 30) as f64
        );
    }
}

async fn run(
    model: PathBuf,
    sessions: usize,
    tokens: Option<usize>,
    precision: String,
    json: bool,
) {
    let backend = std::sync::Arc::new(
        Backend::load_with_precision(&model, &precision).unwrap_or_else(|e| panic!("{e}")),
    );
    let d = backend.description().clone();
    let tokens = tokens.unwrap_or(d.max_tokens).clamp(3, d.max_tokens);
    let probe = backend
        .tokenize("go")
        .expect("tokenizing a probe instruction");
    let (cls, sep) = (probe.ids[0], probe.ids[probe.ids.len() - 1]);
    let config = ServerConfig {
        listen: "127.0.0.1:0".parse().expect("address"),
        metrics_listen: "off".into(),
        model: Some(model.clone()),
        precision: <vln_server::config::PrecisionArg as clap::ValueEnum>::from_str(
            &precision, false,
        )
        .unwrap_or_else(|e| panic!("precision: {e}")),
        max_sessions: sessions + 16,
        // Far above what N sessions hold: this measures, it does not refuse.
        max_session_memory: MemoryBudget::Bytes(1 << 50),
        idle_ttl: 3600.0,
        ..ServerConfig::default()
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = vln_server::start_with_backend(config, backend.clone(), async move {
        let _ = stop_rx.await;
    })
    .await
    .expect("server starts");
    let mut client = NavigatorClient::connect(format!("http://{}", server.addr))
        .await
        .expect("connects");
    // Different words per session (the ids only need to be in the vocabulary).
    let words = (d.vocab_size as u32).saturating_sub(1).max(1);
    let instruction = |s: usize| -> Vec<u32> {
        let mut ids = vec![cls];
        ids.extend((0..tokens - 2).map(|i| 1 + ((s * 31 + i * 7) as u32) % words));
        ids.push(sep);
        ids
    };
    let start = |s: usize| StartEpisodeRequest {
        episode_id: format!("mem-{s}"),
        token_ids: instruction(s),
        ..Default::default()
    };
    // Warm-up: weights paged in, thread pools and allocator arenas started.
    for s in 0..4 {
        let id = client
            .start_episode(start(1_000_000 + s))
            .await
            .expect("warm-up StartEpisode")
            .into_inner()
            .episode_id;
        client
            .end_episode(EndEpisodeRequest { episode_id: id })
            .await
            .expect("warm-up EndEpisode");
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let info = |mut c: NavigatorClient<_>| async move {
        c.get_model_info(GetModelInfoRequest {})
            .await
            .expect("GetModelInfo")
            .into_inner()
    };
    let accounted0 = info(client.clone()).await.session_memory_bytes;
    let rss0 = rss_bytes();
    for s in 0..sessions {
        client
            .start_episode(start(s))
            .await
            .unwrap_or_else(|e| panic!("StartEpisode {s}: {e}"));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let rss1 = rss_bytes();
    let after = info(client.clone()).await;
    let accounted = after.session_memory_bytes - accounted0;
    assert_eq!(after.active_sessions as usize, sessions, "open sessions");
    for s in 0..sessions {
        client
            .end_episode(EndEpisodeRequest {
                episode_id: format!("mem-{s}"),
            })
            .await
            .expect("EndEpisode");
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let rss2 = rss_bytes();
    let growth = rss1 as f64 - rss0 as f64;
    let ratio = growth / accounted as f64;
    let per_session = accounted as f64 / sessions as f64;
    if json {
        println!(
            "{{\"model\":{:?},\"hidden\":{},\"layers\":{},\"sessions\":{sessions},\"tokens\":{tokens},\
             \"accounted_bytes\":{accounted},\"rss_growth_bytes\":{},\"accounted_per_session\":{per_session:.0},\
             \"rss_per_session\":{:.0},\"rss_over_accounted\":{ratio:.4},\"rss_after_end_bytes\":{}}}",
            d.name,
            d.hidden_size,
            d.num_layers,
            growth as i64,
            growth / sessions as f64,
            rss2 as i64 - rss0 as i64,
        );
    } else {
        println!(
            "model {} (hidden {}, {} layers, {}), {sessions} sessions of {tokens} tokens",
            model.display(),
            d.hidden_size,
            d.num_layers,
            d.compute_path
        );
        println!(
            "  accounted (GetModelInfo.session_memory_bytes): {accounted} bytes = {} ({per_session:.0} bytes per session: its instruction {} bytes at 3 tokens + {} per further token, plus state and bookkeeping)",
            mib(accounted as f64),
            d.instruction_bytes.at_three_tokens,
            d.instruction_bytes.per_token
        );
        println!(
            "  resident memory: {} before, {} with the sessions open: growth {} ({:.0} bytes per session)",
            mib(rss0 as f64),
            mib(rss1 as f64),
            mib(growth),
            growth / sessions as f64
        );
        println!(
            "  growth / accounted = {ratio:.4} ({:+.1}%); after ending them all: {} above the baseline (the allocator keeps freed pages)",
            (ratio - 1.0) * 100.0,
            mib(rss2 as f64 - rss0 as f64)
        );
    }
    let _ = stop_tx.send(());
    let _ = server.wait().await;
}
