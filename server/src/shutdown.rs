//! Graceful shutdown (the drain): on SIGTERM or Ctrl-C the health status turns NOT_SERVING,
//! new episodes are refused (UNAVAILABLE), the open episodes are still answered for
//! `--drain-delay`, then the listener closes: the in-flight steps finish, open Episode streams
//! end with UNAVAILABLE after their current step, and the server exits (at the latest
//! `--shutdown-grace`, alias `--drain-timeout`, after the signal). The order is kept in
//! `lib.rs`; this module only waits for the signal.

/// Resolves on SIGTERM or Ctrl-C (SIGINT).
pub async fn signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("Ctrl-C received: shutting down"),
        _ = term => tracing::info!("SIGTERM received: shutting down"),
    }
}
