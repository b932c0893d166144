//! `vln-client load`: a load generator running realistic episodes (the client walks the
//! graph with the server's actions) at a given concurrency, for a given number of steps or a
//! given duration, printing a ghz-like summary: requests/s, latency distribution, errors by
//! code. Bounded and on loopback by default.

use std::collections::BTreeMap;
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Args;
use serde::Serialize;
use tokio::sync::Mutex;

use crate::error::{ClientError, Result};
use crate::rpc::{self, percentile, Transport};
use crate::sim::{ObservationForm, World};
use crate::source::SourceArgs;

/// Arguments of `vln-client load`.
#[derive(Debug, Clone, Args)]
pub struct LoadArgs {
    /// Server URL.
    #[arg(long, env = "VLN_SERVER", default_value = rpc::DEFAULT_SERVER)]
    pub server: String,

    #[command(flatten)]
    pub connect: rpc::ConnectArgs,

    #[command(flatten)]
    pub source: SourceArgs,

    /// Episodes in flight at the same time.
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,

    /// HTTP/2 connections to the server, the episodes spread over them round-robin (ghz's
    /// `--connections`). Each connection is one task on either side that frames all of its
    /// streams, so many episodes on one connection queue behind it.
    #[arg(long, default_value_t = 1)]
    pub connections: usize,

    /// Stop after this many Step requests (whichever of --requests/--duration comes first).
    #[arg(long)]
    pub requests: Option<usize>,

    /// Stop after this many seconds [default: 10 when --requests is not given].
    #[arg(long)]
    pub duration: Option<f64>,

    /// Steps not measured at the start (warm-up), over all workers.
    #[arg(long, default_value_t = 0)]
    pub warmup: usize,

    /// Most steps per episode.
    #[arg(long, default_value_t = 15)]
    pub max_steps: usize,
    /// When the model answers STOP, move to its most probable candidate instead, so every
    /// episode runs --max-steps steps (for benchmarking untrained models that stop at once;
    /// the walk is then not the model's).
    #[arg(long)]
    pub ignore_stop: bool,

    /// Unary calls or one Episode stream per episode.
    #[arg(long, value_enum, default_value_t = Transport::Unary)]
    pub transport: Transport,

    #[command(flatten)]
    pub retry: rpc::RetryArgs,

    /// Send each observation by reference (its scan and viewpoint) instead of its 36 x D
    /// features; the server must have been started with `--features` on the same store.
    #[arg(long)]
    pub by_reference: bool,

    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// The load test's result.
#[derive(Debug, Clone, Serialize)]
pub struct LoadSummary {
    /// Episodes in flight.
    pub concurrency: usize,
    /// Measured Step requests answered OK.
    pub count: usize,
    /// Episodes completed.
    pub episodes: usize,
    /// Measured wall time, seconds.
    pub total_s: f64,
    /// OK steps per second.
    pub requests_per_s: f64,
    /// Latency percentiles (10, 25, 50, 75, 90, 95, 99), milliseconds.
    pub latency_ms: BTreeMap<String, f64>,
    /// Mean latency, ms.
    pub average_ms: f64,
    /// Fastest, ms.
    pub fastest_ms: f64,
    /// Slowest, ms.
    pub slowest_ms: f64,
    /// Calls by status code name (`OK` for the steps answered).
    pub status: BTreeMap<String, usize>,
}

#[derive(Default)]
struct Tally {
    /// (reply time, latency) of every step that got a reply.
    steps: Vec<(Instant, Duration)>,
    episodes: usize,
    errors: BTreeMap<String, usize>,
}

/// The measured part of a run: the first `warmup` replies (in arrival order, whatever episode
/// they belong to) are left out, and the window starts when the last of them arrived (at
/// `started` without warm-up). Returns the window's start and the latencies in it.
fn measured_window(
    steps: &[(Instant, Duration)],
    warmup: usize,
    started: Instant,
) -> (Instant, Vec<Duration>) {
    let mut by_time: Vec<(Instant, Duration)> = steps.to_vec();
    by_time.sort_by_key(|s| s.0);
    if warmup == 0 {
        return (started, by_time.into_iter().map(|s| s.1).collect());
    }
    let from = by_time
        .get(warmup.min(by_time.len()).saturating_sub(1))
        .map_or(started, |s| s.0);
    let kept = by_time.into_iter().skip(warmup).map(|s| s.1).collect();
    (from, kept)
}

/// Runs the load test.
pub async fn load(
    args: &LoadArgs,
    world: &World,
    episodes: &[vln_env::Episode],
) -> Result<LoadSummary> {
    if episodes.is_empty() {
        return Err(ClientError::Invalid("no episodes to run".into()));
    }
    if args.connections == 0 {
        return Err(ClientError::Invalid(
            "--connections: expected at least 1".into(),
        ));
    }
    let mut client = rpc::connect_with(&args.server, &args.connect).await?;
    let mut clients = vec![client.clone()];
    for _ in 1..args.connections.min(args.concurrency.max(1)) {
        clients.push(rpc::connect_with(&args.server, &args.connect).await?);
    }
    let form = ObservationForm::from_flag(args.by_reference);
    if form == ObservationForm::ByReference {
        rpc::check_form(&rpc::model_info(&mut client).await?, form)?;
    }
    let duration = match (args.requests, args.duration) {
        (_, Some(d)) => Some(Duration::try_from_secs_f64(d).map_err(|_| {
            ClientError::Invalid(format!(
                "--duration: expected non-negative seconds, got {d}"
            ))
        })?),
        (None, None) => Some(Duration::from_secs(10)),
        (Some(_), None) => None,
    };
    let limit = args.requests.map(|n| n + args.warmup);
    let next_episode = Arc::new(AtomicUsize::new(0));
    let steps_started = Arc::new(AtomicUsize::new(0));
    let tally = Arc::new(Mutex::new(Tally::default()));
    let started = Instant::now();
    let deadline = duration.map(|d| started + d);
    let mut workers = Vec::new();
    for w in 0..args.concurrency.max(1) {
        let mut client = clients[w % clients.len()].clone();
        let world = world.clone();
        let episodes: Vec<vln_env::Episode> = episodes.to_vec();
        let (next_episode, steps_started, tally) =
            (next_episode.clone(), steps_started.clone(), tally.clone());
        let (max_steps, transport, ignore_stop, retry) = (
            args.max_steps,
            args.transport,
            args.ignore_stop,
            args.retry.policy(),
        );
        workers.push(tokio::spawn(async move {
            loop {
                if deadline.is_some_and(|d| Instant::now() >= d)
                    || limit.is_some_and(|n| steps_started.load(Ordering::SeqCst) >= n)
                {
                    break;
                }
                let k = next_episode.fetch_add(1, Ordering::SeqCst);
                let episode = &episodes[k % episodes.len()];
                let budget = limit.map_or(max_steps, |n| {
                    max_steps.min(
                        n.saturating_sub(steps_started.load(Ordering::SeqCst))
                            .max(1),
                    )
                });
                steps_started.fetch_add(budget, Ordering::SeqCst);
                let options = rpc::RunOptions {
                    max_steps: budget,
                    transport,
                    return_attention: false,
                    ignore_stop,
                    retry,
                };
                let result =
                    rpc::run_episode_as(&mut client, &world, episode, "", &options, form).await;
                let mut t = tally.lock().await;
                match result {
                    Ok(run) => {
                        // Give back the unused budget (the episode stopped early).
                        steps_started.fetch_sub(budget - run.steps.len(), Ordering::SeqCst);
                        t.episodes += 1;
                        t.steps
                            .extend(run.step_ends.into_iter().zip(run.step_latencies));
                    }
                    Err(e) => {
                        let code = e
                            .code()
                            .map_or_else(|| "client error".to_string(), |c| format!("{c:?}"));
                        *t.errors.entry(code).or_default() += 1;
                    }
                }
            }
        }));
    }
    for w in workers {
        w.await
            .map_err(|e| ClientError::Invalid(format!("load worker: {e}")))?;
    }
    let end = Instant::now();
    let t = tally.lock().await;
    let (measured_from, mut sorted) = measured_window(&t.steps, args.warmup, started);
    let total = end.saturating_duration_since(measured_from);
    sorted.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let latency_ms = [10.0, 25.0, 50.0, 75.0, 90.0, 95.0, 99.0]
        .iter()
        .map(|&q| (format!("p{q}"), ms(percentile(&sorted, q))))
        .collect();
    let mut status = t.errors.clone();
    status.insert("OK".into(), sorted.len());
    let average_ms = if sorted.is_empty() {
        0.0
    } else {
        sorted.iter().map(|&d| ms(d)).sum::<f64>() / sorted.len() as f64
    };
    Ok(LoadSummary {
        concurrency: args.concurrency.max(1),
        count: sorted.len(),
        episodes: t.episodes,
        total_s: total.as_secs_f64(),
        requests_per_s: if total.is_zero() {
            0.0
        } else {
            sorted.len() as f64 / total.as_secs_f64()
        },
        latency_ms,
        average_ms,
        fastest_ms: sorted.first().map_or(0.0, |&d| ms(d)),
        slowest_ms: sorted.last().map_or(0.0, |&d| ms(d)),
        status,
    })
}

/// The ghz-like text form.
pub fn format_summary(s: &LoadSummary) -> String {
    let mut out = String::new();
    out += "Summary:\n";
    out += &format!("  Concurrency:  {} episodes\n", s.concurrency);
    out += &format!(
        "  Count:        {} steps ({} episodes)\n",
        s.count, s.episodes
    );
    out += &format!("  Total:        {:.2} s\n", s.total_s);
    out += &format!("  Slowest:      {:.3} ms\n", s.slowest_ms);
    out += &format!("  Fastest:      {:.3} ms\n", s.fastest_ms);
    out += &format!("  Average:      {:.3} ms\n", s.average_ms);
    out += &format!("  Requests/sec: {:.1}\n\n", s.requests_per_s);
    out += "Latency distribution:\n";
    for q in ["p10", "p25", "p50", "p75", "p90", "p95", "p99"] {
        if let Some(v) = s.latency_ms.get(q) {
            out += &format!("  {}% in {:.3} ms\n", &q[1..], v);
        }
    }
    out += "\nStatus code distribution:\n";
    for (code, n) in &s.status {
        out += &format!(
            "  [{code}]  {n} {}\n",
            if code == "OK" {
                "steps"
            } else {
                "episodes failed"
            }
        );
    }
    out
}

/// Runs `vln-client load`.
pub async fn run(args: &LoadArgs) -> Result<()> {
    let loaded = args.source.load()?;
    let summary = load(args, &loaded.world, &loaded.episodes).await?;
    let mut out = std::io::stdout().lock();
    let io = |e| ClientError::Io {
        path: "stdout".into(),
        source: e,
    };
    if args.json {
        writeln!(
            out,
            "{}",
            serde_json::to_string(&summary).map_err(|e| ClientError::Invalid(e.to_string()))?
        )
        .map_err(io)?;
    } else {
        write!(out, "{}", format_summary(&summary)).map_err(io)?;
    }
    Ok(())
}

#[cfg(test)]
mod window_tests {
    use super::*;

    #[test]
    fn warmup_drops_the_first_replies_by_arrival_and_starts_the_window_at_the_last_of_them() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let lat = |ms: u64| Duration::from_millis(ms);
        // Two episodes' steps, reported out of arrival order (episode by episode).
        let steps = vec![
            (at(10), lat(10)),
            (at(40), lat(30)),
            (at(70), lat(30)),
            (at(20), lat(20)),
            (at(50), lat(30)),
        ];
        let (from, kept) = measured_window(&steps, 2, t0);
        assert_eq!(from, at(20));
        let mut kept = kept;
        kept.sort();
        assert_eq!(kept, vec![lat(30), lat(30), lat(30)]);
        let (from, kept) = measured_window(&steps, 0, t0);
        assert_eq!((from, kept.len()), (t0, 5));
        // More warm-up than replies: nothing measured.
        assert!(measured_window(&steps, 9, t0).1.is_empty());
    }
}
