//! `vln-server`: serves the navigation model over gRPC. `vln-server --help` lists the flags;
//! with no arguments it serves the bundled model on 127.0.0.1:50051.

use clap::Parser;
use tracing_subscriber::EnvFilter;
use vln_server::{LogFormat, ServerConfig};

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let config = ServerConfig::parse();
    // Freed step buffers stay in the heap for the next step (see vln_model::allocator).
    vln_model::allocator::keep_freed_buffers();
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    match config.log_format {
        LogFormat::Human => tracing_subscriber::fmt().with_env_filter(filter).init(),
        LogFormat::Json => tracing_subscriber::fmt()
            .json()
            .with_env_filter(filter)
            .init(),
    }
    vln_server::serve(config, vln_server::shutdown::signal()).await?;
    Ok(())
}
