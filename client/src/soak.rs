//! `vln-client soak`: many concurrent episodes against one server for a set time, with good
//! and bad requests and churn (episodes ending, abandoned ones reaped by the idle TTL or
//! evicted to make room, episodes coming back after their TTL, bad starts, unknown ids).
//! It passes when no call broke the API's promises (a bad request got its code, a good one
//! its answer), the server's resident memory stayed flat after the warm-up, and every
//! session was gone at the end (the `vln_sessions_active` gauge and `GetModelInfo`).
//! `server/bench/soak.sh` starts a server with a short idle TTL and a small session cap and
//! runs this against it.

mod probe;
mod worker;

use std::time::{Duration, Instant};

use clap::Args;
use serde::Serialize;
use vln_api::navigator_client::NavigatorClient;

use crate::error::{ClientError, Result};
use worker::{Tally, Worker};

/// Flags of `vln-client soak`.
#[derive(Debug, Args)]
pub struct SoakArgs {
    /// The server.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Its metrics page (`http://HOST:PORT/metrics`), to check the sessions gauge.
    #[arg(long)]
    pub metrics: Option<String>,
    /// Its process id, to sample its resident memory.
    #[arg(long)]
    pub server_pid: Option<u32>,
    /// Seconds to run.
    #[arg(long, env = "SOAK_SECONDS", default_value_t = 600.0)]
    pub duration: f64,
    /// Concurrent episodes.
    #[arg(long, default_value_t = 64)]
    pub concurrency: usize,
    /// Seconds at the start whose memory samples are not judged (default: a fifth of the
    /// run, at least 10 s).
    #[arg(long)]
    pub warmup: Option<f64>,
    /// Largest resident-memory growth after the warm-up that passes, MiB.
    #[arg(long, default_value_t = 32.0)]
    pub max_rss_growth_mib: f64,
    /// Seed of the episode mix.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// What a soak measured.
#[derive(Debug, Serialize)]
pub struct SoakReport {
    /// Seconds the episodes ran.
    pub seconds: f64,
    /// Concurrent workers.
    pub concurrency: usize,
    /// Episodes by kind.
    pub episodes: std::collections::BTreeMap<&'static str, u64>,
    /// Good steps answered.
    pub steps: usize,
    /// Good steps per second.
    pub steps_per_second: f64,
    /// Step latency percentiles, milliseconds.
    pub step_p50_ms: f64,
    /// 99th percentile.
    pub step_p99_ms: f64,
    /// Slowest step.
    pub step_max_ms: f64,
    /// Promised refusals, by request and code.
    pub expected_refusals: std::collections::BTreeMap<String, u64>,
    /// Calls that broke a promise.
    pub unexpected_errors: u64,
    /// The first of them.
    pub unexpected_messages: Vec<String>,
    /// Resident memory just after the warm-up, MiB (median of the samples around it).
    pub rss_after_warmup_mib: Option<f64>,
    /// Resident memory at the end of the run, MiB (median of the last samples).
    pub rss_end_mib: Option<f64>,
    /// The largest sample, MiB.
    pub rss_max_mib: Option<f64>,
    /// End minus after-warm-up, MiB.
    pub rss_growth_mib: Option<f64>,
    /// `vln_sessions_active` once the run was over and the idle sessions reaped.
    pub sessions_gauge_end: Option<f64>,
    /// `GetModelInfo.active_sessions` then.
    pub active_sessions_end: u32,
    /// Seconds from the end of the run until no session was open.
    pub drain_seconds: f64,
}

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

fn percentile(sorted: &[u32], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    f64::from(sorted[i]) / 1000.0
}

/// Runs the soak and prints its report; an error when it did not pass.
pub async fn run(args: &SoakArgs) -> Result<()> {
    let report = soak(args).await?;
    if args.json {
        println!("{}", serde_json::to_string(&report).unwrap_or_default());
    } else {
        print_report(&report);
    }
    let mut failed = Vec::new();
    if report.unexpected_errors > 0 {
        failed.push(format!("{} unexpected errors", report.unexpected_errors));
    }
    if report
        .rss_growth_mib
        .is_some_and(|g| g > args.max_rss_growth_mib)
    {
        failed.push(format!(
            "resident memory grew {:.1} MiB after the warm-up (at most {} allowed)",
            report.rss_growth_mib.unwrap_or(0.0),
            args.max_rss_growth_mib
        ));
    }
    if report.sessions_gauge_end.is_some_and(|g| g != 0.0) || report.active_sessions_end != 0 {
        failed.push(format!(
            "sessions still open at the end (gauge {:?}, GetModelInfo {})",
            report.sessions_gauge_end, report.active_sessions_end
        ));
    }
    if report.steps == 0 {
        failed.push("no step was answered".into());
    }
    if failed.is_empty() {
        Ok(())
    } else {
        Err(ClientError::Invalid(format!(
            "soak failed: {}",
            failed.join("; ")
        )))
    }
}

async fn soak(args: &SoakArgs) -> Result<SoakReport> {
    let client = NavigatorClient::connect(args.server.clone())
        .await
        .map_err(|e| ClientError::Invalid(format!("connecting to {}: {e}", args.server)))?;
    let info = client
        .clone()
        .get_model_info(vln_api::GetModelInfoRequest {})
        .await
        .map_err(|s| ClientError::Invalid(format!("GetModelInfo: {s}")))?
        .into_inner();
    let idle_ttl = info.limits.as_ref().map_or(300.0, |l| l.idle_ttl_seconds);
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(args.duration.max(1.0));
    let workers: Vec<_> = (0..args.concurrency.max(1))
        .map(|i| {
            let w = Worker::new(client.clone(), i, args.seed, &info, deadline);
            tokio::spawn(w.run())
        })
        .collect();

    // Resident memory, every two seconds while the workers run.
    let mut samples: Vec<(f64, u64)> = Vec::new();
    let mut finished = futures::future::join_all(workers);
    let tallies = loop {
        tokio::select! {
            done = &mut finished => break done,
            () = tokio::time::sleep(Duration::from_secs(2)) => {
                if let Some(rss) = args.server_pid.and_then(probe::rss_bytes) {
                    samples.push((started.elapsed().as_secs_f64(), rss));
                }
            }
        }
    };
    let seconds = started.elapsed().as_secs_f64();
    let mut tally = Tally::default();
    for t in tallies {
        match t {
            Ok(t) => tally.merge(t),
            Err(e) => {
                tally.unexpected += 1;
                tally.messages.push(format!("a worker panicked: {e}"));
            }
        }
    }

    // Every session must be gone once the idle ones are reaped.
    let drain_started = Instant::now();
    let drain_limit = Duration::from_secs_f64(idle_ttl * 2.0 + 10.0);
    let (mut gauge, mut active);
    loop {
        active = client
            .clone()
            .get_model_info(vln_api::GetModelInfoRequest {})
            .await
            .map(|r| r.into_inner().active_sessions)
            .unwrap_or(u32::MAX);
        gauge = match &args.metrics {
            Some(url) => probe::http_get(url)
                .await
                .ok()
                .and_then(|page| probe::gauge(&page, "vln_sessions_active")),
            None => None,
        };
        if (active == 0 && gauge.is_none_or(|g| g == 0.0)) || drain_started.elapsed() > drain_limit
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    if args.metrics.is_some() && gauge.is_none() {
        tally.unexpected += 1;
        tally
            .messages
            .push("the metrics page has no vln_sessions_active gauge".into());
    }

    let warmup = args.warmup.unwrap_or((seconds / 5.0).max(10.0));
    let after: Vec<u64> = samples
        .iter()
        .filter(|(t, _)| *t >= warmup)
        .map(|&(_, r)| r)
        .collect();
    let window = (after.len() / 10).max(1);
    let (rss_after, rss_end) = if after.len() >= 2 {
        (
            Some(probe::median(&after[..window])),
            Some(probe::median(&after[after.len() - window..])),
        )
    } else {
        (None, None)
    };
    let mut step_us = std::mem::take(&mut tally.step_us);
    step_us.sort_unstable();
    Ok(SoakReport {
        seconds,
        concurrency: args.concurrency,
        episodes: tally.episodes,
        steps: step_us.len(),
        steps_per_second: step_us.len() as f64 / seconds,
        step_p50_ms: percentile(&step_us, 0.50),
        step_p99_ms: percentile(&step_us, 0.99),
        step_max_ms: percentile(&step_us, 1.0),
        expected_refusals: tally.expected,
        unexpected_errors: tally.unexpected,
        unexpected_messages: tally.messages,
        rss_after_warmup_mib: rss_after.map(mib),
        rss_end_mib: rss_end.map(mib),
        rss_max_mib: samples.iter().map(|&(_, r)| r).max().map(mib),
        rss_growth_mib: rss_after.zip(rss_end).map(|(a, e)| mib(e) - mib(a)),
        sessions_gauge_end: gauge,
        active_sessions_end: active,
        drain_seconds: drain_started.elapsed().as_secs_f64(),
    })
}

fn print_report(r: &SoakReport) {
    println!(
        "soak: {:.0} s, {} concurrent episodes, {} good steps ({:.1}/s)",
        r.seconds, r.concurrency, r.steps, r.steps_per_second
    );
    println!(
        "step latency: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        r.step_p50_ms, r.step_p99_ms, r.step_max_ms
    );
    println!("episodes:");
    for (k, v) in &r.episodes {
        println!("  {k}: {v}");
    }
    println!("promised refusals:");
    for (k, v) in &r.expected_refusals {
        println!("  {k}: {v}");
    }
    println!("unexpected errors: {}", r.unexpected_errors);
    for m in &r.unexpected_messages {
        println!("  {m}");
    }
    let f = |v: Option<f64>| v.map_or_else(|| "n/a".to_string(), |x| format!("{x:.1} MiB"));
    println!(
        "server resident memory: after warm-up {}, end {}, max {}, growth {}",
        f(r.rss_after_warmup_mib),
        f(r.rss_end_mib),
        f(r.rss_max_mib),
        f(r.rss_growth_mib)
    );
    println!(
        "at the end: sessions gauge {}, GetModelInfo.active_sessions {} ({:.1} s after the run)",
        r.sessions_gauge_end
            .map_or_else(|| "n/a".to_string(), |g| g.to_string()),
        r.active_sessions_end,
        r.drain_seconds
    );
}
