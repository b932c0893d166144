//! `vln-client health`: asks a server's standard `grpc.health.v1` service, exits 0 when it
//! answers SERVING and 1 otherwise, like `grpc_health_probe`. The container image uses it as
//! its Docker HEALTHCHECK (Kubernetes uses its native gRPC probe instead).

use std::time::Duration;

use clap::Args;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

use crate::error::{ClientError, Result};
use crate::rpc;

/// Arguments of `vln-client health`.
#[derive(Debug, Clone, Args)]
pub struct HealthArgs {
    /// Server URL.
    #[arg(long, env = "VLN_SERVER", default_value = rpc::DEFAULT_SERVER)]
    pub server: String,

    /// Service to ask about ("" = the whole server, or `vln.v1.Navigator`).
    #[arg(long, default_value = "")]
    pub service: String,

    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,

    #[command(flatten)]
    pub connect: rpc::ConnectArgs,
}

/// The serving status of `service` at `url`.
pub async fn check(url: &str, service: &str, timeout: Duration) -> Result<ServingStatus> {
    check_with(url, service, timeout, &rpc::ConnectArgs::default()).await
}

/// [`check`] over TLS (the health service needs no API key).
pub async fn check_with(
    url: &str,
    service: &str,
    timeout: Duration,
    connect: &rpc::ConnectArgs,
) -> Result<ServingStatus> {
    let channel = rpc::channel(url, connect, timeout).await?;
    let mut client = HealthClient::new(channel);
    let call = client.check(HealthCheckRequest {
        service: service.to_string(),
    });
    let reply = tokio::time::timeout(timeout, call)
        .await
        .map_err(|_| {
            ClientError::rpc(
                "grpc.health.v1.Health/Check",
                tonic::Status::deadline_exceeded(format!("no answer within {timeout:?}")),
            )
        })?
        .map_err(|s| ClientError::rpc("grpc.health.v1.Health/Check", s))?
        .into_inner();
    Ok(ServingStatus::try_from(reply.status).unwrap_or(ServingStatus::Unknown))
}

/// Runs `vln-client health`: prints the status; an error unless SERVING.
pub async fn run(args: &HealthArgs) -> Result<()> {
    let timeout = Duration::try_from_secs_f64(args.timeout).map_err(|_| {
        ClientError::Invalid(format!("--timeout: expected seconds, got {}", args.timeout))
    })?;
    let status = check_with(&args.server, &args.service, timeout, &args.connect).await?;
    println!("{}", status.as_str_name());
    if status == ServingStatus::Serving {
        Ok(())
    } else {
        Err(ClientError::Invalid(format!(
            "{} reports {} for service {:?}",
            args.server,
            status.as_str_name(),
            args.service
        )))
    }
}
