//! deploy/ checked without a cluster, a Docker engine or Envoy: every manifest and config
//! parses, and the fields that matter agree with each other and with the server (ports,
//! probes, the episode-id hash policy, flag names, drain time). What these tests cannot show
//! (the image builds, the pods schedule, Envoy accepts its config) is listed in deploy/README.md.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use clap::CommandFactory;
use serde::Deserialize;
use serde_yaml::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .expect("repository root")
}

fn deploy() -> PathBuf {
    repo().join("deploy")
}

/// Every YAML document of a file.
fn docs(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_yaml::Deserializer::from_str(&text)
        .map(|d| Value::deserialize(d).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
        .filter(|v| !v.is_null())
        .collect()
}

fn yaml_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("deploy/ is readable") {
        let path = entry.expect("entry").path();
        if path.is_dir() {
            yaml_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "yaml" || e == "yml") {
            out.push(path);
        }
    }
}

/// All Kubernetes objects under deploy/ (kustomization files and the Envoy config excluded).
fn objects() -> Vec<Value> {
    let mut files = Vec::new();
    yaml_files(&deploy(), &mut files);
    files
        .iter()
        .filter(|p| !p.ends_with("kustomization.yaml") && !p.ends_with("envoy/envoy.yaml"))
        .flat_map(|p| docs(p))
        .collect()
}

fn find<'a>(objects: &'a [Value], kind: &str, name: &str) -> &'a Value {
    objects
        .iter()
        .find(|o| o["kind"] == kind && o["metadata"]["name"] == name)
        .unwrap_or_else(|| panic!("no {kind} named {name} under deploy/"))
}

fn s(v: &Value) -> &str {
    v.as_str()
        .unwrap_or_else(|| panic!("expected a string, got {v:?}"))
}

fn u(v: &Value) -> u64 {
    v.as_u64()
        .unwrap_or_else(|| panic!("expected a number, got {v:?}"))
}

fn env<'a>(container: &'a Value, name: &str) -> Option<&'a Value> {
    container["env"]
        .as_sequence()?
        .iter()
        .find(|e| e["name"] == name)
}

fn port_of(addr: &str) -> u64 {
    addr.rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .expect("HOST:PORT")
}

fn container_port(container: &Value, name: &str) -> u64 {
    let port = container["ports"]
        .as_sequence()
        .expect("ports")
        .iter()
        .find(|p| p["name"] == name)
        .unwrap_or_else(|| panic!("no container port named {name}"));
    u(&port["containerPort"])
}

fn server_flags_env() -> BTreeSet<String> {
    vln_server::ServerConfig::command()
        .get_arguments()
        .filter_map(|a| a.get_env().map(|e| e.to_string_lossy().into_owned()))
        .collect()
}

#[test]
fn every_yaml_file_parses_and_every_kustomization_entry_exists() {
    let mut files = Vec::new();
    yaml_files(&deploy(), &mut files);
    assert!(files.len() >= 10, "{files:?}");
    for f in &files {
        assert!(!docs(f).is_empty(), "{} is empty", f.display());
    }
    for k in files.iter().filter(|p| p.ends_with("kustomization.yaml")) {
        let dir = k.parent().expect("dir");
        let doc = &docs(k)[0];
        for key in ["resources", "components"] {
            for r in doc[key].as_sequence().into_iter().flatten() {
                assert!(
                    dir.join(s(r)).exists(),
                    "{}: {key} {r:?} is missing",
                    k.display()
                );
            }
        }
        for g in doc["configMapGenerator"]
            .as_sequence()
            .into_iter()
            .flatten()
        {
            for f in g["files"].as_sequence().expect("files") {
                assert!(
                    dir.join(s(f)).is_file(),
                    "{}: {f:?} is missing",
                    k.display()
                );
            }
        }
    }
}

#[test]
fn the_deployment_probes_ports_and_drain_fit_the_server() {
    let objects = objects();
    let deployment = find(&objects, "Deployment", "vln-server");
    let pod = &deployment["spec"]["template"];
    let c = &pod["spec"]["containers"][0];
    let grpc = container_port(c, "grpc");
    let metrics = container_port(c, "metrics");

    // The server listens where the ports say.
    assert_eq!(
        port_of(s(&env(c, "VLN_LISTEN").expect("VLN_LISTEN")["value"])),
        grpc
    );
    assert_eq!(
        port_of(s(
            &env(c, "VLN_METRICS_LISTEN").expect("VLN_METRICS_LISTEN")["value"]
        )),
        metrics
    );
    // Every VLN_* variable is a real flag of vln-server.
    let flags = server_flags_env();
    for e in c["env"].as_sequence().expect("env") {
        let name = s(&e["name"]);
        assert!(
            flags.contains(name),
            "{name} is not a vln-server flag: {flags:?}"
        );
    }

    // Native gRPC probes on the gRPC port; readiness asks for the Navigator service.
    for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
        assert_eq!(u(&c[probe]["grpc"]["port"]), grpc, "{probe}");
    }
    assert_eq!(
        s(&c["readinessProbe"]["grpc"]["service"]),
        vln_api::SERVICE_NAME
    );

    // Prometheus scrapes the metrics port.
    let ann = &pod["metadata"]["annotations"];
    assert_eq!(s(&ann["prometheus.io/scrape"]), "true");
    assert_eq!(
        s(&ann["prometheus.io/port"]).parse::<u64>().unwrap(),
        metrics
    );

    // Drain: preStop sleep + the server's grace must fit in the termination grace period.
    let grace: f64 = s(&env(c, "VLN_SHUTDOWN_GRACE").expect("VLN_SHUTDOWN_GRACE")["value"])
        .parse()
        .unwrap();
    let pre_stop = u(&c["lifecycle"]["preStop"]["sleep"]["seconds"]) as f64;
    let termination = u(&pod["spec"]["terminationGracePeriodSeconds"]) as f64;
    assert!(
        pre_stop + grace + 5.0 <= termination,
        "{pre_stop} + {grace} vs {termination}"
    );

    // Sized resources, non-root, no rolling update that drops capacity.
    assert!(c["resources"]["requests"]["cpu"].is_string());
    assert!(c["resources"]["requests"]["memory"].is_string());
    assert!(c["resources"]["limits"]["memory"].is_string());
    assert_eq!(pod["spec"]["securityContext"]["runAsNonRoot"], true);
    assert_ne!(u(&pod["spec"]["securityContext"]["runAsUser"]), 0);
    assert_eq!(
        u(&deployment["spec"]["strategy"]["rollingUpdate"]["maxUnavailable"]),
        0
    );

    // Services and the PDB select these pods; the headless one is headless.
    let labels = &pod["metadata"]["labels"];
    let headless = find(&objects, "Service", "vln-server-headless");
    assert_eq!(s(&headless["spec"]["clusterIP"]), "None");
    for svc in [headless, find(&objects, "Service", "vln-server")] {
        let sel = svc["spec"]["selector"].as_mapping().expect("selector");
        for (k, v) in sel {
            assert_eq!(&labels[k], v, "selector {k:?}");
        }
        let p = &svc["spec"]["ports"][0];
        assert_eq!(s(&p["name"]), "grpc");
        assert_eq!(s(&p["targetPort"]), "grpc");
        assert_eq!(u(&p["port"]), grpc);
    }
    let pdb = find(&objects, "PodDisruptionBudget", "vln-server");
    for (k, v) in pdb["spec"]["selector"]["matchLabels"]
        .as_mapping()
        .expect("selector")
    {
        assert_eq!(&labels[k], v);
    }
}

#[test]
fn envoy_hashes_on_the_episode_header_over_every_replica() {
    let cfg = &docs(&deploy().join("envoy/envoy.yaml"))[0];
    let listeners = cfg["static_resources"]["listeners"]
        .as_sequence()
        .expect("listeners");
    let hcm = &listeners[0]["filter_chains"][0]["filters"][0]["typed_config"];
    assert_eq!(s(&hcm["codec_type"]), "HTTP2");
    let routes = hcm["route_config"]["virtual_hosts"][0]["routes"]
        .as_sequence()
        .expect("routes");
    let nav = routes
        .iter()
        .find(|r| r["match"]["prefix"] == format!("/{}/", vln_api::SERVICE_NAME).as_str())
        .expect("a route for the Navigator service");
    let hash = nav["route"]["hash_policy"]
        .as_sequence()
        .expect("hash_policy");
    assert_eq!(
        s(&hash[0]["header"]["header_name"]),
        vln_api::EPISODE_ID_HEADER
    );
    // Streams may be long: no route timeout on the Navigator route.
    assert_eq!(s(&nav["route"]["timeout"]), "0s");
    // Only retries where the request never ran (a Step is not idempotent).
    let retry_on = s(&nav["route"]["retry_policy"]["retry_on"]);
    for unsafe_condition in ["reset", "5xx", "gateway-error", "retriable-status-codes"] {
        assert!(
            !retry_on.split(',').any(|c| c == unsafe_condition),
            "{retry_on}"
        );
    }

    let cluster = &cfg["static_resources"]["clusters"][0];
    assert_eq!(s(&nav["route"]["cluster"]), s(&cluster["name"]));
    assert!(matches!(s(&cluster["lb_policy"]), "RING_HASH" | "MAGLEV"));
    assert_eq!(s(&cluster["type"]), "STRICT_DNS");
    assert!(cluster["typed_extension_protocol_options"]
        ["envoy.extensions.upstreams.http.v3.HttpProtocolOptions"]["explicit_http_config"]
        ["http2_protocol_options"]
        .is_mapping());
    let hc = &cluster["health_checks"][0]["grpc_health_check"];
    assert_eq!(s(&hc["service_name"]), vln_api::SERVICE_NAME);

    // It discovers the pods through the headless Service, on the gRPC port.
    let addr = &cluster["load_assignment"]["endpoints"][0]["lb_endpoints"][0]["endpoint"]
        ["address"]["socket_address"];
    let objects = objects();
    let ns = s(&find(&objects, "Namespace", "vln")["metadata"]["name"]);
    assert_eq!(
        s(&addr["address"]),
        format!("vln-server-headless.{ns}.svc.cluster.local")
    );
    let headless = find(&objects, "Service", "vln-server-headless");
    assert_eq!(
        u(&addr["port_value"]),
        u(&headless["spec"]["ports"][0]["port"])
    );

    // The Envoy Deployment mounts this config and exposes the listener port.
    let envoy = find(&objects, "Deployment", "vln-envoy");
    let spec = &envoy["spec"]["template"]["spec"];
    assert_eq!(s(&spec["volumes"][0]["configMap"]["name"]), "vln-envoy");
    let listen = u(&listeners[0]["address"]["socket_address"]["port_value"]);
    assert_eq!(container_port(&spec["containers"][0], "grpc"), listen);
}

#[test]
fn istio_and_redis_agree_with_the_rest() {
    let objects = objects();
    let dr = find(&objects, "DestinationRule", "vln-server");
    assert_eq!(
        s(&dr["spec"]["trafficPolicy"]["loadBalancer"]["consistentHash"]["httpHeaderName"]),
        vln_api::EPISODE_ID_HEADER
    );
    assert_eq!(s(&dr["spec"]["host"]), "vln-server.vln.svc.cluster.local");

    // The Redis component points the servers at the Redis Service, with a real flag.
    let component = &docs(&deploy().join("redis/kustomization.yaml"))[0];
    let patch: Vec<Value> = serde_yaml::from_str(s(&component["patches"][0]["patch"])).unwrap();
    let value = &patch[0]["value"];
    assert!(server_flags_env().contains(s(&value["name"])));
    let url = s(&value["value"]);
    let redis = find(&objects, "Service", "vln-redis");
    assert_eq!(
        url,
        format!(
            "redis://vln-redis:{}",
            u(&redis["spec"]["ports"][0]["port"])
        )
    );
}

#[test]
fn the_dockerfile_builds_dist_runs_as_non_root_and_checks_health() {
    let text = std::fs::read_to_string(deploy().join("Dockerfile")).expect("Dockerfile");
    // Join continuation lines, drop comments.
    let joined = text.replace("\\\n", " ");
    let lines: Vec<&str> = joined
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect();
    let stages = lines.iter().filter(|l| l.starts_with("FROM ")).count();
    assert!(stages >= 2, "multi-stage");
    assert!(lines
        .iter()
        .any(|l| l.contains("cargo build") && l.contains("--profile dist")));
    assert!(lines.iter().any(|l| l.starts_with("COPY models/default ")));
    let user = lines
        .iter()
        .rfind(|l| l.starts_with("USER "))
        .expect("USER");
    assert!(!user.contains("root") && !user.ends_with(" 0") && !user.contains(" 0:"));
    let exposed: BTreeSet<u64> = lines
        .iter()
        .filter(|l| l.starts_with("EXPOSE "))
        .flat_map(|l| {
            l.split_whitespace()
                .skip(1)
                .map(|p| p.parse::<u64>().unwrap())
        })
        .collect();
    let objects = objects();
    let c =
        &find(&objects, "Deployment", "vln-server")["spec"]["template"]["spec"]["containers"][0];
    let expected: BTreeSet<u64> = [container_port(c, "grpc"), container_port(c, "metrics")].into();
    assert_eq!(exposed, expected);
    let health = lines
        .iter()
        .find(|l| l.starts_with("HEALTHCHECK"))
        .expect("HEALTHCHECK");
    assert!(health.contains("\"vln-client\", \"health\""), "{health}");
    for var in ["VLN_MODEL", "VLN_LISTEN", "VLN_METRICS_LISTEN"] {
        assert!(joined.contains(&format!("{var}=")), "{var}");
        assert!(server_flags_env().contains(var));
    }
}

#[test]
fn ghz_configs_call_real_methods_with_the_episode_header() {
    let dir = deploy().join("ghz");
    let proto = std::fs::read_to_string(repo().join("proto/vln/v1/navigator.proto")).unwrap();
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "json") {
            continue;
        }
        seen += 1;
        let cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let call = cfg["call"].as_str().expect("call");
        let method = call
            .strip_prefix(&format!("{}.", vln_api::SERVICE_NAME))
            .expect("a Navigator method");
        assert!(proto.contains(&format!("rpc {method}(")), "{call}");
        assert!(repo().join(cfg["proto"].as_str().unwrap()).is_file());
        if method == "Episode" {
            assert!(cfg["stream-call-count"].as_u64().unwrap() >= 2);
            assert!(cfg["binary-file"].is_string());
        } else {
            assert!(cfg["metadata"][vln_api::EPISODE_ID_HEADER]
                .as_str()
                .unwrap()
                .contains("{{.WorkerID}}"));
        }
    }
    assert_eq!(seen, 4);
    assert!(dir.join("run.sh").is_file());
    // The by-reference Step reads the call data `ghz-data --by-reference` writes for run.sh.
    let by_ref: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("step-by-reference.json")).unwrap())
            .unwrap();
    assert_eq!(
        by_ref["binary-file"].as_str(),
        Some(".cache/ghz/by-reference/step.bin")
    );
    let run = std::fs::read_to_string(dir.join("run.sh")).unwrap();
    assert!(run.contains("DATA=.cache/ghz/by-reference") && run.contains("--by-reference"));
}
