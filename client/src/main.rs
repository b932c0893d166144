//! `vln-client`: the command-line client of the VLN navigation service.
//!
//! Each subcommand lives in its own module; add a variant to [`Command`] and a match arm in
//! [`main`] to add one.

use clap::{Parser, Subcommand};

mod benchmark_cmd;
mod features_cmd;
mod score;

/// Command-line client for the Vision-and-Language Navigation service.
#[derive(Debug, Parser)]
#[command(name = "vln-client", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Score an R2R submission offline, the way the R2R leaderboard does.
    Score(score::ScoreArgs),
    /// Replay an R2R-format episode set against a server and score the trajectories.
    Replay(vln_client::replay::ReplayArgs),
    /// Run one instruction against a server, printing each step's top candidates.
    Episode(vln_client::episode::EpisodeArgs),
    /// Load-test a server with realistic episodes; prints a ghz-like summary.
    Load(vln_client::load::LoadArgs),
    /// Generate the learnable benchmark world, or score the reference agents on it.
    Benchmark(benchmark_cmd::BenchmarkArgs),
    /// Convert a precomputed-feature TSV into a feature store and back, or describe a store.
    Features(features_cmd::FeaturesArgs),
    /// Ask a server's grpc.health.v1 service; exit status 0 only when SERVING.
    Health(vln_client::health::HealthArgs),
    /// Write binary call data for ghz (-B) from the benchmark.
    GhzData(vln_client::ghz_data::GhzDataArgs),
    /// Soak a server: many episodes for a set time, good and bad requests, churn.
    Soak(vln_client::soak::SoakArgs),
}

/// Runs an async subcommand on a tokio runtime.
fn block_on<F: std::future::Future<Output = vln_client::Result<()>>>(f: F) -> anyhow::Result<()> {
    Ok(tokio::runtime::Runtime::new()?.block_on(f)?)
}

fn main() -> anyhow::Result<()> {
    vln_env::cli::exit_quietly_on_closed_stdout();
    let cli = Cli::parse();
    match cli.command {
        Command::Score(args) => score::run(&args),
        Command::Replay(args) => block_on(vln_client::replay::run(&args)),
        Command::Episode(args) => block_on(vln_client::episode::run(&args)),
        Command::Load(args) => block_on(vln_client::load::run(&args)),
        Command::Benchmark(args) => benchmark_cmd::run(args),
        Command::Features(args) => features_cmd::run(&args),
        Command::Health(args) => block_on(vln_client::health::run(&args)),
        Command::GhzData(args) => Ok(vln_client::ghz_data::run(&args)?),
        Command::Soak(args) => block_on(vln_client::soak::run(&args)),
    }
}
