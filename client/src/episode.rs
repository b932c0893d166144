//! `vln-client episode`: one instruction from a chosen start viewpoint, printing each step's
//! top candidates and their probabilities.

use std::io::Write;

use clap::Args;
use vln_env::Episode;

use crate::error::{ClientError, Result};
use crate::rpc::{self, Transport};
use crate::source::SourceArgs;

/// Arguments of `vln-client episode`.
#[derive(Debug, Clone, Args)]
pub struct EpisodeArgs {
    /// Server URL.
    #[arg(long, env = "VLN_SERVER", default_value = rpc::DEFAULT_SERVER)]
    pub server: String,

    #[command(flatten)]
    pub connect: rpc::ConnectArgs,

    #[command(flatten)]
    pub source: SourceArgs,

    /// The instruction [default: the first episode's].
    #[arg(long)]
    pub instruction: Option<String>,

    /// Scan of the start viewpoint [default: the first episode's].
    #[arg(long)]
    pub scan: Option<String>,

    /// Start viewpoint id [default: the first episode's start].
    #[arg(long)]
    pub start: Option<String>,

    /// Initial heading, radians [default: the first episode's].
    #[arg(long)]
    pub heading: Option<f64>,

    /// Most steps.
    #[arg(long, default_value_t = 15)]
    pub max_steps: usize,

    /// Candidates printed per step.
    #[arg(long, default_value_t = 3)]
    pub top: usize,

    #[command(flatten)]
    pub retry: rpc::RetryArgs,
}

/// Runs `vln-client episode`.
pub async fn run(args: &EpisodeArgs) -> Result<()> {
    let loaded = args.source.load()?;
    let first = loaded.episodes.first().ok_or_else(|| {
        ClientError::Invalid(format!(
            "{} has no episodes",
            loaded.episodes_path.display()
        ))
    })?;
    let scan = args.scan.clone().unwrap_or_else(|| first.scan.clone());
    let start = match (&args.start, &args.scan) {
        (Some(s), _) => s.clone(),
        (None, None) => first.start().to_string(),
        (None, Some(_)) => return Err(ClientError::Invalid("--scan needs --start too".into())),
    };
    let episode = Episode {
        instr_id: "cli_0".into(),
        path_id: 0,
        scan,
        path: vec![start],
        heading: args.heading.unwrap_or(first.heading),
        instruction: args
            .instruction
            .clone()
            .unwrap_or_else(|| first.instruction.clone()),
        distance: None,
    };
    let mut client = rpc::connect_with(&args.server, &args.connect).await?;
    let info = rpc::model_info(&mut client).await?;
    let options = rpc::RunOptions {
        max_steps: args.max_steps,
        transport: Transport::Unary,
        return_attention: false,
        ignore_stop: false,
        retry: args.retry.policy(),
    };
    let run = rpc::run_episode_with(&mut client, &loaded.world, &episode, "", &options).await?;
    if run.retries > 0 {
        eprintln!(
            "note: {} calls were retried (the server was unreachable)",
            run.retries
        );
    }
    let mut out = std::io::stdout().lock();
    let io = |e| ClientError::Io {
        path: "stdout".into(),
        source: e,
    };
    writeln!(
        out,
        "model {} {}{}",
        info.name,
        info.version,
        if info.trained || info.version.contains("UNTRAINED") {
            ""
        } else {
            " (untrained)"
        }
    )
    .map_err(io)?;
    writeln!(out, "instruction: {}", episode.instruction).map_err(io)?;
    writeln!(out, "start: {} in {}", episode.start(), episode.scan).map_err(io)?;
    let path = &run.entry.trajectory;
    for (k, reply) in run.steps.iter().enumerate() {
        let n = reply.probabilities.len().saturating_sub(1);
        let mut order: Vec<usize> = (0..reply.probabilities.len()).collect();
        order.sort_by(|&a, &b| reply.probabilities[b].total_cmp(&reply.probabilities[a]));
        let here = path.get(k).map(|p| p.0.as_str()).unwrap_or("?");
        writeln!(out, "step {:>2} at {here}: {} candidates", reply.step, n).map_err(io)?;
        for &i in order.iter().take(args.top) {
            let name = if i == n {
                "STOP".to_string()
            } else {
                format!("candidate {i}")
            };
            let chosen = if i as u32 == reply.action {
                "  <- chosen"
            } else {
                ""
            };
            writeln!(
                out,
                "    {:<14} p = {:.4}{chosen}",
                name, reply.probabilities[i]
            )
            .map_err(io)?;
        }
    }
    let last = path.last().map(|p| p.0.as_str()).unwrap_or("?");
    writeln!(
        out,
        "{} after {} steps at {last}",
        if run.stopped {
            "stopped"
        } else {
            "step limit reached"
        },
        run.steps.len()
    )
    .map_err(io)?;
    Ok(())
}
