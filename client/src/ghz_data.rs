//! `vln-client ghz-data`: binary call data for ghz (`-B`), made from the benchmark, so that a
//! ghz run measures the server and the load generator, not the JSON parsing of 74k floats per
//! observation.
//!
//! ghz reads a binary file as count-delimited protobuf messages (a varint length before each
//! message). Files written to `--out`:
//! - `episode.bin`: `EpisodeRequest`s for one `Episode` stream: `start` (the instruction; no
//!   episode id, the server assigns one so concurrent calls never collide) then one `step` per
//!   move along the episode's reference path. Run with `--stream-call-count` = the number of
//!   messages, so one ghz call is one whole episode.
//! - `step.bin`: one `StepRequest` (the first observation, no episode id: ghz sends it in the
//!   `x-episode-id` metadata, one episode per ghz worker).
//! - `start.json`: the StartEpisode call data that opens one episode per ghz worker,
//!   `{"episode_id": "ghz-{{.WorkerID}}", ...}`.
//! - `manifest.json`: what was written (message counts, bytes, the episode).
//!
//! With `--by-reference` every observation names its viewpoint (`Observation.viewpoint`)
//! instead of carrying the 36 x D features, for a server started with `--features` on the
//! same store (`deploy/ghz/step-by-reference.json`).

use std::path::{Path, PathBuf};

use clap::Args;
use prost::Message;
use serde::Serialize;
use vln_api::episode_request::Message as In;
use vln_api::{EpisodeRequest, Observation, StartEpisodeRequest, StepRequest};

use crate::error::{ClientError, Result};
use crate::sim::{ObservationForm, Walker};
use crate::source::SourceArgs;

/// Arguments of `vln-client ghz-data`.
#[derive(Debug, Clone, Args)]
pub struct GhzDataArgs {
    /// Folder to write the call data into.
    #[arg(long, default_value = ".cache/ghz")]
    pub out: PathBuf,

    #[command(flatten)]
    pub source: SourceArgs,

    /// Which episode of the set (by position) to record.
    #[arg(long, default_value_t = 0)]
    pub index: usize,

    /// Most steps recorded.
    #[arg(long, default_value_t = 15)]
    pub max_steps: usize,

    /// Observations by reference (scan and viewpoint) instead of their 36 x D features.
    #[arg(long)]
    pub by_reference: bool,
}

/// What `ghz-data` wrote.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Manifest {
    /// The recorded episode.
    pub instr_id: String,
    /// Messages in `episode.bin` (pass this as `--stream-call-count`).
    pub stream_messages: usize,
    /// Steps among them.
    pub steps: usize,
    /// Size of `episode.bin`.
    pub episode_bytes: usize,
    /// Size of `step.bin`.
    pub step_bytes: usize,
    /// True when the observations are by reference (`--by-reference`).
    pub by_reference: bool,
}

/// The stream's messages for one episode: `start`, then one `step` per observation.
pub fn stream_messages(instruction: &str, observations: &[Observation]) -> Vec<EpisodeRequest> {
    let start = EpisodeRequest {
        message: Some(In::Start(StartEpisodeRequest {
            instruction: instruction.to_string(),
            ..Default::default()
        })),
    };
    std::iter::once(start)
        .chain(observations.iter().map(|o| EpisodeRequest {
            message: Some(In::Step(StepRequest {
                observation: Some(o.clone()),
                ..Default::default()
            })),
        }))
        .collect()
}

/// Count-delimited encoding: each message preceded by its length as a varint.
pub fn count_delimited<M: Message>(messages: &[M]) -> Vec<u8> {
    let mut out = Vec::new();
    for m in messages {
        // Writing into a Vec cannot run out of room.
        m.encode_length_delimited(&mut out)
            .unwrap_or_else(|_| unreachable!());
    }
    out
}

/// Observations along the episode's reference path (then STOP), at most `max_steps`.
pub fn reference_walk(
    world: &crate::sim::World,
    episode: &vln_env::Episode,
    max_steps: usize,
) -> Result<Vec<Observation>> {
    reference_walk_as(world, episode, max_steps, ObservationForm::ByValue)
}

/// [`reference_walk`] with the observations in `form`.
pub fn reference_walk_as(
    world: &crate::sim::World,
    episode: &vln_env::Episode,
    max_steps: usize,
    form: ObservationForm,
) -> Result<Vec<Observation>> {
    let mut walker = Walker::start(world, episode)?;
    walker.set_form(form);
    let mut out = Vec::new();
    for next in episode.path.iter().skip(1) {
        if out.len() >= max_steps {
            break;
        }
        let obs = walker.observation()?;
        let action = obs.candidates.iter().position(|c| &c.viewpoint_id == next);
        out.push(obs);
        match action {
            Some(a) => {
                walker.apply(a)?;
            }
            None => return Ok(out),
        }
    }
    if out.len() < max_steps {
        out.push(walker.observation()?); // the step that should answer STOP
    }
    Ok(out)
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| ClientError::Io {
        path: path.display().to_string(),
        source: e,
    })
}

/// Runs `vln-client ghz-data`.
pub fn run(args: &GhzDataArgs) -> Result<()> {
    let loaded = args.source.load()?;
    let episode = loaded.episodes.get(args.index).ok_or_else(|| {
        ClientError::Invalid(format!(
            "--index: the set has {} episodes, got {}",
            loaded.episodes.len(),
            args.index
        ))
    })?;
    let observations = reference_walk_as(
        &loaded.world,
        episode,
        args.max_steps.max(1),
        ObservationForm::from_flag(args.by_reference),
    )?;
    let messages = stream_messages(&episode.instruction, &observations);
    let episode_bin = count_delimited(&messages);
    let step_bin = count_delimited(&[StepRequest {
        observation: observations.first().cloned(),
        ..Default::default()
    }]);
    let start_json = serde_json::json!({
        "episode_id": "ghz-{{.WorkerID}}",
        "instruction": episode.instruction,
    });
    std::fs::create_dir_all(&args.out).map_err(|e| ClientError::Io {
        path: args.out.display().to_string(),
        source: e,
    })?;
    let manifest = Manifest {
        instr_id: episode.instr_id.clone(),
        stream_messages: messages.len(),
        steps: observations.len(),
        episode_bytes: episode_bin.len(),
        step_bytes: step_bin.len(),
        by_reference: args.by_reference,
    };
    write(&args.out.join("episode.bin"), &episode_bin)?;
    write(&args.out.join("step.bin"), &step_bin)?;
    write(
        &args.out.join("start.json"),
        start_json.to_string().as_bytes(),
    )?;
    let text =
        serde_json::to_string_pretty(&manifest).map_err(|e| ClientError::Invalid(e.to_string()))?;
    write(&args.out.join("manifest.json"), text.as_bytes())?;
    println!("{text}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn count_delimited_is_a_varint_length_then_the_message() {
        let obs = Observation {
            features: vec![1.0; 40], // 160 bytes packed: a two-byte varint length
            heading: 0.5,
            ..Default::default()
        };
        let msgs = stream_messages("go left", std::slice::from_ref(&obs));
        let bytes = count_delimited(&msgs);
        // Decode by hand: varint, message, varint, message.
        let mut rest = &bytes[..];
        let mut decoded = Vec::new();
        while !rest.is_empty() {
            let (mut len, mut shift, mut used) = (0usize, 0, 0);
            loop {
                let b = rest[used];
                len |= ((b & 0x7f) as usize) << shift;
                used += 1;
                shift += 7;
                if b & 0x80 == 0 {
                    break;
                }
            }
            decoded.push(EpisodeRequest::decode(&rest[used..used + len]).unwrap());
            rest = &rest[used + len..];
        }
        assert_eq!(decoded, msgs);
        assert!(bytes[0] < 0x80, "the start message is short");
        match &decoded[0].message {
            Some(In::Start(s)) => {
                assert_eq!(s.instruction, "go left");
                assert!(s.episode_id.is_empty());
            }
            other => panic!("{other:?}"),
        }
        match &decoded[1].message {
            Some(In::Step(s)) => assert_eq!(s.observation.as_ref(), Some(&obs)),
            other => panic!("{other:?}"),
        }
    }
}
