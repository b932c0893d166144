//! TLS and API keys with real handshakes on loopback: certificates made in the test with
//! rcgen (a CA, the server's certificate for 127.0.0.1 and localhost, client certificates);
//! a client that trusts another CA, a plaintext client, a client without a certificate when
//! mutual TLS is on, one with a certificate of another CA, and keys that do not match their
//! certificate are all refused; Navigator calls without the right `authorization: Bearer`
//! key get UNAUTHENTICATED while health and reflection stay open.

mod common;

use std::path::PathBuf;

use common::{world_and_episodes, TestServer};
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};
use tonic::Code;
use vln_client::rpc::{self, ConnectArgs, Transport};
use vln_server::ServerConfig;

const API_KEY: &str = "test-api-key-0123456789abcdef";

/// A certificate authority.
fn authority(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name.push(DnType::CommonName, name);
    p.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    CertifiedIssuer::self_signed(p, KeyPair::generate().unwrap()).unwrap()
}

/// A certificate signed by `ca`: (certificate PEM, key PEM).
fn leaf(ca: &CertifiedIssuer<'static, KeyPair>, names: &[&str], client: bool) -> (String, String) {
    let mut p =
        CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
    p.distinguished_name.push(
        DnType::CommonName,
        names.first().copied().unwrap_or("client"),
    );
    p.extended_key_usages = vec![if client {
        ExtendedKeyUsagePurpose::ClientAuth
    } else {
        ExtendedKeyUsagePurpose::ServerAuth
    }];
    let key = KeyPair::generate().unwrap();
    let cert = p.signed_by(&key, ca).unwrap();
    (cert.pem(), key.serialize_pem())
}

/// The files of one test's PKI.
struct Pki {
    dir: tempfile::TempDir,
}

impl Pki {
    fn new() -> Self {
        Self {
            dir: tempfile::tempdir().unwrap(),
        }
    }

    fn write(&self, name: &str, pem: &str) -> PathBuf {
        let path = self.dir.path().join(name);
        std::fs::write(&path, pem).unwrap();
        path
    }
}

fn tls_config(pki: &Pki, cert: &str, key: &str, client_ca: Option<&str>) -> ServerConfig {
    ServerConfig {
        tls_cert: Some(pki.write("server.pem", cert)),
        tls_key: Some(pki.write("server.key", key)),
        tls_client_ca: client_ca.map(|ca| pki.write("client-ca.pem", ca)),
        ..common::config()
    }
}

fn https(server: &TestServer) -> String {
    server.url.replacen("http://", "https://", 1)
}

/// Connects and asks for the model description (the first call completes a TLS 1.3
/// handshake whose client certificate the server rejects).
async fn info(url: &str, args: &ConnectArgs) -> Result<vln_api::ModelInfo, String> {
    let mut client = rpc::connect_with(url, args)
        .await
        .map_err(|e| e.to_string())?;
    rpc::model_info(&mut client)
        .await
        .map_err(|e| e.to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tls_handshakes_succeed_with_the_right_ca_and_fail_otherwise() {
    let pki = Pki::new();
    let ca = authority("vln test CA");
    let other = authority("some other CA");
    let (cert, key) = leaf(&ca, &["localhost", "127.0.0.1"], false);
    let server = TestServer::start(tls_config(&pki, &cert, &key, None)).await;
    let url = https(&server);
    let trusting = ConnectArgs {
        tls_ca: Some(pki.write("ca.pem", &ca.pem())),
        ..Default::default()
    };

    // A whole episode over TLS, unary and stream.
    let mut client = rpc::connect_with(&url, &trusting)
        .await
        .expect("TLS connects");
    let (world, episodes) = world_and_episodes();
    for transport in [Transport::Unary, Transport::Stream] {
        let run = rpc::run_episode(&mut client, &world, &episodes[0], "", 5, transport, false)
            .await
            .expect("an episode over TLS");
        assert!(!run.steps.is_empty());
    }
    // The name in the certificate is checked: localhost is in it, another name is not.
    let named = |domain: &str| ConnectArgs {
        tls_domain: Some(domain.into()),
        ..trusting.clone()
    };
    info(&url, &named("localhost"))
        .await
        .expect("localhost is a name of the certificate");
    let err = info(&url, &named("elsewhere.example")).await.unwrap_err();
    assert!(err.to_lowercase().contains("certificate"), "{err}");
    // Another CA: the server's certificate is not trusted.
    let distrusting = ConnectArgs {
        tls_ca: Some(pki.write("other-ca.pem", &other.pem())),
        ..Default::default()
    };
    let err = info(&url, &distrusting).await.unwrap_err();
    assert!(err.to_lowercase().contains("certificate"), "{err}");
    assert!(err.contains("UnknownIssuer"), "{err}");
    // Plaintext against the TLS port: no answer.
    assert!(info(&server.url, &ConnectArgs::default()).await.is_err());
    // https:// without a CA, or a CA with http://: the client says what is missing.
    let err = info(&url, &ConnectArgs::default()).await.unwrap_err();
    assert!(err.contains("needs --tls-ca"), "{err}");
    let err = info(&server.url, &trusting).await.unwrap_err();
    assert!(err.contains("not https://"), "{err}");
    // The health service answers over TLS too.
    let status =
        vln_client::health::check_with(&url, "", std::time::Duration::from_secs(5), &trusting)
            .await
            .expect("health over TLS");
    assert_eq!(status.as_str_name(), "SERVING");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mutual_tls_requires_a_client_certificate_of_the_client_ca() {
    let pki = Pki::new();
    let ca = authority("vln server CA");
    let client_ca = authority("vln client CA");
    let other = authority("some other CA");
    let (cert, key) = leaf(&ca, &["127.0.0.1"], false);
    let server = TestServer::start(tls_config(&pki, &cert, &key, Some(&client_ca.pem()))).await;
    let url = https(&server);
    let ca_file = pki.write("ca.pem", &ca.pem());
    let with_cert = |name: &str, (cert, key): (String, String)| ConnectArgs {
        tls_ca: Some(ca_file.clone()),
        tls_cert: Some(pki.write(&format!("{name}.pem"), &cert)),
        tls_key: Some(pki.write(&format!("{name}.key"), &key)),
        ..Default::default()
    };
    let good = with_cert("robot", leaf(&client_ca, &["robot-7"], true));
    let got = info(&url, &good)
        .await
        .expect("a client certificate of the client CA");
    assert!(got.feature_size > 0);
    // No client certificate.
    let bare = ConnectArgs {
        tls_ca: Some(ca_file.clone()),
        ..Default::default()
    };
    let err = info(&url, &bare).await.unwrap_err();
    // TLS 1.3: the server's alert (CertificateRequired) comes after the client's handshake,
    // so the first call fails on the connection (the alert, a close or a broken pipe).
    assert!(
        err.contains("transport error"),
        "without a client certificate: {err}"
    );
    // A certificate of another CA.
    let stranger = with_cert("stranger", leaf(&other, &["stranger"], true));
    // Refused in the handshake (the server closes the connection; the alert varies).
    info(&url, &stranger)
        .await
        .expect_err("a client certificate of another CA");
    // A key that is not the certificate's.
    let (cert, _) = leaf(&client_ca, &["robot-8"], true);
    let (_, wrong_key) = leaf(&client_ca, &["robot-9"], true);
    let mismatched = with_cert("mismatched", (cert, wrong_key));
    let err = info(&url, &mismatched).await.unwrap_err();
    assert!(
        err.contains("KeyMismatch"),
        "with a key that is not the certificate's: {err}"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_server_whose_key_is_not_its_certificates_refuses_to_start() {
    let pki = Pki::new();
    let ca = authority("vln test CA");
    let (cert, _) = leaf(&ca, &["127.0.0.1"], false);
    let (_, other_key) = leaf(&ca, &["127.0.0.1"], false);
    let config = tls_config(&pki, &cert, &other_key, None);
    let err = match vln_server::start_with_backend(config, common::backend(), async {}).await {
        Ok(_) => panic!("a server with a mismatched key started"),
        Err(e) => e.to_string(),
    };
    assert!(
        err.starts_with("--tls-cert/--tls-key/--tls-client-ca: "),
        "{err}"
    );
    // A file that is not a key at all is named with its flag.
    let config = ServerConfig {
        tls_key: Some(pki.write("not-a-key.pem", &cert)),
        ..tls_config(&pki, &cert, &other_key, None)
    };
    let err = match vln_server::start_with_backend(config, common::backend(), async {}).await {
        Ok(_) => panic!("a server with a certificate as its key started"),
        Err(e) => e.to_string(),
    };
    assert!(err.starts_with("--tls-key: "), "{err}");
    assert!(err.contains("expected a PEM private key"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_api_key_guards_the_navigator_and_leaves_health_and_reflection_open() {
    let config = ServerConfig {
        api_key: Some(API_KEY.parse().unwrap()),
        ..common::config()
    };
    let server = TestServer::start(config).await;
    let keyed = |key: &str| ConnectArgs {
        api_key: Some(key.parse().unwrap()),
        ..Default::default()
    };
    // Without a key, and with a wrong one: UNAUTHENTICATED, on every navigator call.
    for (args, says) in [
        (
            ConnectArgs::default(),
            "expected the header `authorization: Bearer <api key>`",
        ),
        (
            keyed("not-the-key-0123456789"),
            "not the one this server accepts",
        ),
    ] {
        let mut client = rpc::connect_with(&server.url, &args).await.unwrap();
        let s = client
            .get_model_info(vln_api::GetModelInfoRequest {})
            .await
            .unwrap_err();
        assert_eq!(s.code(), Code::Unauthenticated, "{s:?}");
        assert!(s.message().contains(says), "{}", s.message());
        assert!(!s.message().contains(API_KEY), "{}", s.message());
        let s = client
            .start_episode(vln_api::StartEpisodeRequest {
                instruction: "walk to the door".into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(s.code(), Code::Unauthenticated);
        let s = client
            .step(vln_api::StepRequest {
                episode_id: "anything".into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(s.code(), Code::Unauthenticated);
    }
    // With the key: a whole episode.
    let mut client = rpc::connect_with(&server.url, &keyed(API_KEY))
        .await
        .unwrap();
    let (world, episodes) = world_and_episodes();
    rpc::run_episode(
        &mut client,
        &world,
        &episodes[1],
        "",
        4,
        Transport::Unary,
        false,
    )
    .await
    .expect("an episode with the key");
    // Health and reflection need no key.
    let status = vln_client::health::check(&server.url, "", std::time::Duration::from_secs(5))
        .await
        .expect("health without a key");
    assert_eq!(status.as_str_name(), "SERVING");
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut reflection =
        tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(channel);
    let req = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            ),
        ),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .expect("reflection without a key")
        .into_inner();
    assert!(replies
        .message()
        .await
        .unwrap()
        .unwrap()
        .message_response
        .is_some());
    // The key is in neither the server's Debug form nor its --help.
    let parsed =
        <ServerConfig as clap::Parser>::try_parse_from(["vln-server", "--api-key", API_KEY])
            .unwrap();
    assert!(!format!("{parsed:?}").contains(API_KEY));
    server.stop().await;
}
