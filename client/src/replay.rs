//! `vln-client replay`: runs an R2R-format episode set against a server. The client is the
//! simulator (graphs and features here, decisions on the server); N episodes run
//! concurrently; the trajectories are written in R2R submission form and scored with the
//! standard metrics, plus step-latency percentiles.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args;
use futures::stream::{self, StreamExt};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use vln_env::{score_submission, write_submission, Episode, Summary, TrajectoryEntry};

use crate::error::{ClientError, Result};
use crate::rpc::{self, percentile, Client, Transport};
use crate::sim::{ObservationForm, World};
use crate::source::SourceArgs;

/// Arguments of `vln-client replay`.
#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// Server URL.
    #[arg(long, env = "VLN_SERVER", default_value = rpc::DEFAULT_SERVER)]
    pub server: String,

    #[command(flatten)]
    pub connect: rpc::ConnectArgs,

    #[command(flatten)]
    pub source: SourceArgs,

    /// Episodes run at the same time.
    #[arg(long, default_value_t = 8)]
    pub concurrency: usize,

    /// Most steps per episode (R2R agents use 15).
    #[arg(long, default_value_t = 15)]
    pub max_steps: usize,

    /// Only the first N episodes of the set.
    #[arg(long)]
    pub limit: Option<usize>,

    /// Unary calls or one Episode stream per episode.
    #[arg(long, value_enum, default_value_t = Transport::Unary)]
    pub transport: Transport,

    #[command(flatten)]
    pub retry: rpc::RetryArgs,

    /// Send each observation by reference (its scan and viewpoint) instead of its 36 x D
    /// features; the server must have been started with `--features` on the same store.
    #[arg(long)]
    pub by_reference: bool,

    /// Write the trajectories here (R2R submission JSON; .gz compresses).
    #[arg(long)]
    pub out: Option<PathBuf>,

    /// Print one JSON object (the keys of `score --json`, plus step latency) instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Step latency percentiles, milliseconds.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct LatencyMs {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
}

impl LatencyMs {
    /// Percentiles of a sample.
    pub fn of(mut sample: Vec<Duration>) -> Self {
        sample.sort();
        let ms = |q| percentile(&sample, q).as_secs_f64() * 1e3;
        Self {
            p50: ms(50.0),
            p90: ms(90.0),
            p99: ms(99.0),
        }
    }
}

/// What a replay produced.
#[derive(Debug, Clone)]
pub struct ReplayOutcome {
    /// One trajectory per episode, in the set's order.
    pub entries: Vec<TrajectoryEntry>,
    /// The metrics of the trajectories.
    pub summary: Summary,
    /// Steps taken.
    pub steps: usize,
    /// Step latency percentiles.
    pub latency: LatencyMs,
    /// Wall time.
    pub elapsed: Duration,
    /// Calls retried because the server could not be reached.
    pub retries: usize,
}

/// JSON form of the outcome: the metric keys of `score --json` plus the step figures.
#[derive(Debug, Serialize)]
struct ReplayJson<'a> {
    #[serde(flatten)]
    summary: &'a Summary,
    steps: usize,
    step_latency_ms: &'a LatencyMs,
    seconds: f64,
}

/// Replays `episodes` against `client` with `concurrency` episodes in flight, retrying
/// unreachable-server failures with the default [`rpc::RetryPolicy`].
#[allow(clippy::too_many_arguments)]
pub async fn replay(
    client: &Client,
    world: &World,
    episodes: &[Episode],
    concurrency: usize,
    max_steps: usize,
    transport: Transport,
    progress: &ProgressBar,
) -> Result<ReplayOutcome> {
    let options = rpc::RunOptions {
        max_steps,
        transport,
        return_attention: false,
        ignore_stop: false,
        retry: rpc::RetryPolicy::default(),
    };
    replay_with(client, world, episodes, concurrency, &options, progress).await
}

/// [`replay`] with every option of an episode run (observations by value).
pub async fn replay_with(
    client: &Client,
    world: &World,
    episodes: &[Episode],
    concurrency: usize,
    options: &rpc::RunOptions,
    progress: &ProgressBar,
) -> Result<ReplayOutcome> {
    replay_as(
        client,
        world,
        episodes,
        concurrency,
        options,
        ObservationForm::ByValue,
        progress,
    )
    .await
}

/// [`replay_with`], sending the observations in `form`.
pub async fn replay_as(
    client: &Client,
    world: &World,
    episodes: &[Episode],
    concurrency: usize,
    options: &rpc::RunOptions,
    form: ObservationForm,
    progress: &ProgressBar,
) -> Result<ReplayOutcome> {
    let started = Instant::now();
    let runs: Vec<Result<rpc::EpisodeRun>> = stream::iter(episodes.iter())
        .map(|episode| {
            let mut client = client.clone();
            async move {
                let r = rpc::run_episode_as(&mut client, world, episode, "", options, form).await;
                progress.inc(1);
                r
            }
        })
        .buffered(concurrency.max(1))
        .collect()
        .await;
    let elapsed = started.elapsed();
    let mut entries = Vec::with_capacity(runs.len());
    let mut latencies = Vec::new();
    let mut retries = 0;
    for run in runs {
        let run = run?;
        retries += run.retries;
        latencies.extend(run.step_latencies);
        entries.push(run.entry);
    }
    let (summary, _) = score_submission(episodes, &world.connectivity, &entries)?;
    Ok(ReplayOutcome {
        steps: latencies.len(),
        latency: LatencyMs::of(latencies),
        entries,
        summary,
        elapsed,
        retries,
    })
}

/// Runs `vln-client replay`.
pub async fn run(args: &ReplayArgs) -> Result<()> {
    let loaded = args.source.load()?;
    let mut episodes = loaded.episodes;
    if let Some(n) = args.limit {
        episodes.truncate(n);
    }
    let mut client = rpc::connect_with(&args.server, &args.connect).await?;
    let info = rpc::model_info(&mut client).await?;
    if info.feature_size as usize != loaded.world.dim() {
        return Err(ClientError::Invalid(format!(
            "the server's model reads {} floats per view but the features in use have {}; pass --features \
             with a matching store",
            info.feature_size,
            loaded.world.dim()
        )));
    }
    let form = ObservationForm::from_flag(args.by_reference);
    rpc::check_form(&info, form)?;
    if !info.trained {
        eprintln!(
            "warning: the server's model {} is UNTRAINED; expect random behaviour",
            info.name
        );
    }
    let progress = if args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(episodes.len() as u64)
    };
    if let Ok(style) =
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes {elapsed} (eta {eta})")
    {
        progress.set_style(style);
    }
    let options = rpc::RunOptions {
        max_steps: args.max_steps,
        transport: args.transport,
        return_attention: false,
        ignore_stop: false,
        retry: args.retry.policy(),
    };
    let outcome = replay_as(
        &client,
        &loaded.world,
        &episodes,
        args.concurrency,
        &options,
        form,
        &progress,
    )
    .await?;
    progress.finish_and_clear();
    if outcome.retries > 0 {
        eprintln!(
            "note: {} calls were retried (the server was unreachable); every step was taken once",
            outcome.retries
        );
    }
    if let Some(out) = &args.out {
        write_submission(out, &outcome.entries)?;
    }
    let mut stdout = std::io::stdout().lock();
    let io = |e| ClientError::Io {
        path: "stdout".into(),
        source: e,
    };
    if args.json {
        let json = ReplayJson {
            summary: &outcome.summary,
            steps: outcome.steps,
            step_latency_ms: &outcome.latency,
            seconds: outcome.elapsed.as_secs_f64(),
        };
        writeln!(
            stdout,
            "{}",
            serde_json::to_string(&json).map_err(|e| ClientError::Invalid(e.to_string()))?
        )
        .map_err(io)?;
    } else {
        let s = &outcome.summary;
        writeln!(
            stdout,
            "episodes  {}  ({})\nTL        {:.2} m\nNE        {:.2} m\nOSR       {:.4}\nSR        {:.4}\n\
             SPL       {:.4}\nnDTW      {:.4}\nSDTW      {:.4}\nsteps     {} in {:.2} s\n\
             step latency p50 {:.3} ms  p90 {:.3} ms  p99 {:.3} ms",
            s.episodes,
            loaded.episodes_path.display(),
            s.tl,
            s.ne,
            s.osr,
            s.sr,
            s.spl,
            s.ndtw,
            s.sdtw,
            outcome.steps,
            outcome.elapsed.as_secs_f64(),
            outcome.latency.p50,
            outcome.latency.p90,
            outcome.latency.p99
        )
        .map_err(io)?;
        if let Some(out) = &args.out {
            writeln!(stdout, "trajectories written to {}", out.display()).map_err(io)?;
        }
    }
    Ok(())
}
