//! The request path from raw protobuf bytes: the fuzzer's bytes are a list of commands, each
//! decoded with prost as a request message (or, for the `Episode` stream, cut into gRPC
//! frames that tonic's own decoder reads) and sent to the `Navigator` trait methods of an
//! in-process service on a tiny model. One episode (the *live* one) is kept open across
//! inputs, so the fuzzer reaches steps deep into an episode; commands can aim at it.
//!
//! Checked after every command: no INTERNAL (except tonic's own for an undecodable stream
//! frame, as gRPC specifies), a step's probabilities are finite and sum to 1, an answered step
//! of the live episode is its next one, and **a refused request leaves the live episode as it
//! was** (a retry of its last step gets the very reply recorded before). After every input:
//! the episodes it started are ended, and only the live one is still open.
//!
//! Command layout: `op: u8`, `len: u16` little endian, `len` bytes of payload. The low three
//! bits of `op` pick the call ([`op::START`] ...), the high bits modify it ([`op::LIVE`] ...).

use std::sync::{Arc, Mutex, OnceLock};

use prost::Message;
use tokio::sync::watch;
use tokio_stream::StreamExt;
use tonic::codegen::Bytes;
use tonic::metadata::MetadataValue;
use tonic::{Code, Request, Status};

use vln_api::episode_request::Message as In;
use vln_api::navigator_server::Navigator;
use vln_api::{
    Candidate, EndEpisodeRequest, EpisodeRequest, GetModelInfoRequest, Observation,
    StartEpisodeRequest, StepRequest, StepResponse,
};

use crate::config::ServerConfig;
use crate::service::{NavigatorService, Shared};
use crate::sessions::SessionStore;

use super::tiny_model;

/// The bits of a command's `op` byte.
pub mod op {
    /// Low three bits: `StartEpisode`; the payload is a `StartEpisodeRequest`.
    pub const START: u8 = 0;
    /// `Step`; the payload is a `StepRequest`.
    pub const STEP: u8 = 1;
    /// `EndEpisode`; the payload is an `EndEpisodeRequest`.
    pub const END: u8 = 2;
    /// `GetModelInfo` (the payload is ignored).
    pub const INFO: u8 = 3;
    /// The `Episode` stream; the payload is frames: `len: u16` (high bit set: the bytes go
    /// unframed), then `len & 0x7fff` bytes of an `EpisodeRequest`.
    pub const STREAM: u8 = 4;
    /// The body's episode id is replaced by the live episode's.
    pub const LIVE: u8 = 0x08;
    /// The `x-episode-id` header carries the live episode's id.
    pub const HEADER_LIVE: u8 = 0x10;
    /// The `x-episode-id` header carries the body's episode id (or `"x"` when it is empty).
    pub const HEADER_BODY: u8 = 0x20;
    /// Step: `step` is set to the live episode's next step number; StartEpisode: the live
    /// episode's last resume token is sent.
    pub const NUMBERED: u8 = 0x40;
    /// Step (also in a stream): a missing observation, or one without features, gets a valid
    /// observation's.
    pub const TEMPLATE: u8 = 0x80;
}

/// Most commands read from one input.
const MAX_COMMANDS: usize = 32;
/// The step limit of the fuzzed server (small, so the limit is reached).
const MAX_STEPS: u32 = 12;
/// The session cap of the fuzzed server (small, so it is reached).
const MAX_SESSIONS: usize = 16;
/// The live episode's id.
const LIVE_ID: &str = "fuzz-live";

/// The episode kept open across inputs.
struct Live {
    /// Steps answered.
    steps: u32,
    /// The last answered step's reply (its resume token cleared), when known.
    last_reply: Option<StepResponse>,
}

struct Harness {
    rt: tokio::runtime::Runtime,
    service: NavigatorService,
    _stop: watch::Sender<bool>,
    live: Option<Live>,
    /// The live episode's latest resume token, kept after it ended (so it can be resumed).
    last_token: Vec<u8>,
    template: Observation,
}

static HARNESS: OnceLock<Mutex<Harness>> = OnceLock::new();

/// Runs one fuzz input through the service (see the module docs); panics on a bug.
pub fn request_path(data: &[u8]) {
    let harness = HARNESS.get_or_init(|| Mutex::new(Harness::new()));
    let mut h = harness.lock().unwrap_or_else(|p| p.into_inner());
    h.run(data);
}

/// A valid observation of the tiny model: 36 x 8 features and three candidates.
fn template() -> Observation {
    let d = tiny_model::FEATURE_SIZE;
    Observation {
        features: (0..36 * d).map(|i| ((i % 17) as f32 - 8.0) / 8.0).collect(),
        heading: 0.5,
        elevation: 0.0,
        candidates: [(0u32, "a"), (12, "b"), (30, "c")]
            .into_iter()
            .map(|(v, id)| Candidate {
                view_index: v,
                heading: v as f32 * std::f32::consts::FRAC_PI_6,
                elevation: 0.0,
                viewpoint_id: id.into(),
            })
            .collect(),
        ..Default::default()
    }
}

/// Commands to start a corpus with: a started episode stepped to its end, each call of the
/// API once, a stream episode, and the live episode stepped, retried and ended.
pub fn seed_inputs() -> Vec<(String, Vec<u8>)> {
    let cmd = |op: u8, payload: &[u8]| {
        let mut out = vec![op];
        out.extend_from_slice(&(payload.len() as u16).to_le_bytes());
        out.extend_from_slice(payload);
        out
    };
    let start = |id: &str, text: &str| {
        StartEpisodeRequest {
            episode_id: id.into(),
            instruction: text.into(),
            ..Default::default()
        }
        .encode_to_vec()
    };
    let step = |id: &str, n: u32| {
        StepRequest {
            episode_id: id.into(),
            observation: Some(template()),
            step: n,
            ..Default::default()
        }
        .encode_to_vec()
    };
    let end = |id: &str| {
        EndEpisodeRequest {
            episode_id: id.into(),
        }
        .encode_to_vec()
    };
    let frame = |m: EpisodeRequest| {
        let b = m.encode_to_vec();
        let mut out = (b.len() as u16).to_le_bytes().to_vec();
        out.extend_from_slice(&b);
        out
    };
    let mut seeds = Vec::new();
    let walk = "walk past the kitchen and stop at the second door on the left";
    let mut episode = cmd(op::START, &start("e1", walk));
    for n in 1..=3 {
        episode.extend(cmd(op::STEP, &step("e1", n)));
    }
    episode.extend(cmd(op::STEP, &step("e1", 3)));
    episode.extend(cmd(op::END, &end("e1")));
    seeds.push(("episode".to_string(), episode));
    seeds.push(("info".to_string(), cmd(op::INFO, &[])));
    seeds.push((
        "live-steps".to_string(),
        [
            cmd(op::STEP | op::LIVE | op::NUMBERED | op::TEMPLATE, &[]),
            cmd(op::STEP | op::HEADER_LIVE | op::TEMPLATE, &[]),
            cmd(op::STEP | op::LIVE, &step("", 99)),
        ]
        .concat(),
    ));
    seeds.push((
        "live-end-resume".to_string(),
        [
            cmd(op::STEP | op::LIVE | op::NUMBERED | op::TEMPLATE, &[]),
            cmd(op::END | op::LIVE, &[]),
            cmd(op::START | op::NUMBERED, &[]),
        ]
        .concat(),
    ));
    let long = "turn left ".repeat(30);
    seeds.push((
        "ids-and-headers".to_string(),
        [
            cmd(op::START | op::HEADER_BODY, &start("h1", &long)),
            cmd(op::STEP | op::HEADER_BODY | op::TEMPLATE, &step("h1", 0)),
            cmd(op::START, &start("", "go")),
            cmd(
                op::START,
                &StartEpisodeRequest {
                    token_ids: vec![101, 2000, 102],
                    ..Default::default()
                }
                .encode_to_vec(),
            ),
        ]
        .concat(),
    ));
    let mut stream = Vec::new();
    stream.extend(frame(EpisodeRequest {
        message: Some(In::Start(StartEpisodeRequest {
            instruction: walk.into(),
            ..Default::default()
        })),
    }));
    for n in 1..=2 {
        stream.extend(frame(EpisodeRequest {
            message: Some(In::Step(StepRequest {
                observation: Some(template()),
                step: n,
                ..Default::default()
            })),
        }));
    }
    seeds.push(("stream".to_string(), cmd(op::STREAM, &stream)));
    seeds
}

/// True when `VLN_FUZZ_TRACE` is set: each command's outcome goes to stderr.
fn trace() -> bool {
    static TRACE: OnceLock<bool> = OnceLock::new();
    *TRACE.get_or_init(|| std::env::var_os("VLN_FUZZ_TRACE").is_some())
}

/// The commands of an input.
fn commands(mut data: &[u8]) -> Vec<(u8, &[u8])> {
    let mut out = Vec::new();
    while let Some((&op, rest)) = data.split_first() {
        if out.len() == MAX_COMMANDS {
            break;
        }
        let (len, rest) = match rest {
            [a, b, rest @ ..] => (u16::from_le_bytes([*a, *b]) as usize, rest),
            _ => (0, &[][..]),
        };
        let (payload, rest) = rest.split_at(len.min(rest.len()));
        out.push((op, payload));
        data = rest;
    }
    out
}

/// A request with the `x-episode-id` header the command asks for.
fn request<T>(message: T, op: u8, body_id: &str) -> Request<T> {
    let mut req = Request::new(message);
    let header = if op & op::HEADER_LIVE != 0 {
        Some(LIVE_ID)
    } else if op & op::HEADER_BODY != 0 {
        Some(if body_id.is_empty() { "x" } else { body_id })
    } else {
        None
    };
    if let Some(value) = header.and_then(|h| MetadataValue::try_from(h).ok()) {
        req.metadata_mut().insert(vln_api::EPISODE_ID_HEADER, value);
    }
    req
}

/// The statuses a request may get: anything but INTERNAL and UNKNOWN (a bug).
fn check_status(status: &Status, what: &str) {
    check_status_framed(status, what, true);
}

/// Like [`check_status`]; when the stream body was not well-formed gRPC frames of
/// `EpisodeRequest`s (`well_formed` false), tonic's own INTERNAL for it is allowed too (a
/// frame that is not the message, as gRPC specifies, a bad compression flag, a body cut inside
/// a frame: what a client gone mid-message looks like).
fn check_status_framed(status: &Status, what: &str, well_formed: bool) {
    assert!(
        !matches!(status.code(), Code::Internal | Code::Unknown) || !well_formed,
        "{what}: {:?} {}",
        status.code(),
        status.message()
    );
}

/// A step's reply is well formed for `candidates` candidates.
fn check_reply(reply: &StepResponse, candidates: usize) {
    let p = &reply.probabilities;
    assert_eq!(
        p.len(),
        candidates + 1,
        "one probability per candidate + STOP"
    );
    assert!(
        p.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x)),
        "probabilities outside [0, 1]: {p:?}"
    );
    let sum: f32 = p.iter().sum();
    assert!((sum - 1.0).abs() < 1e-3, "probabilities sum to {sum}");
    assert_eq!(reply.view_probabilities.len(), 36);
    assert!((reply.action as usize) < p.len());
    assert_eq!(reply.stop, reply.action as usize == candidates);
}

fn without_token(mut reply: StepResponse) -> StepResponse {
    reply.resume_token.clear();
    reply
}

impl Harness {
    fn new() -> Self {
        let backend = tiny_model::load();
        let config = ServerConfig {
            max_sessions: MAX_SESSIONS,
            max_steps: MAX_STEPS,
            idle_ttl: 1e6,
            max_lifetime: 1e7,
            max_batch_size: 4,
            max_queue_delay_us: 0,
            resume_secret: Some("fuzzing-resume-secret".into()),
            ..ServerConfig::default()
        };
        let limits = config
            .limits(&crate::memory::MemoryLimit::detect())
            .unwrap_or_else(|e| panic!("{e}"));
        let batch = config.batch().unwrap_or_else(|e| panic!("{e}"));
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap_or_else(|e| panic!("a tokio runtime: {e}"));
        let (stop_tx, stop_rx) = watch::channel(false);
        let sessions = Arc::new(SessionStore::new(limits));
        let batcher =
            crate::batcher::Batcher::start(backend.clone(), batch, sessions.active_counter())
                .unwrap_or_else(|e| panic!("compute threads: {e}"));
        let info = crate::model_info(&backend, &config, sessions.limits());
        let signer = config
            .resume_secret()
            .unwrap_or_else(|e| panic!("{e}"))
            .map(crate::resume::ResumeSigner::new);
        let failover = crate::failover::Failover::new(
            backend.clone(),
            sessions.clone(),
            batcher.clone(),
            None,
            signer,
        );
        let shared = Arc::new(Shared {
            backend,
            sessions,
            engine: batcher,
            info,
            stop: stop_rx,
            failover,
            features: None,
        });
        Self {
            rt,
            service: NavigatorService::new(shared),
            _stop: stop_tx,
            live: None,
            last_token: Vec::new(),
            template: template(),
        }
    }

    fn run(&mut self, data: &[u8]) {
        self.ensure_live();
        let mut started = Vec::new();
        for (op, payload) in commands(data) {
            let touches_live = op & (op::LIVE | op::HEADER_LIVE) != 0;
            let refused = match op & 0x07 {
                op::START => self.start(op, payload, &mut started),
                op::STEP => self.step(op, payload),
                op::END => self.end(op, payload),
                op::INFO => {
                    let info = self.rt.block_on(
                        self.service
                            .get_model_info(Request::new(GetModelInfoRequest {})),
                    );
                    assert!(info.is_ok(), "GetModelInfo failed: {info:?}");
                    false
                }
                op::STREAM => {
                    self.stream(op, payload);
                    false
                }
                _ => self.step(op, payload),
            };
            if trace() {
                eprintln!("op {op:#04x} ({} bytes): refused {refused}", payload.len());
            }
            if refused && touches_live {
                self.check_live_unchanged();
            }
        }
        for id in started {
            let req = EndEpisodeRequest { episode_id: id };
            let _ = self
                .rt
                .block_on(self.service.end_episode(Request::new(req)));
        }
        let info = self
            .rt
            .block_on(
                self.service
                    .get_model_info(Request::new(GetModelInfoRequest {})),
            )
            .unwrap_or_else(|s| panic!("GetModelInfo: {s:?}"))
            .into_inner();
        let open = u32::from(self.live.is_some());
        assert_eq!(
            info.active_sessions, open,
            "sessions left open after the input ended its episodes"
        );
        if open == 0 {
            assert_eq!(info.session_memory_bytes, 0, "memory held by no session");
        }
    }

    /// Opens the live episode when there is none, or ends it at its step limit and reopens.
    fn ensure_live(&mut self) {
        if self.live.as_ref().is_some_and(|l| l.steps >= MAX_STEPS) {
            let req = EndEpisodeRequest {
                episode_id: LIVE_ID.into(),
            };
            let _ = self
                .rt
                .block_on(self.service.end_episode(Request::new(req)));
            self.live = None;
        }
        if self.live.is_some() {
            return;
        }
        let req = StartEpisodeRequest {
            episode_id: LIVE_ID.into(),
            instruction: "walk past the sofa and stop at the door".into(),
            ..Default::default()
        };
        let reply = self
            .rt
            .block_on(self.service.start_episode(Request::new(req)))
            .unwrap_or_else(|s| panic!("starting the live episode: {s:?}"))
            .into_inner();
        self.live = Some(Live {
            steps: 0,
            last_reply: None,
        });
        self.last_token = reply.resume_token;
    }

    /// StartEpisode; true when it was refused.
    fn start(&mut self, op: u8, payload: &[u8], started: &mut Vec<String>) -> bool {
        let Ok(mut req) = StartEpisodeRequest::decode(payload) else {
            return false;
        };
        if op & op::LIVE != 0 {
            req.episode_id = LIVE_ID.into();
        }
        if op & op::NUMBERED != 0 {
            req.resume_token = self.last_token.clone();
        }
        let body_id = req.episode_id.clone();
        let result = self
            .rt
            .block_on(self.service.start_episode(request(req, op, &body_id)));
        match result {
            Ok(reply) => {
                let reply = reply.into_inner();
                assert!(!reply.episode_id.is_empty(), "a started episode has an id");
                assert!(reply.token_ids.len() >= 2, "[CLS] .. [SEP]");
                if reply.episode_id == LIVE_ID && self.live.is_none() {
                    // The ended live episode resumed from its token: it is live again.
                    self.live = Some(Live {
                        steps: reply.resumed_steps,
                        last_reply: None,
                    });
                    self.last_token = reply.resume_token;
                } else {
                    assert_ne!(reply.episode_id, LIVE_ID, "the live episode started twice");
                    started.push(reply.episode_id);
                }
                false
            }
            Err(status) => {
                if trace() {
                    eprintln!("  StartEpisode: {:?} {}", status.code(), status.message());
                }
                check_status(&status, "StartEpisode");
                true
            }
        }
    }

    /// Step; true when it was refused.
    fn step(&mut self, op: u8, payload: &[u8]) -> bool {
        let Ok(mut req) = StepRequest::decode(payload) else {
            return false;
        };
        if op & op::LIVE != 0 {
            req.episode_id = LIVE_ID.into();
        }
        if op & op::NUMBERED != 0 {
            req.step = self.live.as_ref().map_or(1, |l| l.steps + 1);
        }
        if op & op::TEMPLATE != 0 {
            fill(&mut req, &self.template);
        }
        let candidates = req.observation.as_ref().map_or(0, |o| o.candidates.len());
        let body_id = req.episode_id.clone();
        let to_live = op & op::HEADER_LIVE != 0 || (body_id == LIVE_ID);
        let result = self
            .rt
            .block_on(self.service.step(request(req, op, &body_id)));
        match result {
            Ok(reply) => {
                let reply = reply.into_inner();
                if reply.episode_id == LIVE_ID {
                    assert!(to_live, "a step for another episode answered the live one");
                    self.live_answered(reply, candidates);
                } else {
                    check_reply(&reply, candidates);
                }
                false
            }
            Err(status) => {
                if trace() {
                    eprintln!("  Step: {:?} {}", status.code(), status.message());
                }
                check_status(&status, "Step");
                true
            }
        }
    }

    /// Records an answered step of the live episode: the next one, or a retry of the last.
    fn live_answered(&mut self, reply: StepResponse, candidates: usize) {
        let Some(live) = self.live.as_mut() else {
            panic!("a step answered for the live episode, which is not open");
        };
        let token = reply.resume_token.clone();
        let reply = without_token(reply);
        if reply.step == live.steps {
            // A retry of the last step: its recorded reply, whatever the observation.
            if let Some(last) = &live.last_reply {
                assert_eq!(&reply, last, "a retried step got another reply");
            }
        } else {
            assert_eq!(
                reply.step,
                live.steps + 1,
                "the answered step is not the next"
            );
            check_reply(&reply, candidates);
            live.steps = reply.step;
        }
        live.last_reply = Some(reply);
        if !token.is_empty() {
            self.last_token = token;
        }
    }

    /// A refused request left the live episode as it was: a retry of its last step gets the
    /// reply recorded before (or, before its first step, a step 2 is still out of turn).
    fn check_live_unchanged(&mut self) {
        let Some(live) = &self.live else {
            return;
        };
        let steps = live.steps;
        let probe = StepRequest {
            episode_id: LIVE_ID.into(),
            observation: Some(self.template.clone()),
            step: if steps == 0 { 2 } else { steps },
            ..Default::default()
        };
        let result = self
            .rt
            .block_on(self.service.step(Request::new(probe)))
            .map(|r| without_token(r.into_inner()));
        match (&live.last_reply, steps, result) {
            (_, 0, Err(status)) => assert_eq!(
                status.code(),
                Code::FailedPrecondition,
                "the live episode before its first step: {status:?}"
            ),
            (Some(last), _, Ok(reply)) => {
                assert_eq!(&reply, last, "a refused request changed the live episode")
            }
            (None, s, Ok(reply)) if s > 0 => assert_eq!(reply.step, s),
            (_, _, other) => panic!(
                "the live episode after a refused request ({steps} steps answered): {other:?}"
            ),
        }
    }

    /// EndEpisode; true when it was refused.
    fn end(&mut self, op: u8, payload: &[u8]) -> bool {
        let Ok(mut req) = EndEpisodeRequest::decode(payload) else {
            return false;
        };
        if op & op::LIVE != 0 {
            req.episode_id = LIVE_ID.into();
        }
        let body_id = req.episode_id.clone();
        let result = self
            .rt
            .block_on(self.service.end_episode(request(req, op, &body_id)));
        match result {
            Ok(reply) => {
                let reply = reply.into_inner();
                if reply.episode_id == LIVE_ID {
                    let steps = self.live.as_ref().map(|l| l.steps);
                    assert_eq!(Some(reply.steps), steps, "the live episode's step count");
                    self.live = None;
                }
                false
            }
            Err(status) => {
                check_status(&status, "EndEpisode");
                true
            }
        }
    }

    /// One `Episode` stream, read to its end.
    fn stream(&mut self, op: u8, payload: &[u8]) {
        let (body, well_formed) = stream_body(payload, op & op::TEMPLATE != 0, &self.template);
        let inbound = tonic::Streaming::new_request(
            tonic_prost::ProstDecoder::<EpisodeRequest>::default(),
            http_body_util::Full::new(Bytes::from(body)),
            None,
            Some(4 * 1024 * 1024),
        );
        let mut req = Request::new(inbound);
        if op & op::HEADER_LIVE != 0 {
            req.metadata_mut().insert(
                vln_api::EPISODE_ID_HEADER,
                MetadataValue::from_static(LIVE_ID),
            );
        }
        let service = self.service.clone();
        let live_open = self.live.is_some();
        self.rt.block_on(async move {
            let mut out = match service.episode(req).await {
                Ok(r) => r.into_inner(),
                Err(status) => return check_status_framed(&status, "Episode", well_formed),
            };
            while let Some(item) = out.next().await {
                match item {
                    Ok(m) => {
                        if let Some(vln_api::episode_response::Message::Step(s)) = m.message {
                            assert!(
                                !(live_open && s.episode_id == LIVE_ID),
                                "a stream stepped the live episode"
                            );
                        }
                    }
                    Err(status) => check_status_framed(&status, "Episode", well_formed),
                }
            }
        });
    }
}

/// Fills a step's missing observation, or its missing features, from the template.
fn fill(req: &mut StepRequest, template: &Observation) {
    match &mut req.observation {
        None => req.observation = Some(template.clone()),
        Some(o) if o.features.is_empty() => o.features = template.features.clone(),
        Some(_) => {}
    }
}

/// The stream's request body: gRPC frames (flag 0, `u32` big-endian length, message), and
/// whether every frame is one and holds an `EpisodeRequest`.
fn stream_body(mut payload: &[u8], template: bool, observation: &Observation) -> (Vec<u8>, bool) {
    let mut out = Vec::new();
    let mut well_formed = true;
    while payload.len() >= 2 {
        let head = u16::from_le_bytes([payload[0], payload[1]]);
        let rest = &payload[2..];
        let (chunk, rest) = rest.split_at(((head & 0x7fff) as usize).min(rest.len()));
        payload = rest;
        if head & 0x8000 != 0 {
            out.extend_from_slice(chunk);
            well_formed = false;
            continue;
        }
        let message = match EpisodeRequest::decode(chunk) {
            Ok(mut m) => {
                if let (true, Some(In::Step(step))) = (template, &mut m.message) {
                    fill(step, observation);
                }
                m.encode_to_vec()
            }
            Err(_) => {
                well_formed = false;
                chunk.to_vec()
            }
        };
        out.push(0);
        out.extend_from_slice(&(message.len() as u32).to_be_bytes());
        out.extend_from_slice(&message);
    }
    if !payload.is_empty() {
        well_formed = false;
        out.extend_from_slice(payload);
    }
    (out, well_formed)
}
