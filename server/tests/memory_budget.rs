//! The session memory budget end to end, through gRPC on an in-process server with the bundled
//! model: sessions start until the budget refuses one with RESOURCE_EXHAUSTED (its message
//! gives the budget and the current use), the refusal changes nothing, the open sessions still
//! step, `ModelInfo.limits.max_session_memory_bytes` and the Prometheus gauges report it, sessions
//! past their idle TTL are evicted to make room, and a resume is held to the budget as well.

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use tonic::Code;
use vln_api::navigator_client::NavigatorClient;
use vln_api::{
    Candidate, EndEpisodeRequest, GetModelInfoRequest, ModelInfo, Observation, StartEpisodeRequest,
    StepRequest,
};
use vln_server::backend::{bundled_model_dir, Backend, Instruction};
use vln_server::memory::MemoryBudget;
use vln_server::sessions::SessionStore;
use vln_server::{RunningServer, ServerConfig};
use vln_test_support::metrics::{gauge, scrape};

type Client = NavigatorClient<tonic::transport::Channel>;

/// The tests run one at a time: the Prometheus gauges are process-wide.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Tokens of every instruction here ([CLS] and [SEP] included): all sessions are one size.
const TOKENS: usize = 12;

fn backend() -> Arc<Backend> {
    static BACKEND: OnceLock<Arc<Backend>> = OnceLock::new();
    BACKEND
        .get_or_init(|| {
            Arc::new(Backend::load_with_precision(&bundled_model_dir(), "f32").expect("model"))
        })
        .clone()
}

/// The ids of a TOKENS-long instruction ([CLS] .. [SEP]).
fn token_ids(seed: u32) -> Vec<u32> {
    let b = backend();
    let probe = b.tokenize("go").expect("tokenize");
    let words = b.description().vocab_size as u32 - 1;
    let mut ids = vec![probe.ids[0]];
    ids.extend((0..TOKENS as u32 - 2).map(|i| 1 + (seed * 31 + i * 7) % words));
    ids.push(*probe.ids.last().expect("[SEP]"));
    ids
}

/// Bytes one session with a TOKENS-long instruction and an id like `ep-00` holds, from the
/// server's own parts: its instruction, its state, its bookkeeping.
fn session_bytes() -> usize {
    backend().session_bytes_for(TOKENS) + SessionStore::<Instruction>::bookkeeping_bytes("ep-00")
}

struct Server {
    running: Option<RunningServer>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    client: Client,
}

impl Server {
    async fn start(config: ServerConfig) -> Self {
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let config = ServerConfig {
            listen: "127.0.0.1:0".parse().expect("address"),
            ..config
        };
        let running = vln_server::start_with_backend(config, backend(), async move {
            let _ = rx.await;
        })
        .await
        .expect("server starts");
        let client = NavigatorClient::connect(format!("http://{}", running.addr))
            .await
            .expect("connect");
        Self {
            running: Some(running),
            stop: Some(tx),
            client,
        }
    }

    async fn info(&mut self) -> ModelInfo {
        self.client
            .get_model_info(GetModelInfoRequest {})
            .await
            .expect("GetModelInfo")
            .into_inner()
    }

    async fn start_episode(&mut self, id: &str, seed: u32) -> Result<(), tonic::Status> {
        self.client
            .start_episode(StartEpisodeRequest {
                episode_id: id.to_string(),
                token_ids: token_ids(seed),
                ..Default::default()
            })
            .await
            .map(|_| ())
    }

    async fn step(&mut self, id: &str) -> Result<u32, tonic::Status> {
        self.step_reply(id).await.map(|r| r.step)
    }

    async fn step_reply(&mut self, id: &str) -> Result<vln_api::StepResponse, tonic::Status> {
        let d = backend().description().feature_size;
        let observation = Observation {
            features: (0..36 * d).map(|i| (i % 17) as f32 * 0.05).collect(),
            heading: 0.3,
            elevation: 0.0,
            candidates: vec![
                Candidate {
                    view_index: 13,
                    heading: 0.5,
                    elevation: 0.0,
                    viewpoint_id: "a".into(),
                },
                Candidate {
                    view_index: 20,
                    heading: -1.0,
                    elevation: 0.0,
                    viewpoint_id: "b".into(),
                },
            ],
            viewpoint: None,
        };
        self.client
            .step(StepRequest {
                episode_id: id.to_string(),
                observation: Some(observation),
                return_attention: false,
                step: 0,
            })
            .await
            .map(|r| r.into_inner())
    }

    async fn end(&mut self, id: &str) {
        self.client
            .end_episode(EndEpisodeRequest {
                episode_id: id.to_string(),
            })
            .await
            .expect("EndEpisode");
    }

    async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(r) = self.running.take() {
            r.wait().await.expect("clean shutdown");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_budget_refuses_a_session_and_the_open_ones_still_step() {
    let _serial = SERIAL.lock().await;
    let per_session = session_bytes();
    let budget = 5 * per_session + per_session / 2;
    let mut server = Server::start(ServerConfig {
        metrics_listen: "127.0.0.1:0".into(),
        max_session_memory: MemoryBudget::Bytes(budget as u64),
        ..ServerConfig::default()
    })
    .await;
    let info = server.info().await;
    let limits = info.limits.expect("limits");
    assert_eq!(limits.max_session_memory_bytes, budget as u64);
    assert_eq!(limits.max_sessions, 4096, "the count limit stays");

    // Start sessions until the budget refuses one.
    let mut opened = Vec::new();
    let refusal = loop {
        let id = format!("ep-{:02}", opened.len());
        match server.start_episode(&id, opened.len() as u32).await {
            Ok(()) => opened.push(id),
            Err(status) => break status,
        }
        assert!(opened.len() <= 50, "the budget never refused a session");
    };
    assert_eq!(refusal.code(), Code::ResourceExhausted, "{refusal:?}");
    assert_eq!(
        opened.len(),
        5,
        "{budget} bytes hold 5 sessions of {per_session}"
    );
    let message = refusal.message();
    eprintln!("the refusal: {message}");
    assert!(
        message.contains(&format!("the new session needs {per_session} bytes")),
        "{message}"
    );
    assert!(
        message.contains(&format!("of the {budget} bytes")),
        "{message}"
    );
    assert!(
        message.contains(&format!(
            "{} bytes held by 5 open sessions",
            5 * per_session
        )),
        "{message}"
    );
    assert!(message.contains("--max-session-memory"), "{message}");

    // The accounting is what each session holds, and the refusal changed nothing.
    let info = server.info().await;
    assert_eq!(info.active_sessions, 5);
    assert_eq!(info.session_memory_bytes, 5 * per_session as u64);
    let metrics = scrape(
        server
            .running
            .as_ref()
            .unwrap()
            .metrics_addr
            .expect("metrics"),
    )
    .await;
    assert_eq!(
        gauge(&metrics, "vln_session_memory_budget_bytes"),
        budget as f64
    );
    assert_eq!(
        gauge(&metrics, "vln_session_memory_bytes"),
        (5 * per_session) as f64
    );

    // Every open session still steps.
    for id in &opened {
        assert_eq!(server.step(id).await.expect("step"), 1, "{id}");
    }
    for id in &opened {
        assert_eq!(server.step(id).await.expect("step"), 2, "{id}");
    }
    // Still full; ending one makes room for exactly one.
    let again = server.start_episode("ep-late", 99).await.unwrap_err();
    assert_eq!(again.code(), Code::ResourceExhausted);
    server.end(&opened[0]).await;
    server
        .start_episode("ep-new", 7)
        .await
        .expect("room after an end");
    assert_eq!(server.step("ep-new").await.expect("step"), 1);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_past_their_idle_ttl_are_evicted_to_make_room() {
    let _serial = SERIAL.lock().await;
    let per_session = session_bytes();
    let ttl = 0.6;
    let mut server = Server::start(ServerConfig {
        metrics_listen: "off".into(),
        max_session_memory: MemoryBudget::Bytes((3 * per_session + per_session / 2) as u64),
        idle_ttl: ttl,
        // The reaper would come much later: only the admission can evict them in time.
        reap_interval: 3600.0,
        ..ServerConfig::default()
    })
    .await;
    for (i, id) in ["ep-00", "ep-01", "ep-02"].iter().enumerate() {
        server.start_episode(id, i as u32).await.expect("start");
    }
    // All live: refused, nothing evicted.
    let s = server.start_episode("ep-03", 3).await.unwrap_err();
    assert_eq!(s.code(), Code::ResourceExhausted);
    assert_eq!(server.info().await.active_sessions, 3);
    tokio::time::sleep(Duration::from_secs_f64(ttl * 1.5)).await;
    // ep-00 is used again; ep-01 and ep-02 are idle past the TTL.
    let reply = server.step_reply("ep-00").await.expect("step");
    assert_eq!(reply.step, 1);
    server
        .start_episode("ep-03", 3)
        .await
        .expect("room from idle sessions");
    let info = server.info().await;
    assert_eq!(info.active_sessions, 2, "ep-00 and ep-03");
    // ep-00 also keeps its last reply (for a retry of that step).
    let kept = prost::Message::encoded_len(&reply) as u64;
    assert_eq!(info.session_memory_bytes, 2 * per_session as u64 + kept);
    let gone = server.step("ep-01").await.unwrap_err();
    assert_eq!(gone.code(), Code::NotFound);
    assert!(gone.message().contains("idle TTL"), "{}", gone.message());
    assert_eq!(server.step("ep-00").await.expect("step"), 2);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_that_would_pass_the_budget_is_refused() {
    let _serial = SERIAL.lock().await;
    let per_session = session_bytes();
    let mut server = Server::start(ServerConfig {
        metrics_listen: "off".into(),
        max_session_memory: MemoryBudget::Bytes((2 * per_session + per_session / 2) as u64),
        resume_secret: Some("a-test-secret-of-32-bytes-length".into()),
        ..ServerConfig::default()
    })
    .await;
    server.start_episode("ep-00", 0).await.expect("start");
    let d = backend().description().feature_size;
    let token = server
        .client
        .step(StepRequest {
            episode_id: "ep-00".into(),
            observation: Some(Observation {
                features: vec![0.1; 36 * d],
                heading: 0.0,
                elevation: 0.0,
                candidates: vec![],
                viewpoint: None,
            }),
            return_attention: false,
            step: 0,
        })
        .await
        .expect("step")
        .into_inner()
        .resume_token;
    assert!(!token.is_empty());
    server.end("ep-00").await;
    server.start_episode("ep-01", 1).await.expect("start");
    server.start_episode("ep-02", 2).await.expect("start");
    let resume = StartEpisodeRequest {
        resume_token: token,
        ..Default::default()
    };
    let refused = server
        .client
        .start_episode(resume.clone())
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(refused.message().contains("--max-session-memory"));
    assert_eq!(server.info().await.active_sessions, 2);
    server.end("ep-01").await;
    let resumed = server
        .client
        .start_episode(resume)
        .await
        .expect("resume with room")
        .into_inner();
    assert_eq!(
        (resumed.episode_id.as_str(), resumed.resumed_steps),
        ("ep-00", 1)
    );
    assert_eq!(server.step("ep-00").await.expect("step"), 2);
    server.stop().await;
}
