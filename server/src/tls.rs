//! TLS on the gRPC port (rustls, ring provider): `--tls-cert` and `--tls-key` (PEM) serve TLS;
//! `--tls-client-ca` (PEM) also requires every client to present a certificate signed by that
//! CA (mutual TLS). Metrics stay plain HTTP on their own port.

use std::path::Path;

use tonic::transport::{Certificate, Identity, ServerTlsConfig};

use crate::config::ConfigError;

fn read(flag: &'static str, path: &Path) -> Result<Vec<u8>, ConfigError> {
    std::fs::read(path).map_err(|e| ConfigError {
        flag,
        message: format!("reading {}: {e}", path.display()),
    })
}

/// The TLS settings of the flags; `None` without `--tls-cert`/`--tls-key`.
pub fn server_config(
    cert: Option<&Path>,
    key: Option<&Path>,
    client_ca: Option<&Path>,
) -> Result<Option<ServerTlsConfig>, ConfigError> {
    let (cert, key) = match (cert, key) {
        (None, None) => {
            if client_ca.is_some() {
                return Err(ConfigError {
                    flag: "tls-client-ca",
                    message: "needs --tls-cert and --tls-key (mutual TLS is TLS first)".into(),
                });
            }
            return Ok(None);
        }
        (Some(_), None) => {
            return Err(ConfigError {
                flag: "tls-key",
                message: "required with --tls-cert (the certificate's private key, PEM)".into(),
            })
        }
        (None, Some(_)) => {
            return Err(ConfigError {
                flag: "tls-cert",
                message: "required with --tls-key (the server's certificate chain, PEM)".into(),
            })
        }
        (Some(c), Some(k)) => (c, k),
    };
    let cert_pem = read("tls-cert", cert)?;
    let key_pem = read("tls-key", key)?;
    if !String::from_utf8_lossy(&cert_pem).contains("-----BEGIN CERTIFICATE-----") {
        return Err(ConfigError {
            flag: "tls-cert",
            message: format!("{}: expected a PEM certificate chain", cert.display()),
        });
    }
    if !String::from_utf8_lossy(&key_pem).contains("PRIVATE KEY-----") {
        return Err(ConfigError {
            flag: "tls-key",
            message: format!("{}: expected a PEM private key", key.display()),
        });
    }
    let mut tls = ServerTlsConfig::new().identity(Identity::from_pem(cert_pem, key_pem));
    if let Some(ca) = client_ca {
        let ca_pem = read("tls-client-ca", ca)?;
        if !String::from_utf8_lossy(&ca_pem).contains("-----BEGIN CERTIFICATE-----") {
            return Err(ConfigError {
                flag: "tls-client-ca",
                message: format!("{}: expected a PEM CA certificate", ca.display()),
            });
        }
        tls = tls.client_ca_root(Certificate::from_pem(ca_pem));
    }
    Ok(Some(tls))
}
