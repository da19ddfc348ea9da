//! TLS to PostgreSQL, chosen by the URL's `sslmode` (libpq's names). `disable` and `prefer` (the
//! default) connect in plain text; `require`, `verify-ca` and `verify-full` connect over TLS only,
//! and all three verify the server's certificate chain and host name (libpq's `verify-full`;
//! stricter than its `require`, which takes any certificate) against the system's roots and the PEM
//! file named by `sslrootcert`, when the URL gives one (a managed database's CA bundle).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio_postgres_rustls::MakeRustlsConnect;

/// Whether and how a connection is encrypted.
#[derive(Clone)]
pub enum Tls {
    Plain,
    Verified(MakeRustlsConnect),
}

/// What the URL asked for, with `sslmode` and `sslrootcert` taken out of it (the PostgreSQL client
/// knows only some of libpq's modes, and no `sslrootcert`).
#[derive(Debug, PartialEq)]
pub struct TlsRequest {
    pub url: String,
    pub tls: bool,
    pub root_cert: Option<PathBuf>,
}

/// Split the TLS settings off `url`: a `postgres://` URL's query parameters, or the words of a
/// `key=value` connection string.
pub fn split(url: &str) -> Result<TlsRequest, String> {
    let is_url = url.starts_with("postgres://") || url.starts_with("postgresql://");
    let (base, params, sep) = if is_url {
        match url.split_once('?') {
            Some((b, q)) => (b.to_string(), q.split('&').collect::<Vec<_>>(), "&"),
            None => (url.to_string(), Vec::new(), "&"),
        }
    } else {
        (String::new(), url.split_whitespace().collect(), " ")
    };
    let mut rest = Vec::new();
    let (mut tls, mut root_cert) = (false, None);
    for p in params {
        match p.split_once('=') {
            Some(("sslmode", m)) => {
                tls = match m {
                    "disable" | "prefer" => false,
                    "require" | "verify-ca" | "verify-full" => true,
                    other => {
                        return Err(format!(
                        "sslmode '{other}': use disable, prefer, require, verify-ca or verify-full"
                    ))
                    }
                }
            }
            Some(("sslrootcert", path)) => root_cert = Some(PathBuf::from(path)),
            _ => rest.push(p),
        }
    }
    let url = match (is_url, rest.is_empty()) {
        (true, true) => base,
        (true, false) => format!("{base}?{}", rest.join(sep)),
        (false, _) => rest.join(sep),
    };
    if root_cert.is_some() && !tls {
        return Err(
            "sslrootcert is given but sslmode does not ask for TLS (sslmode=verify-full)".into(),
        );
    }
    Ok(TlsRequest {
        url,
        tls,
        root_cert,
    })
}

/// A TLS connector that trusts the system's roots and those in `root_cert`.
pub fn verified(root_cert: Option<&Path>) -> Result<Tls, String> {
    let mut roots = rustls::RootCertStore::empty();
    // a system without a CA bundle is fine when the URL names the CA
    for cert in rustls_native_certs::load_native_certs().certs {
        let _ = roots.add(cert);
    }
    if let Some(path) = root_cert {
        use rustls::pki_types::{pem::PemObject, CertificateDer};
        let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(path)
            .and_then(|it| it.collect::<Result<_, _>>())
            .map_err(|e| format!("sslrootcert {}: {e}", path.display()))?;
        if certs.is_empty() {
            return Err(format!(
                "sslrootcert {}: no certificate in it",
                path.display()
            ));
        }
        for cert in certs {
            roots
                .add(cert)
                .map_err(|e| format!("sslrootcert {}: {e}", path.display()))?;
        }
    }
    if roots.is_empty() {
        return Err("no trusted roots (give sslrootcert=PATH)".into());
    }
    let provider = Arc::new(rustls::crypto::aws_lc_rs::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(Tls::Verified(MakeRustlsConnect::new(config)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tls_settings_come_off_urls_and_connection_strings() {
        let r = split(
            "postgres://u:p@db:5432/x?sslmode=verify-full&sslrootcert=/ca.pem&connect_timeout=3",
        )
        .unwrap();
        assert_eq!(r.url, "postgres://u:p@db:5432/x?connect_timeout=3");
        assert!(r.tls);
        assert_eq!(r.root_cert.as_deref(), Some(Path::new("/ca.pem")));
        let r = split("postgres://u@db/x?sslmode=require").unwrap();
        assert_eq!((r.url.as_str(), r.tls), ("postgres://u@db/x", true));
        let r = split("postgres://u@db/x").unwrap();
        assert_eq!((r.url.as_str(), r.tls), ("postgres://u@db/x", false));
        let r = split("postgres://u@db/x?sslmode=prefer").unwrap();
        assert!(!r.tls);
        let r = split("host=db user=u sslmode=verify-ca dbname=x").unwrap();
        assert_eq!((r.url.as_str(), r.tls), ("host=db user=u dbname=x", true));
        assert!(split("postgres://u@db/x?sslmode=allow")
            .unwrap_err()
            .contains("sslmode 'allow'"));
        assert!(split("postgres://u@db/x?sslrootcert=/ca.pem")
            .unwrap_err()
            .contains("sslmode"));
    }
}
