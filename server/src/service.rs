//! The tonic implementation of `vln.v1.Navigator`. A Step goes one way, top to bottom in
//! [`Shared::step`]: validate and convert the request once (validate -> step) -> check the
//! session out, rebuilding it when another replica held it (failover -> sessions) -> the
//! compute engine (batcher -> backend -> model) -> the reply (step) -> commit: mirror, check
//! the session back in (failover -> sessions) -> send.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use prost::Message;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Code, Request, Response, Status, Streaming};
use tracing::Instrument;

use vln_api::episode_request::Message as In;
use vln_api::episode_response::Message as Out;
use vln_api::{
    EndEpisodeRequest, EndEpisodeResponse, EpisodeRequest, EpisodeResponse, GetModelInfoRequest,
    ModelInfo, StartEpisodeRequest, StartEpisodeResponse, StepRequest, StepResponse,
};

use crate::backend::{Backend, Instruction};
use crate::batcher::Batcher;
use crate::error::{Result, ServiceError};
use crate::failover::{Committed, Failover, Source};
use crate::features::ViewpointFeatures;
use crate::record::now_unix_ms;
use crate::sessions::{EndReason, Resumed, SessionStore, StepSlot};
use crate::status::code_label;
use crate::step::StepJob;
use crate::validate::InstructionInput;
use crate::{metrics, step, validate};

/// State shared by every RPC.
pub struct Shared {
    /// The model (its description, the tokenizer and the token-id checks).
    pub backend: Arc<Backend>,
    /// Open sessions.
    pub sessions: Arc<SessionStore<Instruction>>,
    /// The compute engine: the only way to the model (steps and language passes).
    pub engine: Batcher<Instruction>,
    /// GetModelInfo's static part.
    pub info: ModelInfo,
    /// Turns true when shutdown begins.
    pub stop: watch::Receiver<bool>,
    /// Mirroring, rebuilding and resume tokens.
    pub failover: Failover,
    /// The feature store of by-reference observations (`--features`), when configured.
    pub features: Option<Arc<ViewpointFeatures>>,
}

/// The `Navigator` service.
#[derive(Clone)]
pub struct NavigatorService {
    shared: Arc<Shared>,
}

impl NavigatorService {
    /// A service over the shared state.
    pub fn new(shared: Arc<Shared>) -> Self {
        Self { shared }
    }
}

/// Records the outcome of one RPC (or stream message) and converts the error.
fn finish<T>(
    method: &'static str,
    started: Instant,
    result: Result<T>,
) -> std::result::Result<T, Status> {
    let result = result.map_err(Status::from);
    let code = match &result {
        Ok(_) => Code::Ok,
        Err(s) => s.code(),
    };
    metrics::request(method, code_label(code), started.elapsed());
    if let Err(status) = &result {
        if code == Code::Internal {
            tracing::error!(method, error = %status.message(), "request failed");
        } else {
            tracing::debug!(method, code = ?code, error = %status.message(), "request rejected");
        }
    }
    result
}

impl Shared {
    async fn start_episode(
        &self,
        req: StartEpisodeRequest,
        header: Option<&str>,
    ) -> Result<StartEpisodeResponse> {
        if !req.resume_token.is_empty() {
            return self.resume_episode(req, header).await;
        }
        let requested = validate::resolve_episode_id(header, &req.episode_id)?;
        self.sessions.admit(requested.as_deref())?;
        let tokens = match validate::instruction(&req.instruction, &req.token_ids)? {
            InstructionInput::Text(text) => self.backend.tokenize(text)?,
            InstructionInput::Ids(ids) => self.backend.check_token_ids(ids)?,
        };
        // Room for the session, held while the instruction is encoded.
        let reservation = self.sessions.reserve(
            requested.as_deref(),
            self.backend.session_bytes_for(tokens.ids.len()),
        )?;
        let encoded = self.engine.encode(tokens.ids.clone()).await?;
        let episode_id = requested.unwrap_or_else(crate::sessions::new_episode_id);
        let created_unix_ms = now_unix_ms();
        let record = self.failover.record(
            &episode_id,
            0,
            created_unix_ms,
            &encoded.instruction,
            &encoded.initial_state,
            Vec::new(),
        );
        self.failover.mirror_start(&record).await?;
        let opened = self.sessions.open(
            reservation,
            Some(episode_id.clone()),
            encoded.instruction,
            encoded.initial_state,
            encoded.memory_bytes,
            Resumed {
                steps: 0,
                created_unix_ms,
                last_reply: Vec::new(),
            },
        );
        if let Err(e) = opened {
            if !matches!(e, ServiceError::EpisodeExists { .. }) {
                self.failover.forget(&episode_id).await;
            }
            return Err(e);
        }
        tracing::Span::current().record("episode_id", episode_id.as_str());
        tracing::debug!(
            tokens = tokens.ids.len(),
            truncated = tokens.truncated,
            "episode started"
        );
        Ok(StartEpisodeResponse {
            episode_id,
            token_ids: tokens.ids,
            tokens: tokens.tokens,
            truncated: tokens.truncated,
            model_name: self.info.name.clone(),
            model_version: self.info.version.clone(),
            max_steps: self.sessions.limits().max_steps,
            resumed_steps: 0,
            resume_token: self.failover.resume_token(&record),
        })
    }

    /// StartEpisode with a resume token: continues the episode where the token left it.
    async fn resume_episode(
        &self,
        req: StartEpisodeRequest,
        header: Option<&str>,
    ) -> Result<StartEpisodeResponse> {
        if !req.instruction.is_empty() || !req.token_ids.is_empty() {
            return Err(ServiceError::invalid(
                crate::resume::FIELD,
                "a resumed episode keeps its instruction: leave instruction and token_ids empty",
            ));
        }
        let record = self.failover.open_token(&req.resume_token)?;
        if let Some(asked) = validate::resolve_episode_id(header, &req.episode_id)? {
            if asked != record.episode_id {
                return Err(ServiceError::invalid(
                    "episode_id",
                    format!(
                        "the resume token is for episode {:?}, the request names {asked:?}; \
                         leave episode_id empty or send the token's id",
                        record.episode_id
                    ),
                ));
            }
        }
        self.sessions.admit(Some(&record.episode_id))?;
        tracing::Span::current().record("episode_id", record.episode_id.as_str());
        let (episode_id, steps, token_ids) = (
            record.episode_id.clone(),
            record.steps,
            record.token_ids.clone(),
        );
        self.failover.restore(record.clone(), Source::Token).await?;
        self.failover.mirror_put(&record).await;
        Ok(StartEpisodeResponse {
            episode_id,
            token_ids,
            tokens: Vec::new(),
            truncated: false,
            model_name: self.info.name.clone(),
            model_version: self.info.version.clone(),
            max_steps: self.sessions.limits().max_steps,
            resumed_steps: steps,
            resume_token: self.failover.resume_token(&record),
        })
    }

    /// One Step, from the request to its reply; `stream_id` is the episode of the Episode
    /// stream that carries it.
    async fn step(
        &self,
        req: StepRequest,
        header: Option<&str>,
        stream_id: Option<&str>,
    ) -> Result<StepResponse> {
        // 1. The request, checked and converted once.
        let episode_id = validate::step_episode_id(header, &req.episode_id, stream_id)?;
        tracing::Span::current().record("episode_id", episode_id.as_str());
        let observation = Arc::new(validate::observation(
            req.observation,
            self.backend.description().feature_size,
            self.features.as_deref(),
        )?);
        let requested = req.step;
        // 2. The session, checked out for this step (rebuilt here if another replica had it).
        let mut slot = self
            .failover
            .checkout_or_restore(&episode_id, requested)
            .await?;
        // At most one redo: when the store shows that another replica advanced the episode,
        // the local copy is dropped, rebuilt from the store and the step computed again (or,
        // when the store holds the very step asked for, its recorded reply sent).
        let mut redone = false;
        loop {
            let checkout = match slot {
                StepSlot::Run(checkout) => checkout,
                StepSlot::Replay(bytes) => return replay(&episode_id, requested, &bytes),
            };
            // 3. The model, through the compute engine's queue.
            let job = StepJob {
                episode_id: episode_id.clone(),
                instruction: checkout.instruction().clone(),
                state: checkout.state().to_vec(),
                observation: observation.clone(),
            };
            let result = self.engine.run(job).await?;
            // 4. The reply, and 5. the step stored: mirrored, then checked back in.
            let reply = step::reply(
                &episode_id,
                checkout.step(),
                &observation,
                &result,
                req.return_attention,
            )?;
            match self.failover.commit(checkout, result.state, reply).await? {
                Committed::Answered(reply) => return Ok(reply),
                Committed::Stale if redone => {
                    return Err(ServiceError::Unavailable(format!(
                        "episode {episode_id:?} is being advanced by another replica at the \
                         same time; send one step at a time"
                    )))
                }
                Committed::Stale => {
                    redone = true;
                    slot = self
                        .failover
                        .checkout_or_restore(&episode_id, requested)
                        .await?;
                }
            }
        }
    }

    async fn end_episode(
        &self,
        req: EndEpisodeRequest,
        header: Option<&str>,
    ) -> Result<EndEpisodeResponse> {
        let episode_id = validate::require_episode_id(header, &req.episode_id)?;
        tracing::Span::current().record("episode_id", episode_id.as_str());
        let steps = match self.sessions.end(&episode_id, EndReason::Ended) {
            Ok(ended) => {
                self.failover.forget(&episode_id).await;
                ended.steps
            }
            Err(e @ ServiceError::EpisodeNotFound { .. }) => {
                self.failover.end_remote(&episode_id, e).await?
            }
            Err(e) => return Err(e),
        };
        Ok(EndEpisodeResponse { episode_id, steps })
    }

    fn model_info(&self) -> ModelInfo {
        let mut info = self.info.clone();
        info.active_sessions = self.sessions.len() as u32;
        info.session_memory_bytes = self.sessions.memory_bytes() as u64;
        info
    }

    /// Serves one Episode stream until the client closes it, an error, or shutdown.
    async fn run_stream(
        self: Arc<Self>,
        header: Option<String>,
        mut inbound: Streaming<EpisodeRequest>,
        tx: mpsc::Sender<std::result::Result<EpisodeResponse, Status>>,
    ) {
        let mut stop = self.stop.clone();
        let mut episode: Option<String> = None;
        // True when the stream broke (the client or a proxy went away) rather than closed or
        // failed on a bad message: the episode's record then stays in the session store, so
        // that the client can resume it on a new stream (the record expires after the idle TTL).
        let mut broken = false;
        loop {
            let next = tokio::select! {
                biased;
                m = inbound.message() => m,
                _ = stopped(&mut stop) => {
                    let _ = tx.send(Err(Status::unavailable(
                        "the server is shutting down; this episode has ended"))).await;
                    break;
                }
            };
            let started = Instant::now();
            let (method, reply) = match next {
                Ok(None) => break,
                Err(status) => {
                    let status = crate::size_limit::map_status(status);
                    broken = !matches!(
                        status.code(),
                        Code::ResourceExhausted | Code::InvalidArgument | Code::OutOfRange
                    );
                    metrics::request("Episode", code_label(status.code()), started.elapsed());
                    let _ = tx.send(Err(status)).await;
                    break;
                }
                Ok(Some(EpisodeRequest {
                    message: Some(In::Start(start)),
                })) => {
                    let r = if episode.is_some() {
                        Err(ServiceError::invalid(
                            "start",
                            "this stream's episode has already started; one stream is one episode",
                        ))
                    } else {
                        self.start_episode(start, header.as_deref()).await
                    };
                    if let Ok(s) = &r {
                        episode = Some(s.episode_id.clone());
                    }
                    ("Episode.start", r.map(Out::Started))
                }
                Ok(Some(EpisodeRequest {
                    message: Some(In::Step(step)),
                })) => {
                    let r = match &episode {
                        None => Err(ServiceError::invalid(
                            "step",
                            "the first message of an Episode stream must be `start`",
                        )),
                        Some(id) => self.step(step, header.as_deref(), Some(id)).await,
                    };
                    ("Episode.step", r.map(Out::Step))
                }
                Ok(Some(EpisodeRequest { message: None })) => (
                    "Episode",
                    Err(ServiceError::invalid(
                        "message",
                        "expected `start` or `step`, got neither",
                    )),
                ),
            };
            match finish(method, started, reply) {
                Ok(out) => {
                    if tx
                        .send(Ok(EpisodeResponse { message: Some(out) }))
                        .await
                        .is_err()
                    {
                        broken = true;
                        break;
                    }
                }
                Err(status) => {
                    let _ = tx.send(Err(status)).await;
                    break;
                }
            }
        }
        if let Some(id) = episode {
            // At shutdown, and when the stream broke, the session stays in the store, so the
            // episode can go on elsewhere (a client resuming it on a new stream must not find
            // it ended by the old one).
            if self.sessions.end(&id, EndReason::StreamClosed).is_ok()
                && !*self.stop.borrow()
                && !broken
            {
                self.failover.forget(&id).await;
            } else if broken {
                tracing::info!(
                    episode_id = %id,
                    "the Episode stream broke: its record stays in the session store for a resume"
                );
            }
        }
    }
}

/// The recorded reply of a retried step, sent again as it was.
fn replay(episode_id: &str, step: u32, bytes: &[u8]) -> Result<StepResponse> {
    let reply = StepResponse::decode(bytes).map_err(|e| {
        ServiceError::Internal(format!(
            "the recorded reply of step {step} of episode {episode_id:?} does not decode: {e}"
        ))
    })?;
    metrics::step_replayed();
    tracing::info!(step, "step retried: its recorded reply is sent again");
    Ok(reply)
}

/// Resolves once the shutdown flag is true (never if its sender is gone while false).
pub async fn stopped(stop: &mut watch::Receiver<bool>) {
    loop {
        if *stop.borrow_and_update() {
            return;
        }
        if stop.changed().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}

fn span(method: &'static str) -> tracing::Span {
    tracing::info_span!("rpc", method, episode_id = tracing::field::Empty)
}

#[tonic::async_trait]
impl vln_api::navigator_server::Navigator for NavigatorService {
    async fn start_episode(
        &self,
        request: Request<StartEpisodeRequest>,
    ) -> std::result::Result<Response<StartEpisodeResponse>, Status> {
        let started = Instant::now();
        let result = async {
            let header = validate::header_episode_id(request.metadata())?;
            self.shared
                .start_episode(request.into_inner(), header.as_deref())
                .await
        }
        .instrument(span("StartEpisode"))
        .await;
        finish("StartEpisode", started, result).map(Response::new)
    }

    async fn step(
        &self,
        request: Request<StepRequest>,
    ) -> std::result::Result<Response<StepResponse>, Status> {
        let started = Instant::now();
        let result = async {
            let header = validate::header_episode_id(request.metadata())?;
            self.shared
                .step(request.into_inner(), header.as_deref(), None)
                .await
        }
        .instrument(span("Step"))
        .await;
        finish("Step", started, result).map(Response::new)
    }

    async fn end_episode(
        &self,
        request: Request<EndEpisodeRequest>,
    ) -> std::result::Result<Response<EndEpisodeResponse>, Status> {
        let started = Instant::now();
        let result = async {
            let header = validate::header_episode_id(request.metadata())?;
            self.shared
                .end_episode(request.into_inner(), header.as_deref())
                .await
        }
        .instrument(span("EndEpisode"))
        .await;
        finish("EndEpisode", started, result).map(Response::new)
    }

    async fn get_model_info(
        &self,
        _request: Request<GetModelInfoRequest>,
    ) -> std::result::Result<Response<ModelInfo>, Status> {
        let started = Instant::now();
        finish("GetModelInfo", started, Ok(self.shared.model_info())).map(Response::new)
    }

    type EpisodeStream =
        Pin<Box<dyn Stream<Item = std::result::Result<EpisodeResponse, Status>> + Send + 'static>>;

    async fn episode(
        &self,
        request: Request<Streaming<EpisodeRequest>>,
    ) -> std::result::Result<Response<Self::EpisodeStream>, Status> {
        let header = validate::header_episode_id(request.metadata()).map_err(Status::from)?;
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let shared = self.shared.clone();
        tokio::spawn(
            shared
                .run_stream(header, inbound, tx)
                .instrument(span("Episode")),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}
