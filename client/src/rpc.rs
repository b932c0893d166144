//! Talking to the server: connecting, and running one episode end to end over unary calls
//! or over the `Episode` stream. Every call carries the episode id in the `x-episode-id`
//! header too, so proxies can route a whole episode to one replica.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use std::path::{Path, PathBuf};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use tonic::codegen::http::{self, HeaderValue};
use tonic::metadata::MetadataValue;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Code, Request};

use vln_api::episode_request::Message as In;
use vln_api::episode_response::Message as Out;
use vln_api::navigator_client::NavigatorClient;
use vln_api::{
    EndEpisodeRequest, EpisodeRequest, ModelInfo, StartEpisodeRequest, StartEpisodeResponse,
    StepRequest, StepResponse,
};
use vln_env::Episode;

use crate::error::{ClientError, Result};
use crate::sim::{ObservationForm, Walker, World};

/// Largest message the client sends or accepts.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// The default server URL.
pub const DEFAULT_SERVER: &str = "http://127.0.0.1:50051";

/// A gRPC client of the navigation service (over a channel that adds the API key, if any).
pub type Client = NavigatorClient<AuthChannel>;

/// An API key for servers started with `--api-key`: sent as `authorization: Bearer <key>`,
/// shown as `<hidden>`.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey(String);

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(<hidden>)")
    }
}

impl std::str::FromStr for ApiKey {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let key = s.trim();
        if key.is_empty() || !key.chars().all(|c| c.is_ascii_graphic()) {
            return Err("expected printable ASCII without spaces".into());
        }
        Ok(Self(key.to_string()))
    }
}

/// How to reach the server beyond its URL: TLS and the API key.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConnectArgs {
    /// TLS: the CA certificate (PEM) that signed the server's certificate; the URL must be
    /// `https://`.
    #[arg(long, env = "VLN_TLS_CA")]
    pub tls_ca: Option<PathBuf>,

    /// Mutual TLS: this client's certificate (PEM), signed by the CA the server trusts
    /// (`--tls-client-ca` there). Needs --tls-key.
    #[arg(long, env = "VLN_CLIENT_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,

    /// The private key of --tls-cert (PEM).
    #[arg(long, env = "VLN_CLIENT_TLS_KEY")]
    pub tls_key: Option<PathBuf>,

    /// The name to verify in the server's certificate [default: the URL's host].
    #[arg(long)]
    pub tls_domain: Option<String>,

    /// Sent as `authorization: Bearer <key>` to servers started with --api-key; never printed.
    #[arg(long, env = "VLN_API_KEY", hide_env_values = true)]
    pub api_key: Option<ApiKey>,
}

fn read_pem(flag: &str, path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| ClientError::Io {
        path: format!("{flag} {}", path.display()),
        source: e,
    })
}

impl ConnectArgs {
    /// The TLS settings, `None` for plaintext; checks that they fit the URL's scheme.
    pub fn tls(&self, url: &str) -> Result<Option<ClientTlsConfig>> {
        let https = url.starts_with("https://");
        let Some(ca) = &self.tls_ca else {
            if https {
                return Err(ClientError::Invalid(format!(
                    "{url}: an https:// server needs --tls-ca (the CA certificate that signed \
                     its certificate, PEM)"
                )));
            }
            if self.tls_cert.is_some() || self.tls_key.is_some() {
                return Err(ClientError::Invalid(
                    "--tls-cert/--tls-key: need --tls-ca and an https:// URL".into(),
                ));
            }
            return Ok(None);
        };
        if !https {
            return Err(ClientError::Invalid(format!(
                "--tls-ca is set but the URL {url} is not https://; use https://HOST:PORT"
            )));
        }
        let mut tls =
            ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read_pem("--tls-ca", ca)?));
        if let Some(domain) = &self.tls_domain {
            tls = tls.domain_name(domain.clone());
        }
        match (&self.tls_cert, &self.tls_key) {
            (None, None) => {}
            (Some(cert), Some(key)) => {
                tls = tls.identity(Identity::from_pem(
                    read_pem("--tls-cert", cert)?,
                    read_pem("--tls-key", key)?,
                ));
            }
            _ => {
                return Err(ClientError::Invalid(
                    "--tls-cert and --tls-key go together (mutual TLS)".into(),
                ))
            }
        }
        Ok(Some(tls))
    }
}

/// The channel under [`Client`]: a tonic channel that adds `authorization: Bearer <key>` to
/// every call when an API key is given.
#[derive(Clone)]
pub struct AuthChannel {
    inner: Channel,
    authorization: Option<HeaderValue>,
}

impl tonic::codegen::Service<http::Request<tonic::body::Body>> for AuthChannel {
    type Response = http::Response<tonic::body::Body>;
    type Error = tonic::transport::Error;
    type Future = std::pin::Pin<
        Box<
            dyn std::future::Future<Output = std::result::Result<Self::Response, Self::Error>>
                + Send,
        >,
    >;

    fn poll_ready(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::result::Result<(), Self::Error>> {
        tonic::codegen::Service::poll_ready(&mut self.inner, cx)
    }

    fn call(&mut self, mut request: http::Request<tonic::body::Body>) -> Self::Future {
        if let Some(v) = &self.authorization {
            request
                .headers_mut()
                .insert(http::header::AUTHORIZATION, v.clone());
        }
        Box::pin(tonic::codegen::Service::call(&mut self.inner, request))
    }
}

/// A connected channel to `url` with the TLS settings of `args`.
pub async fn channel(url: &str, args: &ConnectArgs, timeout: Duration) -> Result<Channel> {
    let connect = |e| ClientError::Connect {
        url: url.to_string(),
        source: e,
    };
    let mut endpoint = Endpoint::from_shared(url.to_string())
        .map_err(connect)?
        .tcp_nodelay(true)
        .connect_timeout(timeout);
    if let Some(tls) = args.tls(url)? {
        endpoint = endpoint.tls_config(tls).map_err(connect)?;
    }
    endpoint.connect().await.map_err(connect)
}

/// Connects to `url` (e.g. `http://127.0.0.1:50051`), plaintext and without an API key.
pub async fn connect(url: &str) -> Result<Client> {
    connect_with(url, &ConnectArgs::default()).await
}

/// Connects to `url` with TLS (`https://` and `--tls-ca`) and the API key of `args`.
pub async fn connect_with(url: &str, args: &ConnectArgs) -> Result<Client> {
    let inner = channel(url, args, Duration::from_secs(10)).await?;
    let authorization = match &args.api_key {
        None => None,
        Some(key) => Some(
            HeaderValue::from_str(&format!("Bearer {}", key.0))
                .map_err(|_| ClientError::Invalid("--api-key: not a valid header value".into()))?,
        ),
    };
    Ok(NavigatorClient::new(AuthChannel {
        inner,
        authorization,
    })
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

/// Checks that the server can take observations in `form`: by reference, its ModelInfo must
/// say `serves_viewpoint_features`.
pub fn check_form(info: &ModelInfo, form: ObservationForm) -> Result<()> {
    if form == ObservationForm::ByReference && !info.serves_viewpoint_features {
        return Err(ClientError::Invalid(
            "--by-reference: the server has no feature store (start it with --features FILE, \
             the same store as this client's --features); drop --by-reference to send the \
             features"
                .into(),
        ));
    }
    Ok(())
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
    /// Calls retried (the server was unreachable, or a stream was reopened).
    pub retries: usize,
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
        retry: RetryPolicy::default(),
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
    /// How calls that could not reach the server are retried.
    pub retry: RetryPolicy,
}

/// How calls that failed because the server could not be reached (UNAVAILABLE, or the
/// connection broke) are retried: up to `retries` times, waiting `initial_backoff`, then twice
/// as long each time up to `max_backoff` (each wait between 50% and 100% of that, at random).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Retries after the first try; 0: none.
    pub retries: u32,
    /// The first wait.
    pub initial_backoff: Duration,
    /// The longest wait.
    pub max_backoff: Duration,
}

impl Default for RetryPolicy {
    /// 8 retries from 100 ms, at most 2 s apart: about 9 s in all, enough for a replica
    /// restart or a balancer noticing a lost one.
    fn default() -> Self {
        Self {
            retries: 8,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(2),
        }
    }
}

impl RetryPolicy {
    /// No retries.
    pub fn none() -> Self {
        Self {
            retries: 0,
            ..Self::default()
        }
    }

    /// The wait before retry number `attempt` (from 0).
    pub fn backoff(&self, attempt: u32) -> Duration {
        use std::hash::{BuildHasher, Hasher};
        let full = self
            .initial_backoff
            .saturating_mul(1u32 << attempt.min(20))
            .min(self.max_backoff);
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u32(attempt);
        let jitter = 0.5 + 0.5 * (h.finish() % 1024) as f64 / 1023.0;
        full.mul_f64(jitter)
    }
}

/// The retry flags of `replay`, `episode` and `load`.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct RetryArgs {
    /// Retries of a call that could not reach the server (UNAVAILABLE, a broken connection),
    /// with exponential backoff; steps carry their number, so a retried step is never taken
    /// twice. 0: fail at once.
    #[arg(long, default_value_t = 8)]
    pub retries: u32,

    /// The first retry's wait, milliseconds (doubling, at most 2 s).
    #[arg(long, default_value_t = 100)]
    pub retry_backoff_ms: u64,
}

impl RetryArgs {
    /// The policy these flags describe.
    pub fn policy(&self) -> RetryPolicy {
        RetryPolicy {
            retries: self.retries,
            initial_backoff: Duration::from_millis(self.retry_backoff_ms),
            max_backoff: Duration::from_secs(2).max(Duration::from_millis(self.retry_backoff_ms)),
        }
    }
}

/// True for a failure worth retrying: UNAVAILABLE, a status made on this side from a broken
/// connection (a transport error carries its cause; a server's status does not), or a
/// balancer's gateway error (HTTP 502, 503, 504).
pub fn is_retryable(status: &tonic::Status) -> bool {
    // A balancer's own gateway error (HTTP 502/503/504, which gRPC maps to UNAVAILABLE) that
    // reached the client as an undecodable body.
    let gateway = status.code() == Code::Internal
        && ["status: 502", "status: 503", "status: 504"]
            .iter()
            .any(|s| status.message().contains(s));
    gateway
        || status.code() == Code::Unavailable
        || (matches!(
            status.code(),
            Code::Unknown | Code::Internal | Code::Cancelled
        ) && std::error::Error::source(status).is_some())
}

/// True when a NOT_FOUND says that the replica (and its session store) never knew the episode
/// (`vln-episode-state: unknown`), as opposed to an episode that ended or was evicted.
pub fn episode_unknown(status: &tonic::Status) -> bool {
    status
        .metadata()
        .get(vln_api::EPISODE_STATE_KEY)
        .and_then(|v| v.to_str().ok())
        == Some("unknown")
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

/// [`run_episode`] with all the options (observations by value).
pub async fn run_episode_with(
    client: &mut Client,
    world: &World,
    episode: &Episode,
    episode_id: &str,
    options: &RunOptions,
) -> Result<EpisodeRun> {
    run_episode_as(
        client,
        world,
        episode,
        episode_id,
        options,
        ObservationForm::ByValue,
    )
    .await
}

/// [`run_episode_with`], sending every observation in `form` (by reference: the server must
/// serve the world's feature store, `vln-server --features`).
pub async fn run_episode_as(
    client: &mut Client,
    world: &World,
    episode: &Episode,
    episode_id: &str,
    options: &RunOptions,
    form: ObservationForm,
) -> Result<EpisodeRun> {
    let mut walker = Walker::start(world, episode)?;
    walker.set_form(form);
    let chosen;
    let episode_id = if episode_id.is_empty() && options.transport == Transport::Unary {
        chosen = client_episode_id(&episode.instr_id);
        chosen.as_str()
    } else {
        episode_id
    };
    let mut trace = Trace::default();
    match options.transport {
        Transport::Unary => {
            run_unary(
                client,
                &mut walker,
                episode,
                episode_id,
                options,
                &mut trace,
            )
            .await?
        }
        Transport::Stream => {
            run_stream(
                client,
                &mut walker,
                episode,
                episode_id,
                options,
                &mut trace,
            )
            .await?
        }
    }
    Ok(EpisodeRun {
        entry: walker.entry(&episode.instr_id),
        stopped: walker.stopped(),
        steps: trace.steps,
        step_latencies: trace.latencies,
        step_ends: trace.ends,
        retries: trace.retries,
    })
}

/// What an episode produced so far.
#[derive(Default)]
struct Trace {
    steps: Vec<StepResponse>,
    latencies: Vec<Duration>,
    ends: Vec<Instant>,
    retries: usize,
}

impl Trace {
    /// Records a step's reply; returns the action the client takes.
    fn answered(
        &mut self,
        reply: StepResponse,
        took: Duration,
        walker: &Walker,
        ignore_stop: bool,
    ) -> usize {
        self.latencies.push(took);
        self.ends.push(Instant::now());
        let action = chosen_action(&reply, walker.candidates().len(), ignore_stop);
        self.steps.push(reply);
        action
    }
}

/// Waits before retry number `attempt` (from 0) and counts it; `false` when no retry is left.
async fn back_off(policy: &RetryPolicy, attempt: &mut u32, trace: &mut Trace) -> bool {
    if *attempt >= policy.retries {
        return false;
    }
    tokio::time::sleep(policy.backoff(*attempt)).await;
    *attempt += 1;
    trace.retries += 1;
    true
}

/// StartEpisode, Step..., EndEpisode, each retried under the policy. A step carries its
/// number, so a retry after a lost reply gets the recorded reply instead of a second step; a
/// step whose episode is gone after a failure continues from the last resume token, if any.
async fn run_unary(
    client: &mut Client,
    walker: &mut Walker,
    episode: &Episode,
    episode_id: &str,
    options: &RunOptions,
    trace: &mut Trace,
) -> Result<()> {
    let policy = options.retry;
    let start = StartEpisodeRequest {
        episode_id: episode_id.to_string(),
        instruction: episode.instruction.clone(),
        token_ids: Vec::new(),
        resume_token: Vec::new(),
    };
    let mut attempt = 0;
    let mut failed = false;
    let (id, mut token) = loop {
        let request = if episode_id.is_empty() {
            Request::new(start.clone())
        } else {
            with_episode_header(start.clone(), episode_id)
        };
        match client.start_episode(request).await {
            Ok(r) => {
                let r = r.into_inner();
                break (r.episode_id, r.resume_token);
            }
            // The first try reached the server and only its reply was lost: the episode
            // (whose id this client chose) is open.
            Err(s) if s.code() == Code::AlreadyExists && failed && !episode_id.is_empty() => {
                break (episode_id.to_string(), Vec::new())
            }
            Err(s) if is_retryable(&s) && back_off(&policy, &mut attempt, trace).await => {
                failed = true;
            }
            Err(s) => {
                return Err(ClientError::rpc(
                    format!("StartEpisode of {}", episode.instr_id),
                    s,
                ))
            }
        }
    };
    let outcome = async {
        while trace.steps.len() < options.max_steps {
            let number = trace.steps.len() as u32 + 1;
            let (mut attempt, mut failed, mut resumed) = (0, false, false);
            let (reply, took) = loop {
                let request = StepRequest {
                    episode_id: id.clone(),
                    observation: Some(walker.observation()?),
                    return_attention: options.return_attention,
                    step: number,
                };
                let t = Instant::now();
                match client.step(with_episode_header(request, &id)).await {
                    Ok(r) => break (r.into_inner(), t.elapsed()),
                    Err(s) if is_retryable(&s) && back_off(&policy, &mut attempt, trace).await => {
                        failed = true;
                    }
                    // The replica that held the episode is gone and no other has it: go on
                    // from the last resume token. After a failed try, or when the replica
                    // answering says it never knew the episode (its replica and its store
                    // record were lost between two steps), never when it says it ended.
                    Err(s)
                        if s.code() == Code::NotFound
                            && (failed || episode_unknown(&s))
                            && !resumed
                            && !token.is_empty() =>
                    {
                        resumed = true;
                        trace.retries += 1;
                        resume_unary(client, &id, &token, &policy, trace).await?;
                    }
                    Err(s) => {
                        return Err(ClientError::rpc(
                            format!("Step {number} of episode {id}"),
                            s,
                        ))
                    }
                }
            };
            if !reply.resume_token.is_empty() {
                token = reply.resume_token.clone();
            }
            let action = trace.answered(reply, took, walker, options.ignore_stop);
            if walker.apply(action)? {
                break;
            }
        }
        Ok::<(), ClientError>(())
    }
    .await;
    // End the episode even when a step failed, so the server frees the session.
    let (mut attempt, mut failed) = (0, false);
    let ended = loop {
        let request = with_episode_header(
            EndEpisodeRequest {
                episode_id: id.clone(),
            },
            &id,
        );
        match client.end_episode(request).await {
            Ok(_) => break Ok(()),
            // A try before reached the server and only its reply was lost.
            Err(s) if s.code() == Code::NotFound && failed => break Ok(()),
            Err(s) if is_retryable(&s) && back_off(&policy, &mut attempt, trace).await => {
                failed = true;
            }
            Err(s) => break Err(ClientError::rpc(format!("EndEpisode of {id}"), s)),
        }
    };
    outcome?;
    ended
}

/// StartEpisode with a resume token (unary), retried under the policy.
async fn resume_unary(
    client: &mut Client,
    id: &str,
    token: &[u8],
    policy: &RetryPolicy,
    trace: &mut Trace,
) -> Result<()> {
    let mut attempt = 0;
    loop {
        let request = with_episode_header(
            StartEpisodeRequest {
                episode_id: id.to_string(),
                resume_token: token.to_vec(),
                ..Default::default()
            },
            id,
        );
        match client.start_episode(request).await {
            Ok(_) => return Ok(()),
            Err(s) if is_retryable(&s) && back_off(policy, &mut attempt, trace).await => {}
            Err(s) => {
                return Err(ClientError::rpc(
                    format!("StartEpisode (resume) of {id}"),
                    s,
                ))
            }
        }
    }
}

/// Why a step over the stream got no reply.
enum StreamFailure {
    /// The stream ended with this status (or broke, as a client-side status).
    Status(tonic::Status),
    /// The server answered something other than a step reply.
    Invalid(String),
}

/// An open `Episode` stream.
struct EpisodeStream {
    tx: mpsc::Sender<EpisodeRequest>,
    inbound: tonic::Streaming<vln_api::EpisodeResponse>,
}

impl EpisodeStream {
    /// Opens a stream and starts (or resumes) its episode.
    async fn open(
        client: &mut Client,
        header_id: &str,
        start: StartEpisodeRequest,
    ) -> std::result::Result<(Self, StartEpisodeResponse), StreamFailure> {
        let (tx, rx) = mpsc::channel::<EpisodeRequest>(2);
        let mut request = Request::new(ReceiverStream::new(rx));
        if !header_id.is_empty() {
            if let Ok(v) = MetadataValue::try_from(header_id) {
                request.metadata_mut().insert(vln_api::EPISODE_ID_HEADER, v);
            }
        }
        // The channel has room: this cannot wait, and the receiver is alive.
        let _ = tx
            .send(EpisodeRequest {
                message: Some(In::Start(start)),
            })
            .await;
        let inbound = client
            .episode(request)
            .await
            .map_err(StreamFailure::Status)?
            .into_inner();
        let mut stream = Self { tx, inbound };
        match stream.inbound.message().await {
            Ok(Some(vln_api::EpisodeResponse {
                message: Some(Out::Started(started)),
            })) => Ok((stream, started)),
            Ok(None) => Err(StreamFailure::Status(tonic::Status::unavailable(
                "the Episode stream ended before `started`",
            ))),
            Ok(other) => Err(StreamFailure::Invalid(format!(
                "expected `started` first, got {other:?}"
            ))),
            Err(s) => Err(StreamFailure::Status(s)),
        }
    }

    /// Sends one step and waits for its reply.
    async fn step(
        &mut self,
        step: StepRequest,
    ) -> std::result::Result<StepResponse, StreamFailure> {
        let sent = self
            .tx
            .send(EpisodeRequest {
                message: Some(In::Step(step)),
            })
            .await;
        match self.inbound.message().await {
            Ok(Some(vln_api::EpisodeResponse {
                message: Some(Out::Step(r)),
            })) => Ok(r),
            Ok(None) if sent.is_err() => Err(StreamFailure::Status(tonic::Status::unavailable(
                "the Episode stream closed",
            ))),
            Ok(None) => Err(StreamFailure::Status(tonic::Status::unavailable(
                "the Episode stream ended before the step's reply",
            ))),
            Ok(other) => Err(StreamFailure::Invalid(format!(
                "expected a step reply, got {other:?}"
            ))),
            Err(s) => Err(StreamFailure::Status(s)),
        }
    }

    /// Closes the client's side (which ends the episode) and drains the replies.
    async fn close(self) -> std::result::Result<(), tonic::Status> {
        let Self { tx, mut inbound } = self;
        drop(tx);
        while inbound.message().await?.is_some() {}
        Ok(())
    }
}

/// One `Episode` stream per episode. When the stream breaks (the server is unreachable), a
/// new stream continues the episode from the last resume token (servers with
/// `--resume-secret`) and the step is sent again; without a token the episode fails.
async fn run_stream(
    client: &mut Client,
    walker: &mut Walker,
    episode: &Episode,
    episode_id: &str,
    options: &RunOptions,
    trace: &mut Trace,
) -> Result<()> {
    let policy = options.retry;
    let call = format!("Episode of {}", episode.instr_id);
    let fail = |f: StreamFailure| match f {
        StreamFailure::Status(s) => ClientError::rpc(call.clone(), s),
        StreamFailure::Invalid(m) => ClientError::Invalid(m),
    };
    let start = StartEpisodeRequest {
        episode_id: episode_id.to_string(),
        instruction: episode.instruction.clone(),
        token_ids: Vec::new(),
        resume_token: Vec::new(),
    };
    let mut attempt = 0;
    let (mut stream, started) = loop {
        match EpisodeStream::open(client, episode_id, start.clone()).await {
            Ok(opened) => break opened,
            Err(StreamFailure::Status(s))
                if is_retryable(&s) && back_off(&policy, &mut attempt, trace).await => {}
            Err(f) => return Err(fail(f)),
        }
    };
    let id = started.episode_id;
    let mut token = started.resume_token;
    while trace.steps.len() < options.max_steps {
        let number = trace.steps.len() as u32 + 1;
        let mut attempt = 0;
        let (reply, took) = loop {
            let step = StepRequest {
                episode_id: String::new(),
                observation: Some(walker.observation()?),
                return_attention: options.return_attention,
                step: number,
            };
            let t = Instant::now();
            let status = match stream.step(step).await {
                Ok(r) => break (r, t.elapsed()),
                Err(StreamFailure::Status(s)) if is_retryable(&s) && !token.is_empty() => s,
                Err(StreamFailure::Status(s)) if is_retryable(&s) => {
                    return Err(ClientError::Invalid(format!(
                        "{call}: the stream broke at step {number} ({}: {}) and the server \
                         issues no resume tokens to continue it (--resume-secret); use \
                         --transport unary with a session store to ride through a lost server",
                        s.code(),
                        s.message()
                    )))
                }
                Err(f) => return Err(fail(f)),
            };
            // Reopen: continue the episode from the last token on a new stream.
            loop {
                if !back_off(&policy, &mut attempt, trace).await {
                    return Err(ClientError::rpc(format!("Step {number} of {call}"), status));
                }
                let resume = StartEpisodeRequest {
                    episode_id: id.clone(),
                    resume_token: token.clone(),
                    ..Default::default()
                };
                match EpisodeStream::open(client, &id, resume).await {
                    Ok((reopened, _)) => {
                        stream = reopened;
                        break;
                    }
                    Err(StreamFailure::Status(s)) if is_retryable(&s) => {}
                    Err(f) => return Err(fail(f)),
                }
            }
        };
        if !reply.resume_token.is_empty() {
            token = reply.resume_token.clone();
        }
        let action = trace.answered(reply, took, walker, options.ignore_stop);
        if walker.apply(action)? {
            break;
        }
    }
    // Closing our side ends the episode. Every step is answered: a server lost now only
    // leaves the session to its idle TTL.
    match stream.close().await {
        Ok(()) => Ok(()),
        Err(s) if is_retryable(&s) => Ok(()),
        Err(s) => Err(ClientError::rpc(call, s)),
    }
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
    fn only_a_not_found_that_says_unknown_is_an_unknown_episode() {
        let with = |state: &'static str| {
            let mut s = tonic::Status::not_found("episode \"e\" not found");
            s.metadata_mut().insert(
                vln_api::EPISODE_STATE_KEY,
                tonic::metadata::MetadataValue::from_static(state),
            );
            s
        };
        assert!(episode_unknown(&with("unknown")));
        assert!(!episode_unknown(&with("ended")));
        assert!(!episode_unknown(&with("evicted")));
        assert!(!episode_unknown(&tonic::Status::not_found("no metadata")));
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
