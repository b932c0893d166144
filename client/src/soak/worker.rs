//! One soak worker: episodes one after another until the deadline, each of a kind drawn at
//! random (complete unary episodes with bad requests and retries mixed in, streams,
//! abandoned episodes the reaper must evict, episodes that come back after their idle TTL,
//! bad starts, unknown episodes). Every call's outcome is checked against what the API
//! promises; anything else is an unexpected error.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;
use tonic::{Code, Request, Status};

use vln_api::episode_request::Message as In;
use vln_api::episode_response::Message as Out;
use vln_api::navigator_client::NavigatorClient;
use vln_api::{
    Candidate, EndEpisodeRequest, EpisodeRequest, Observation, StartEpisodeRequest, StepRequest,
    StepResponse,
};

/// Longest a call may take before it counts as an unexpected error.
const CALL_TIMEOUT: Duration = Duration::from_secs(60);
/// Unexpected errors kept verbatim per worker.
const KEPT_MESSAGES: usize = 5;

const INSTRUCTIONS: &[&str] = &[
    "walk past the kitchen and stop at the second door on the left",
    "go up the stairs, turn right and wait by the plant",
    "exit the bedroom, cross the room to the left and stop near the room divider",
    "turn around and walk down the hallway until you reach the bathroom",
];

/// What one worker saw.
#[derive(Debug, Default)]
pub struct Tally {
    /// Episodes run, by kind.
    pub episodes: BTreeMap<&'static str, u64>,
    /// Refusals the API promises (the request was bad, or the server full), by kind and code.
    pub expected: BTreeMap<String, u64>,
    /// Calls whose outcome broke a promise.
    pub unexpected: u64,
    /// The first few of those, verbatim.
    pub messages: Vec<String>,
    /// Latency of every answered good step, microseconds.
    pub step_us: Vec<u32>,
}

impl Tally {
    /// Adds another worker's tally.
    pub fn merge(&mut self, other: Tally) {
        for (k, v) in other.episodes {
            *self.episodes.entry(k).or_default() += v;
        }
        for (k, v) in other.expected {
            *self.expected.entry(k).or_default() += v;
        }
        self.unexpected += other.unexpected;
        self.messages.extend(other.messages);
        self.step_us.extend(other.step_us);
    }
}

/// A small deterministic generator (xorshift64*), one per worker.
struct Rng(u64);

impl Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) % n.max(1)
    }
}

/// One worker's settings and state.
pub struct Worker {
    client: NavigatorClient<Channel>,
    id: usize,
    feature_size: usize,
    vocab_size: u32,
    idle_ttl: Duration,
    deadline: Instant,
    rng: Rng,
    serial: u64,
    tally: Tally,
}

/// How a request should end.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Want {
    Ok,
    Refused(Code),
}

impl Worker {
    /// A worker that runs until `deadline`.
    pub fn new(
        client: NavigatorClient<Channel>,
        id: usize,
        seed: u64,
        info: &vln_api::ModelInfo,
        deadline: Instant,
    ) -> Self {
        let idle = info.limits.as_ref().map_or(300.0, |l| l.idle_ttl_seconds);
        Self {
            client,
            id,
            feature_size: info.feature_size as usize,
            vocab_size: info.vocab_size,
            idle_ttl: Duration::try_from_secs_f64(idle).unwrap_or(Duration::from_secs(300)),
            deadline,
            rng: Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (id as u64 + 1)),
            serial: 0,
            tally: Tally::default(),
        }
    }

    /// Runs episodes until the deadline; returns what it saw.
    pub async fn run(mut self) -> Tally {
        while Instant::now() < self.deadline {
            let kind = match self.rng.below(100) {
                0..=54 => self.unary_episode().await,
                55..=69 => self.stream_episode().await,
                70..=81 => self.abandoned_episode().await,
                82..=85 => self.idle_episode().await,
                86..=93 => self.bad_starts().await,
                _ => self.unknown_episodes().await,
            };
            *self.tally.episodes.entry(kind).or_default() += 1;
        }
        self.tally
    }

    fn next_id(&mut self) -> String {
        self.serial += 1;
        format!("soak-{}-{}", self.id, self.serial)
    }

    fn observation(&mut self) -> Observation {
        let d = self.feature_size;
        let salt = self.rng.below(1000) as f32;
        let n = 2 + self.rng.below(5) as u32;
        Observation {
            features: (0..36 * d)
                .map(|i| ((i as f32 * 0.37 + salt).sin()) * 0.5)
                .collect(),
            heading: 0.3,
            elevation: 0.0,
            candidates: (0..n)
                .map(|k| Candidate {
                    view_index: (k * 7) % 36,
                    heading: k as f32 * 0.6,
                    elevation: 0.0,
                    viewpoint_id: format!("vp{k}"),
                })
                .collect(),
            ..Default::default()
        }
    }

    /// Checks an outcome; `Some` for an answer that was wanted.
    fn check<T>(&mut self, what: &str, got: Result<T, Status>, want: Want) -> Option<T> {
        match (got, want) {
            (Ok(v), Want::Ok) => Some(v),
            (Err(s), Want::Refused(code)) if s.code() == code => {
                *self
                    .tally
                    .expected
                    .entry(format!("{what}: {code:?}"))
                    .or_default() += 1;
                None
            }
            (Err(s), _) if s.code() == Code::ResourceExhausted && what.starts_with("start") => {
                // The session cap or the memory budget: a promised refusal under churn.
                let why = if s.message().contains("memory") {
                    "memory budget"
                } else {
                    "session cap"
                };
                *self
                    .tally
                    .expected
                    .entry(format!("{what}: ResourceExhausted ({why})"))
                    .or_default() += 1;
                None
            }
            (got, want) => {
                let seen = match got {
                    Ok(_) => "OK".to_string(),
                    Err(s) => format!("{:?} {}", s.code(), s.message()),
                };
                self.unexpected(format!("{what}: wanted {want:?}, got {seen}"));
                None
            }
        }
    }

    fn unexpected(&mut self, message: String) {
        self.tally.unexpected += 1;
        if self.tally.messages.len() < KEPT_MESSAGES {
            self.tally
                .messages
                .push(format!("worker {}: {message}", self.id));
        }
    }

    async fn timed<T>(
        fut: impl std::future::Future<Output = Result<tonic::Response<T>, Status>>,
    ) -> Result<T, Status> {
        match tokio::time::timeout(CALL_TIMEOUT, fut).await {
            Ok(r) => r.map(tonic::Response::into_inner),
            Err(_) => Err(Status::deadline_exceeded(
                "no answer within the soak's call timeout",
            )),
        }
    }

    async fn start(&mut self, id: &str) -> bool {
        let text = INSTRUCTIONS[self.rng.below(INSTRUCTIONS.len() as u64) as usize];
        let req = StartEpisodeRequest {
            episode_id: id.into(),
            instruction: text.into(),
            ..Default::default()
        };
        let mut c = self.client.clone();
        let got = Self::timed(c.start_episode(req)).await;
        let ok = self.check("start", got, Want::Ok).is_some();
        if !ok {
            // Full (or failed): give the reaper a moment.
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        ok
    }

    async fn step(&mut self, id: &str, n: u32, what: &str, want: Want) -> Option<StepResponse> {
        let req = StepRequest {
            episode_id: id.into(),
            observation: Some(self.observation()),
            step: n,
            ..Default::default()
        };
        let mut c = self.client.clone();
        let t = Instant::now();
        let got = Self::timed(c.step(req)).await;
        let reply = self.check(what, got, want)?;
        if what == "step" {
            self.tally.step_us.push(t.elapsed().as_micros() as u32);
        }
        if reply.step != n && n != 0 {
            self.unexpected(format!(
                "{what} {n} of {id}: the reply is step {}",
                reply.step
            ));
        }
        Some(reply)
    }

    async fn end(&mut self, id: &str, steps: u32, want: Want) {
        let mut c = self.client.clone();
        let got = Self::timed(c.end_episode(EndEpisodeRequest {
            episode_id: id.into(),
        }))
        .await;
        if let Some(r) = self.check("end", got, want) {
            if r.steps != steps {
                self.unexpected(format!("end of {id}: {} steps, expected {steps}", r.steps));
            }
        }
    }

    /// A bad step for `id` before step `n`: rejected with its code, the session untouched.
    async fn bad_step(&mut self, id: &str, n: u32) {
        let mut obs = self.observation();
        let (what, code, header) = match self.rng.below(6) {
            0 => {
                obs.features[5] = f32::NAN;
                ("step with NaN", Code::InvalidArgument, None)
            }
            1 => {
                obs.features.pop();
                ("step with a feature short", Code::InvalidArgument, None)
            }
            2 => {
                obs.candidates[0].view_index = 36;
                ("step with view 36", Code::InvalidArgument, None)
            }
            3 => ("step out of turn", Code::FailedPrecondition, None),
            4 => (
                "step with another id in the header",
                Code::InvalidArgument,
                Some("x"),
            ),
            _ => ("step without observation", Code::InvalidArgument, None),
        };
        let mut req = Request::new(StepRequest {
            episode_id: id.into(),
            observation: (what != "step without observation").then_some(obs),
            step: if what == "step out of turn" { n + 5 } else { n },
            ..Default::default()
        });
        if let Some(h) = header {
            req.metadata_mut()
                .insert(vln_api::EPISODE_ID_HEADER, MetadataValue::from_static(h));
        }
        let mut c = self.client.clone();
        let got = Self::timed(c.step(req)).await;
        self.check(what, got, Want::Refused(code));
    }

    /// Start, 3-12 numbered steps with bad requests and retries mixed in, end.
    async fn unary_episode(&mut self) -> &'static str {
        let id = self.next_id();
        if !self.start(&id).await {
            return "unary (refused at start)";
        }
        let steps = 3 + self.rng.below(10) as u32;
        for n in 1..=steps {
            if self.rng.below(10) == 0 {
                self.bad_step(&id, n).await;
            }
            let Some(reply) = self.step(&id, n, "step", Want::Ok).await else {
                return "unary";
            };
            if self.rng.below(20) == 0 {
                // A retry of the step just answered: the recorded reply, nothing computed.
                if let Some(again) = self.step(&id, n, "retried step", Want::Ok).await {
                    if again.probabilities != reply.probabilities || again.action != reply.action {
                        self.unexpected(format!("retry of step {n} of {id}: another reply"));
                    }
                }
            }
        }
        self.end(&id, steps, Want::Ok).await;
        "unary"
    }

    /// An Episode stream: start, 2-10 steps, close; one in ten ends on a bad step instead.
    async fn stream_episode(&mut self) -> &'static str {
        let (tx, rx) = mpsc::channel(2);
        let mut c = self.client.clone();
        let text = INSTRUCTIONS[self.rng.below(INSTRUCTIONS.len() as u64) as usize];
        let start = EpisodeRequest {
            message: Some(In::Start(StartEpisodeRequest {
                instruction: text.into(),
                ..Default::default()
            })),
        };
        if tx.send(start).await.is_err() {
            return "stream";
        }
        let mut inbound = match Self::timed(c.episode(ReceiverStream::new(rx))).await {
            Ok(s) => s,
            Err(s) => {
                self.check("stream open", Err::<(), _>(s), Want::Ok);
                return "stream";
            }
        };
        match tokio::time::timeout(CALL_TIMEOUT, inbound.message()).await {
            Ok(Ok(Some(m))) if matches!(m.message, Some(Out::Started(_))) => {}
            Ok(Err(s)) => {
                self.check("start (stream)", Err::<(), _>(s), Want::Ok);
                return "stream (refused at start)";
            }
            other => {
                self.unexpected(format!("stream start: {other:?}"));
                return "stream";
            }
        }
        let steps = 2 + self.rng.below(9) as u32;
        let bad_last = self.rng.below(10) == 0;
        for n in 1..=steps {
            let mut obs = self.observation();
            let bad = bad_last && n == steps;
            if bad {
                obs.features[0] = f32::INFINITY;
            }
            let msg = EpisodeRequest {
                message: Some(In::Step(StepRequest {
                    observation: Some(obs),
                    step: n,
                    ..Default::default()
                })),
            };
            let t = Instant::now();
            if tx.send(msg).await.is_err() {
                self.unexpected("stream: the server closed the stream early".into());
                return "stream";
            }
            let got = match tokio::time::timeout(CALL_TIMEOUT, inbound.message()).await {
                Ok(Ok(Some(m))) => match m.message {
                    Some(Out::Step(s)) => Ok(s),
                    other => Err(Status::internal(format!("not a step reply: {other:?}"))),
                },
                Ok(Ok(None)) => Err(Status::internal("the stream ended early")),
                Ok(Err(s)) => Err(s),
                Err(_) => Err(Status::deadline_exceeded("stream step timed out")),
            };
            if bad {
                self.check(
                    "stream step with Inf",
                    got,
                    Want::Refused(Code::InvalidArgument),
                );
                return "stream (bad step)";
            }
            let Some(reply) = self.check("stream step", got, Want::Ok) else {
                return "stream";
            };
            self.tally.step_us.push(t.elapsed().as_micros() as u32);
            if reply.step != n {
                self.unexpected(format!("stream step {n}: the reply is step {}", reply.step));
            }
        }
        drop(tx);
        match tokio::time::timeout(CALL_TIMEOUT, inbound.message()).await {
            Ok(Ok(None)) => {}
            other => self.unexpected(format!("stream close: {other:?}")),
        }
        "stream"
    }

    /// Start and a step or two, then walk away: the reaper (or a start that needs the room)
    /// must evict it.
    async fn abandoned_episode(&mut self) -> &'static str {
        let id = self.next_id();
        if !self.start(&id).await {
            return "abandoned (refused at start)";
        }
        for n in 1..=self.rng.below(3) as u32 {
            if self.step(&id, n, "step", Want::Ok).await.is_none() {
                break;
            }
        }
        "abandoned"
    }

    /// Start, a step, silence past the idle TTL, then a step: NOT_FOUND (evicted).
    async fn idle_episode(&mut self) -> &'static str {
        let id = self.next_id();
        if !self.start(&id).await {
            return "idle (refused at start)";
        }
        if self.step(&id, 1, "step", Want::Ok).await.is_none() {
            return "idle";
        }
        let wait = self.idle_ttl.mul_f64(1.5) + Duration::from_secs(2);
        if Instant::now() + wait > self.deadline {
            // No time to wait it out: end it instead.
            self.end(&id, 1, Want::Ok).await;
            return "idle (ended, no time left)";
        }
        tokio::time::sleep(wait).await;
        self.step(
            &id,
            2,
            "step after the idle TTL",
            Want::Refused(Code::NotFound),
        )
        .await;
        "idle"
    }

    /// Starts that must be refused: no instruction, an id outside the vocabulary, both text and
    /// ids, disagreeing header and body, and a duplicate id.
    async fn bad_starts(&mut self) -> &'static str {
        let id = self.next_id();
        let cases = [
            (
                "start without instruction",
                StartEpisodeRequest::default(),
                None,
            ),
            (
                "start with a token outside the vocabulary",
                StartEpisodeRequest {
                    token_ids: vec![101, self.vocab_size + 7, 102],
                    ..Default::default()
                },
                None,
            ),
            (
                "start with text and ids",
                StartEpisodeRequest {
                    instruction: "go".into(),
                    token_ids: vec![101, 2000, 102],
                    ..Default::default()
                },
                None,
            ),
            (
                "start with another id in the header",
                StartEpisodeRequest {
                    episode_id: id.clone(),
                    instruction: "go".into(),
                    ..Default::default()
                },
                Some("other"),
            ),
        ];
        let pick = self.rng.below(cases.len() as u64 + 1) as usize;
        if let Some((what, body, header)) = cases.into_iter().nth(pick) {
            let mut req = Request::new(body);
            if let Some(h) = header {
                req.metadata_mut()
                    .insert(vln_api::EPISODE_ID_HEADER, MetadataValue::from_static(h));
            }
            let mut c = self.client.clone();
            let got = Self::timed(c.start_episode(req)).await;
            self.check(what, got, Want::Refused(Code::InvalidArgument));
            return "bad start";
        }
        if !self.start(&id).await {
            return "bad start";
        }
        let mut c = self.client.clone();
        let again = Self::timed(c.start_episode(StartEpisodeRequest {
            episode_id: id.clone(),
            instruction: "go".into(),
            ..Default::default()
        }))
        .await;
        self.check(
            "start with a taken id",
            again,
            Want::Refused(Code::AlreadyExists),
        );
        self.end(&id, 0, Want::Ok).await;
        "bad start"
    }

    /// Calls for episodes that do not exist (never started, or ended): NOT_FOUND.
    async fn unknown_episodes(&mut self) -> &'static str {
        let id = format!("never-started-{}-{}", self.id, self.rng.below(1 << 30));
        self.step(
            &id,
            0,
            "step of an unknown episode",
            Want::Refused(Code::NotFound),
        )
        .await;
        self.end(&id, 0, Want::Refused(Code::NotFound)).await;
        let ended = self.next_id();
        if self.start(&ended).await {
            self.end(&ended, 0, Want::Ok).await;
            self.step(
                &ended,
                1,
                "step of an ended episode",
                Want::Refused(Code::NotFound),
            )
            .await;
        }
        "unknown"
    }
}
