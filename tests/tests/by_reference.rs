//! Observations by reference, end to end: a real server started with `--features` on the
//! small benchmark world's store (D = 2048, generated into a temporary folder), driven by the
//! client library over loopback. By value and by reference give bit-identical probabilities
//! and the same replay metrics; each refusal has its code and leaves the session as it was.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{backend, config, TestServer};
use indicatif::ProgressBar;
use tonic::Code;
use vln_api::{Observation, StepRequest, ViewpointRef};
use vln_client::rpc::{self, Client, RetryPolicy, RunOptions, Transport};
use vln_client::sim::{ObservationForm, Walker, World};
use vln_env::benchmark::{self, BenchmarkConfig, Split};
use vln_env::Episode;
use vln_server::ServerConfig;

/// The small benchmark world at the model's D, generated once per test binary.
struct SmallWorld {
    _dir: tempfile::TempDir,
    store: PathBuf,
    world: World,
    episodes: Vec<Episode>,
}

fn small_world() -> &'static SmallWorld {
    static W: OnceLock<SmallWorld> = OnceLock::new();
    W.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let cfg = BenchmarkConfig {
            dim: backend().description().feature_size,
            ..BenchmarkConfig::small()
        };
        benchmark::ensure_at(dir.path(), &cfg).expect("the small world generates");
        let store = dir.path().join(benchmark::FEATURES_FILE);
        let world = World::open(&vln_env::data::bundled_connectivity_dir(), &store)
            .expect("the world opens");
        let episodes = vln_env::load_r2r(
            &benchmark::split_file(dir.path(), Split::ValUnseen),
            &world.connectivity,
        )
        .expect("val_unseen loads");
        SmallWorld {
            _dir: dir,
            store,
            world,
            episodes,
        }
    })
}

fn with_features(store: &Path) -> ServerConfig {
    ServerConfig {
        features: Some(store.to_path_buf()),
        ..config()
    }
}

fn options(transport: Transport) -> RunOptions {
    RunOptions {
        max_steps: 15,
        transport,
        return_attention: true,
        ignore_stop: false,
        retry: RetryPolicy::none(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn by_reference_gives_the_probabilities_of_by_value_over_unary_and_stream() {
    let w = small_world();
    let server = TestServer::start(with_features(&w.store)).await;
    let mut client = server.client().await;
    let info = rpc::model_info(&mut client).await.expect("info");
    assert!(info.serves_viewpoint_features);
    let mut steps = 0;
    for transport in [Transport::Unary, Transport::Stream] {
        for episode in w.episodes.iter().step_by(7).take(5) {
            let opts = options(transport);
            let run = |form| {
                let mut client = client.clone();
                async move {
                    rpc::run_episode_as(&mut client, &w.world, episode, "", &opts, form)
                        .await
                        .expect("episode runs")
                }
            };
            let by_value = run(ObservationForm::ByValue).await;
            let by_reference = run(ObservationForm::ByReference).await;
            assert_eq!(by_value.entry, by_reference.entry, "{}", episode.instr_id);
            assert_eq!(by_value.steps.len(), by_reference.steps.len());
            for (a, b) in by_value.steps.iter().zip(&by_reference.steps) {
                // The same floats reach the model both ways: bit-identical replies.
                assert_eq!(a.probabilities, b.probabilities, "{}", episode.instr_id);
                assert_eq!(a.view_probabilities, b.view_probabilities);
                assert_eq!(a.language_attention, b.language_attention);
                assert_eq!((a.action, a.step), (b.action, b.step));
            }
            steps += by_value.steps.len();
        }
    }
    assert!(steps >= 20, "only {steps} steps compared");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn replay_by_reference_gives_the_metrics_of_replay_by_value() {
    let w = small_world();
    let server = TestServer::start(with_features(&w.store)).await;
    let client = server.client().await;
    let episodes = &w.episodes[..24];
    let hidden = ProgressBar::hidden();
    let opts = options(Transport::Unary);
    let replay =
        |form| vln_client::replay::replay_as(&client, &w.world, episodes, 8, &opts, form, &hidden);
    let by_value = replay(ObservationForm::ByValue).await.expect("by value");
    let by_reference = replay(ObservationForm::ByReference)
        .await
        .expect("by reference");
    assert_eq!(by_value.entries, by_reference.entries);
    assert_eq!(by_value.summary, by_reference.summary);
    assert_eq!(by_value.steps, by_reference.steps);
    assert_eq!(by_value.summary.episodes, 24);
    server.stop().await;
}

async fn start(client: &mut Client, instruction: &str) -> String {
    client
        .start_episode(vln_api::StartEpisodeRequest {
            instruction: instruction.into(),
            ..Default::default()
        })
        .await
        .expect("start")
        .into_inner()
        .episode_id
}

async fn step(
    client: &mut Client,
    id: &str,
    observation: Observation,
) -> Result<vln_api::StepResponse, tonic::Status> {
    client
        .step(StepRequest {
            episode_id: id.into(),
            observation: Some(observation),
            return_attention: false,
            step: 1,
        })
        .await
        .map(|r| r.into_inner())
}

fn first_observation(form: ObservationForm) -> Observation {
    let w = small_world();
    let mut walker = Walker::start(&w.world, &w.episodes[0]).expect("walker");
    walker.set_form(form);
    walker.observation().expect("observation")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn each_refusal_has_its_code_and_leaves_the_session_as_it_was() {
    let w = small_world();
    let server = TestServer::start(with_features(&w.store)).await;
    let mut client = server.client().await;
    let instruction = &w.episodes[0].instruction;
    let by_value = first_observation(ObservationForm::ByValue);
    let by_reference = first_observation(ObservationForm::ByReference);
    // The reference answer: step 1 of a fresh episode.
    let fresh = start(&mut client, instruction).await;
    let expected = step(&mut client, &fresh, by_value.clone())
        .await
        .expect("step");

    let id = start(&mut client, instruction).await;
    let mut both = by_value.clone();
    both.viewpoint = by_reference.viewpoint.clone();
    let e = step(&mut client, &id, both).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(
        e.message().contains("observation.features")
            && e.message().contains("observation.viewpoint")
            && e.message().contains("not both"),
        "{}",
        e.message()
    );
    let neither = Observation {
        viewpoint: None,
        ..by_reference.clone()
    };
    let e = step(&mut client, &id, neither).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(
        e.message().contains("observation.features")
            && e.message().contains("observation.viewpoint")
            && e.message().contains("neither"),
        "{}",
        e.message()
    );
    let scan = by_reference
        .viewpoint
        .as_ref()
        .expect("a reference")
        .scan
        .clone();
    let missing = Observation {
        viewpoint: Some(ViewpointRef {
            scan: scan.clone(),
            viewpoint_id: "not-a-viewpoint".into(),
        }),
        ..by_reference.clone()
    };
    let e = step(&mut client, &id, missing).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert_eq!(
        e.message(),
        format!(
            "observation.viewpoint: scan {scan:?} viewpoint \"not-a-viewpoint\" is not in the \
             server's feature store"
        )
    );
    // Not one of them counted: step 1 is still the next step and answers as on a fresh episode.
    let after = step(&mut client, &id, by_reference.clone())
        .await
        .expect("step 1 after the refusals");
    assert_eq!(after.step, 1);
    assert_eq!(after.probabilities, expected.probabilities);
    server.stop().await;

    // A server without --features refuses by reference and says so in GetModelInfo.
    let plain = TestServer::start(config()).await;
    let mut client = plain.client().await;
    let info = rpc::model_info(&mut client).await.expect("info");
    assert!(!info.serves_viewpoint_features);
    let id = start(&mut client, instruction).await;
    let e = step(&mut client, &id, by_reference.clone())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(
        e.message()
            .starts_with("observation.viewpoint: this server has no feature store"),
        "{}",
        e.message()
    );
    let after = step(&mut client, &id, by_value).await.expect("by value");
    assert_eq!(
        (after.step, &after.probabilities),
        (1, &expected.probabilities)
    );
    // The client checks before it sends.
    let err = rpc::check_form(&info, ObservationForm::ByReference).unwrap_err();
    assert!(err.to_string().contains("--features"), "{err}");
    plain.stop().await;
}

#[tokio::test]
async fn a_store_of_another_dimension_is_refused_at_start() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("tiny.store");
    let mut writer =
        vln_env::FeatureStoreWriter::create(&path, 4, vln_env::StorePrecision::F32).expect("w");
    writer.add("scan", "vp", &[0.5; 36 * 4]).expect("row");
    writer.finish().expect("finish");
    let err = vln_server::start_with_backend(with_features(&path), backend(), async {})
        .await
        .err()
        .expect("refused");
    let d = backend().description().feature_size;
    assert!(
        err.to_string()
            .ends_with(&format!("holds 4 floats per view but the model reads {d}")),
        "{err}"
    );
}
