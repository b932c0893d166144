//! Talking to the server: connecting, and running one episode end to end over unary calls
//! or over the `Episode` stream. Every call carries the episode id in the `x-episode-id`
//! header too, so proxies can route a whole episode to one replica.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::transport::{Channel, Endpoint};
use tonic::Request;

use vln_api::episode_request::Message as In;
use vln_api::episode_response::Message as Out;
use vln_api::navigator_client::NavigatorClient;
use vln_api::{
    EndEpisodeRequest, EpisodeRequest, ModelInfo, StartEpisodeRequest, StartEpisodeResponse,
    StepRequest, StepResponse,
};
use vln_env::Episode;

use crate::error::{ClientError, Result};
use crate::sim::{Walker, World};

/// Largest message the client sends or accepts.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// The default server URL.
pub const DEFAULT_SERVER: &str = "http://127.0.0.1:50051";

/// A gRPC client of the navigation service.
pub type Client = NavigatorClient<Channel>;

/// Connects to `url` (e.g. `http://127.0.0.1:50051`).
pub async fn connect(url: &str) -> Result<Client> {
    let endpoint = Endpoint::from_shared(url.to_string())
        .map_err(|e| ClientError::Connect {
            url: url.to_string(),
            source: e,
        })?
        .tcp_nodelay(true)
        .connect_timeout(Duration::from_secs(10));
    let channel = endpoint.connect().await.map_err(|e| ClientError::Connect {
        url: url.to_string(),
        source: e,
    })?;
    Ok(NavigatorClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// Wraps a message with the `x-episode-id` header.
pub fn with_episode_header<T>(message: T, episode_id: &str) -> Request<T> {
    let mut request = Request::new(message);
    if let Ok(v) = MetadataValue::try_from(episode_id) {
        request.metadata_mut().insert(vln_api::EPISODE_ID_HEADER, v);
    }
    request
}

/// Fetches the model description.
pub async fn model_info(client: &mut Client) -> Result<ModelInfo> {
    Ok(client
        .get_model_info(vln_api::GetModelInfoRequest {})
        .await
        .map_err(|s| ClientError::rpc("GetModelInfo", s))?
        .into_inner())
}

/// How an episode talks to the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    /// StartEpisode, Step..., EndEpisode.
    Unary,
    /// One `Episode` stream per episode.
    Stream,
}

/// The outcome of one episode.
#[derive(Debug, Clone)]
pub struct EpisodeRun {
    /// The walked trajectory (R2R submission form).
    pub entry: vln_env::TrajectoryEntry,
    /// Every step's reply, in order.
    pub steps: Vec<StepResponse>,
    /// Round-trip time of every Step.
    pub step_latencies: Vec<Duration>,
    /// When each Step's reply arrived.
    pub step_ends: Vec<Instant>,
    /// True when the agent chose STOP (false: it hit the step limit).
    pub stopped: bool,
}

/// A fresh client-chosen episode id: the R2R instruction id (printable, at most 64 bytes)
/// plus the process id, the time and a counter, so that ids of concurrent clients differ.
pub fn client_episode_id(instr_id: &str) -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let base: String = instr_id
        .chars()
        .map(|c| if c.is_ascii_graphic() { c } else { '_' })
        .take(64)
        .collect();
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    format!("{base}-{:x}-{nanos:x}-{n}", std::process::id())
}

/// Runs `episode` against the server: starts it, steps until STOP or `max_steps`, ends it.
/// `episode_id` is the client-chosen id; empty: over unary calls the client picks one with
/// [`client_episode_id`] (so a proxy hashing `x-episode-id` routes StartEpisode to the same
/// replica as the steps), over the stream the server assigns one.
pub async fn run_episode(
    client: &mut Client,
    world: &World,
    episode: &Episode,
    episode_id: &str,
    max_steps: usize,
    transport: Transport,
    return_attention: bool,
) -> Result<EpisodeRun> {
    let options = RunOptions {
        max_steps,
        transport,
        return_attention,
        ignore_stop: false,
    };
    run_episode_with(client, world, episode, episode_id, &options).await
}

/// How [`run_episode_with`] drives an episode.
#[derive(Clone, Copy, Debug)]
pub struct RunOptions {
    /// Most Step requests.
    pub max_steps: usize,
    /// Unary calls or the bidirectional stream.
    pub transport: Transport,
    /// Ask for the language attention.
    pub return_attention: bool,
    /// Load testing: when the server answers STOP, move to its most probable candidate instead
    /// (STOP only at a dead end), so every episode runs `max_steps` steps.
    pub ignore_stop: bool,
}

/// The action the client takes: the server's, or with `ignore_stop` the most probable move
/// when the server said STOP (index `candidates`) and there is a move to make.
fn chosen_action(reply: &StepResponse, candidates: usize, ignore_stop: bool) -> usize {
    let action = reply.action as usize;
    if !ignore_stop || action < candidates || candidates == 0 {
        return action;
    }
    reply
        .probabilities
        .iter()
        .take(candidates)
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(action, |(i, _)| i)
}

/// [`run_episode`] with all the options.
pub async fn run_episode_with(
    client: &mut Client,
    world: &World,
    episode: &Episode,
    episode_id: &str,
    options: &RunOptions,
) -> Result<EpisodeRun> {
    let RunOptions {
        max_steps,
        transport,
        return_attention,
        ignore_stop,
    } = *options;
    let mut walker = Walker::start(world, episode)?;
    let chosen;
    let episode_id = if episode_id.is_empty() && transport == Transport::Unary {
        chosen = client_episode_id(&episode.instr_id);
        chosen.as_str()
    } else {
        episode_id
    };
    let start = StartEpisodeRequest {
        episode_id: episode_id.to_string(),
        instruction: episode.instruction.clone(),
        token_ids: Vec::new(),
        resume_token: Vec::new(),
    };
    let mut steps = Vec::new();
    let mut latencies = Vec::new();
    let mut ends = Vec::new();
    match transport {
        Transport::Unary => {
            let request = if episode_id.is_empty() {
                Request::new(start)
            } else {
                with_episode_header(start, episode_id)
            };
            let started: StartEpisodeResponse = client
                .start_episode(request)
                .await
                .map_err(|s| ClientError::rpc(format!("StartEpisode of {}", episode.instr_id), s))?
                .into_inner();
            let id = started.episode_id;
            let outcome = async {
                while steps.len() < max_steps {
                    let observation = walker.observation()?;
                    let request = StepRequest {
                        episode_id: id.clone(),
                        observation: Some(observation),
                        return_attention,
                    };
                    let t = Instant::now();
                    let reply = client
                        .step(with_episode_header(request, &id))
                        .await
                        .map_err(|s| {
                            ClientError::rpc(format!("Step {} of episode {id}", steps.len() + 1), s)
                        })?
                        .into_inner();
                    latencies.push(t.elapsed());
                    ends.push(Instant::now());
                    let action = chosen_action(&reply, walker.candidates().len(), ignore_stop);
                    steps.push(reply);
                    if walker.apply(action)? {
                        break;
                    }
                }
                Ok::<(), ClientError>(())
            }
            .await;
            // End the episode even when a step failed, so the server frees the session.
            let ended = client
                .end_episode(with_episode_header(
                    EndEpisodeRequest {
                        episode_id: id.clone(),
                    },
                    &id,
                ))
                .await
                .map_err(|s| ClientError::rpc(format!("EndEpisode of {id}"), s));
            outcome?;
            ended?;
        }
        Transport::Stream => {
            let (tx, rx) = mpsc::channel::<EpisodeRequest>(2);
            let mut request = Request::new(ReceiverStream::new(rx));
            if !episode_id.is_empty() {
                if let Ok(v) = MetadataValue::try_from(episode_id) {
                    request.metadata_mut().insert(vln_api::EPISODE_ID_HEADER, v);
                }
            }
            tx.send(EpisodeRequest {
                message: Some(In::Start(start)),
            })
            .await
            .map_err(|_| {
                ClientError::Invalid("the Episode stream closed before it started".into())
            })?;
            let mut inbound = client
                .episode(request)
                .await
                .map_err(|s| ClientError::rpc(format!("Episode of {}", episode.instr_id), s))?
                .into_inner();
            let rpc = |s| ClientError::rpc(format!("Episode of {}", episode.instr_id), s);
            match inbound.message().await.map_err(rpc)? {
                Some(vln_api::EpisodeResponse {
                    message: Some(Out::Started(_)),
                }) => {}
                other => {
                    return Err(ClientError::Invalid(format!(
                        "expected `started` first, got {other:?}"
                    )))
                }
            }
            while steps.len() < max_steps {
                let observation = walker.observation()?;
                let step = StepRequest {
                    episode_id: String::new(),
                    observation: Some(observation),
                    return_attention,
                };
                let t = Instant::now();
                tx.send(EpisodeRequest {
                    message: Some(In::Step(step)),
                })
                .await
                .map_err(|_| ClientError::Invalid("the Episode stream closed".into()))?;
                let reply = match inbound.message().await.map_err(rpc)? {
                    Some(vln_api::EpisodeResponse {
                        message: Some(Out::Step(r)),
                    }) => r,
                    other => {
                        return Err(ClientError::Invalid(format!(
                            "expected a step reply, got {other:?}"
                        )))
                    }
                };
                latencies.push(t.elapsed());
                ends.push(Instant::now());
                let action = chosen_action(&reply, walker.candidates().len(), ignore_stop);
                steps.push(reply);
                if walker.apply(action)? {
                    break;
                }
            }
            // Closing our side ends the episode.
            drop(tx);
            while let Some(_extra) = inbound.message().await.map_err(rpc)? {}
        }
    }
    Ok(EpisodeRun {
        entry: walker.entry(&episode.instr_id),
        stopped: walker.stopped(),
        steps,
        step_latencies: latencies,
        step_ends: ends,
    })
}

/// Latency percentiles (nearest rank) of a sample, in the same unit.
pub fn percentile(sorted: &[Duration], q: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    let rank = ((q / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_chosen_ids_are_valid_and_distinct() {
        let a = client_episode_id("3000002_0");
        let b = client_episode_id("3000002_0");
        assert_ne!(a, b);
        assert!(a.starts_with("3000002_0-"));
        let odd = client_episode_id(&format!("has space{}", "x".repeat(200)));
        assert!(odd.chars().all(|c| c.is_ascii_graphic()), "{odd}");
        assert!(odd.len() <= 128, "{}", odd.len());
    }

    #[test]
    fn nearest_rank_percentiles_by_hand() {
        let ms = |v: u64| Duration::from_millis(v);
        let s: Vec<Duration> = (1..=10).map(ms).collect();
        assert_eq!(percentile(&s, 50.0), ms(5));
        assert_eq!(percentile(&s, 90.0), ms(9));
        assert_eq!(percentile(&s, 99.0), ms(10));
        assert_eq!(percentile(&s, 0.0), ms(1));
        assert_eq!(percentile(&[], 50.0), Duration::ZERO);
    }
}

#[cfg(test)]
mod ignore_stop_tests {
    use super::*;

    fn reply(action: u32, probabilities: &[f32]) -> StepResponse {
        StepResponse {
            action,
            probabilities: probabilities.to_vec(),
            ..Default::default()
        }
    }

    #[test]
    fn stop_becomes_the_most_probable_move_only_when_asked() {
        // Three candidates and STOP (index 3), STOP most probable.
        let r = reply(3, &[0.1, 0.3, 0.2, 0.4]);
        assert_eq!(chosen_action(&r, 3, false), 3);
        assert_eq!(chosen_action(&r, 3, true), 1);
        // A move is kept as it is.
        assert_eq!(chosen_action(&reply(2, &[0.1, 0.3, 0.5, 0.1]), 3, true), 2);
        // A dead end: STOP stays STOP.
        assert_eq!(chosen_action(&reply(0, &[1.0]), 0, true), 0);
    }
}
