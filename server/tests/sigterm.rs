//! SIGTERM on a real `vln-server` process: health turns NOT_SERVING, a new episode gets
//! UNAVAILABLE while an open one is still answered (the drain delay), and the process exits
//! with status 0 within `--shutdown-grace` (`--drain-timeout`).

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use tonic::Code;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;
use vln_api::{Observation, StartEpisodeRequest, StepRequest};
use vln_client::rpc;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_and_exits_within_the_bound() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vln-server"))
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", "off"])
        .args(["--log-format", "json", "--drain-delay", "2"])
        .args(["--drain-timeout", "10"])
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("vln-server starts");
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                return;
            }
        }
    });
    let addr: SocketAddr = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .expect("the server logs its address");
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
            continue;
        };
        let fields = &v["fields"];
        if fields["message"]
            .as_str()
            .is_some_and(|m| m.starts_with("serving vln.v1.Navigator"))
        {
            break fields["addr"]
                .as_str()
                .expect("addr")
                .parse()
                .expect("an address");
        }
    };
    let url = format!("http://{addr}");
    let mut client = rpc::connect(&url).await.expect("connect");
    let dim = rpc::model_info(&mut client)
        .await
        .expect("info")
        .feature_size as usize;
    let id = client
        .start_episode(StartEpisodeRequest {
            instruction: "walk past the sofa and stop at the door".into(),
            ..Default::default()
        })
        .await
        .expect("start")
        .into_inner()
        .episode_id;
    let step = |number: u32| StepRequest {
        episode_id: id.clone(),
        observation: Some(Observation {
            features: vec![0.25; 36 * dim],
            heading: 0.0,
            elevation: 0.0,
            candidates: vec![],
            viewpoint: None,
        }),
        return_attention: false,
        step: number,
    };
    client.step(step(1)).await.expect("step 1");

    let pid = child.id().to_string();
    let sent = Instant::now();
    let killed = Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill runs");
    assert!(killed.success());
    let channel = tonic::transport::Endpoint::from_shared(url.clone())
        .expect("url")
        .connect()
        .await
        .expect("connect for health");
    let mut health = HealthClient::new(channel);
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let status = health
            .check(HealthCheckRequest {
                service: "vln.v1.Navigator".into(),
            })
            .await
            .expect("health answers during the drain")
            .into_inner()
            .status;
        if status == 2 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "health still {status} after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let s = client
        .start_episode(StartEpisodeRequest {
            instruction: "turn left".into(),
            ..Default::default()
        })
        .await
        .expect_err("no new episodes while draining");
    assert_eq!(s.code(), Code::Unavailable, "{s:?}");
    assert!(s.message().contains("shutting down"), "{}", s.message());
    let r = client
        .step(step(2))
        .await
        .expect("the open episode is answered during the drain delay")
        .into_inner();
    assert_eq!(r.step, 2);
    drop(health);
    let deadline = Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        assert!(
            Instant::now() < deadline,
            "still running 15 s after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let took = sent.elapsed();
    assert!(status.success(), "exit status {status:?}");
    assert!(
        took >= Duration::from_secs(2),
        "exited before the drain delay: {took:?}"
    );
    assert!(
        took < Duration::from_secs(10),
        "exited after the bound: {took:?}"
    );
}
