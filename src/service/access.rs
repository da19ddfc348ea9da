//! Who may do what: bearer tokens that carry a tenant and a scope, and the rule that a tenant sees only
//! what it made.
//!
//! With no token configured the service is open and every request acts as the unnamed tenant `""` with
//! the `admin` scope (one user, as on a workstation). With tokens configured every route but `/healthz`
//! and `/readyz` needs one:
//! - `read`: every GET; `write`: uploads, correspondences, training jobs, deleting what the tenant
//!   made; `admin`: everything, every tenant's resources, switching the default model and deleting
//!   shipped models.
//! - `/metrics` takes the metrics token when one is configured, or an admin token.
//! - A mesh, correspondence, job or trained model belongs to the tenant that made it; another tenant
//!   gets 404 for it, as if it did not exist. Shipped models are readable by every tenant.
//!
//! Tokens listed in `api_tokens` (the plain list) are admin tokens of the unnamed tenant.

use serde::Deserialize;
use sha2::{Digest, Sha256};

/// What a token allows, in increasing order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scope {
    Read,
    Write,
    Admin,
}

impl std::fmt::Display for Scope {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Scope::Read => "read",
            Scope::Write => "write",
            Scope::Admin => "admin",
        })
    }
}

/// One configured token: the token itself or its SHA-256 (hex), the tenant it acts for, its scope.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenGrant {
    #[serde(default)]
    pub token: Option<String>,
    /// Hex SHA-256 of the token, so the config file need not hold the secret itself.
    #[serde(default)]
    pub sha256: Option<String>,
    pub tenant: String,
    pub scope: Scope,
}

impl TokenGrant {
    /// Check the grant: exactly one of `token` and `sha256`, a tenant name like an id.
    pub fn check(&self) -> Result<(), String> {
        match (&self.token, &self.sha256) {
            (Some(t), None) if !t.trim().is_empty() => {}
            (None, Some(h)) if h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit()) => {}
            _ => {
                return Err(format!(
                "token of tenant '{}': give exactly one of 'token' and 'sha256' (64 hex digits)",
                self.tenant
            ))
            }
        }
        if !valid_tenant(&self.tenant) {
            return Err(format!(
                "tenant '{}': 1-64 characters of [A-Za-z0-9_.-]",
                self.tenant
            ));
        }
        Ok(())
    }

    fn digest(&self) -> [u8; 32] {
        match (&self.token, &self.sha256) {
            (Some(t), _) => Sha256::digest(t.trim().as_bytes()).into(),
            (None, Some(h)) => {
                let mut d = [0u8; 32];
                for (i, byte) in d.iter_mut().enumerate() {
                    *byte = u8::from_str_radix(&h[2 * i..2 * i + 2], 16).unwrap_or(0);
                }
                d
            }
            (None, None) => [0u8; 32],
        }
    }
}

fn valid_tenant(t: &str) -> bool {
    !t.is_empty()
        && t.len() <= 64
        && t.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
}

/// The caller of a request, as the auth layer established it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Principal {
    pub tenant: String,
    pub scope: Scope,
}

impl Principal {
    /// The caller of a service without tokens.
    pub fn open() -> Principal {
        Principal {
            tenant: String::new(),
            scope: Scope::Admin,
        }
    }

    /// Whether this caller may see a resource owned by `owner`.
    pub fn sees(&self, owner: &str) -> bool {
        self.scope == Scope::Admin || self.tenant == owner
    }

    /// Whether this caller may use or read a model owned by `owner`: shipped models and those of the
    /// operator (the unnamed tenant) are everyone's.
    pub fn sees_model(&self, owner: &str) -> bool {
        owner.is_empty() || self.sees(owner)
    }

    /// Whether this caller may change or delete a model owned by `owner`: its tenant, or an admin;
    /// the unnamed tenant's models (shipped ones among them) are changed by admins only.
    pub fn changes_model(&self, owner: &str) -> bool {
        self.scope == Scope::Admin || (!owner.is_empty() && self.tenant == owner)
    }
}

/// The configured tokens, compared by digest in constant time.
#[derive(Clone, Debug, Default)]
pub struct Tokens {
    grants: Vec<([u8; 32], Principal)>,
    metrics: Option<[u8; 32]>,
}

/// Why a request was refused.
#[derive(Debug, PartialEq, Eq)]
pub enum Refusal {
    /// No token, or an unknown one (401).
    Unauthenticated,
    /// A known token whose scope is too small (403).
    Forbidden(Scope),
}

impl Tokens {
    pub fn new(admin_tokens: &[String], grants: &[TokenGrant], metrics: Option<&str>) -> Tokens {
        let mut all: Vec<([u8; 32], Principal)> = admin_tokens
            .iter()
            .map(|t| (Sha256::digest(t.as_bytes()).into(), Principal::open()))
            .collect();
        all.extend(grants.iter().map(|g| {
            (
                g.digest(),
                Principal {
                    tenant: g.tenant.clone(),
                    scope: g.scope,
                },
            )
        }));
        Tokens {
            grants: all,
            metrics: metrics.map(|m| Sha256::digest(m.trim().as_bytes()).into()),
        }
    }

    /// Whether any token is configured (otherwise the service is open).
    pub fn enabled(&self) -> bool {
        !self.grants.is_empty()
    }

    fn find(&self, token: &str) -> Option<&Principal> {
        let d: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        // every grant is compared, so the time taken does not tell which one matched
        let mut found = None;
        for (g, p) in &self.grants {
            if constant_time_eq(g, &d) && found.is_none() {
                found = Some(p);
            }
        }
        found
    }

    /// The caller of `method path` with the `Authorization` header `authorization`, or why not.
    pub fn authorize(
        &self,
        method: &str,
        path: &str,
        authorization: Option<&str>,
    ) -> Result<Option<Principal>, Refusal> {
        if !self.enabled() || matches!(path, "/healthz" | "/readyz") {
            return Ok(None);
        }
        let token = authorization.and_then(bearer_token);
        if path == "/metrics" {
            if let (Some(t), Some(m)) = (token, &self.metrics) {
                let d: [u8; 32] = Sha256::digest(t.as_bytes()).into();
                if constant_time_eq(&d, m) {
                    return Ok(None);
                }
            }
        }
        let principal = token
            .and_then(|t| self.find(t))
            .ok_or(Refusal::Unauthenticated)?;
        let needed = needed_scope(method, path);
        if principal.scope < needed {
            return Err(Refusal::Forbidden(needed));
        }
        Ok(Some(principal.clone()))
    }
}

/// The scope a route needs (ownership is checked by the handlers).
pub fn needed_scope(method: &str, path: &str) -> Scope {
    let default_switch = path.starts_with("/v1/models/") && path.ends_with("/default");
    match method {
        _ if path == "/metrics" || default_switch => Scope::Admin,
        "GET" | "HEAD" | "OPTIONS" => Scope::Read,
        _ => Scope::Write,
    }
}

/// The token of an `Authorization` header: the `Bearer` scheme in any case (RFC 9110 11.1), then
/// whitespace, then the token.
pub fn bearer_token(header: &str) -> Option<&str> {
    let header = header.trim_start();
    let (scheme, rest) = header.split_at_checked(6)?;
    if !scheme.eq_ignore_ascii_case("bearer") || !rest.starts_with([' ', '\t']) {
        return None;
    }
    let t = rest.trim();
    (!t.is_empty()).then_some(t)
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grant(token: &str, tenant: &str, scope: Scope) -> TokenGrant {
        TokenGrant {
            token: Some(token.into()),
            sha256: None,
            tenant: tenant.into(),
            scope,
        }
    }

    #[test]
    fn the_bearer_scheme_is_case_insensitive() {
        assert_eq!(bearer_token("Bearer abc"), Some("abc"));
        assert_eq!(bearer_token("bearer abc"), Some("abc"));
        assert_eq!(bearer_token("BEARER \t abc "), Some("abc"));
        assert_eq!(bearer_token("Bearerabc"), None);
        assert_eq!(bearer_token("Basic abc"), None);
        assert_eq!(bearer_token("Bearer "), None);
        assert_eq!(bearer_token("Bé"), None);
    }

    #[test]
    fn scopes_tenants_and_the_metrics_token() {
        let hashed = TokenGrant {
            token: None,
            sha256: Some("2bb80d537b1da3e38bd30361aa855686bde0eacd7162fef6a25fe97bf527a25b".into()), // "secret"
            tenant: "b".into(),
            scope: Scope::Write,
        };
        let t = Tokens::new(
            &["root".into()],
            &[
                grant("r", "a", Scope::Read),
                grant("w", "a", Scope::Write),
                hashed,
            ],
            Some("m"),
        );
        assert_eq!(t.authorize("GET", "/healthz", None), Ok(None));
        assert_eq!(t.authorize("GET", "/readyz", None), Ok(None));
        assert_eq!(
            t.authorize("GET", "/v1/meshes", None),
            Err(Refusal::Unauthenticated)
        );
        assert_eq!(
            t.authorize("GET", "/v1/meshes", Some("Bearer nope")),
            Err(Refusal::Unauthenticated)
        );
        let a_read = t.authorize("GET", "/v1/meshes", Some("Bearer r")).unwrap();
        assert_eq!(a_read.unwrap().tenant, "a");
        assert_eq!(
            t.authorize("POST", "/v1/meshes", Some("Bearer r")),
            Err(Refusal::Forbidden(Scope::Write))
        );
        assert!(t.authorize("POST", "/v1/meshes", Some("Bearer w")).is_ok());
        assert_eq!(
            t.authorize("POST", "/v1/models/x/default", Some("Bearer w")),
            Err(Refusal::Forbidden(Scope::Admin))
        );
        let b = t
            .authorize("POST", "/v1/meshes", Some("bearer secret"))
            .unwrap();
        assert_eq!(b.unwrap().tenant, "b");
        let root = t.authorize("POST", "/v1/models/x/default", Some("Bearer root"));
        assert_eq!(root, Ok(Some(Principal::open())));
        // /metrics: the metrics token or an admin token
        assert_eq!(t.authorize("GET", "/metrics", Some("Bearer m")), Ok(None));
        assert!(t.authorize("GET", "/metrics", Some("Bearer root")).is_ok());
        assert_eq!(
            t.authorize("GET", "/metrics", Some("Bearer w")),
            Err(Refusal::Forbidden(Scope::Admin))
        );
        assert_eq!(
            t.authorize("GET", "/metrics", None),
            Err(Refusal::Unauthenticated)
        );
        // the metrics token opens nothing else
        assert_eq!(
            t.authorize("GET", "/v1/meshes", Some("Bearer m")),
            Err(Refusal::Unauthenticated)
        );
        // no tokens: open
        let open = Tokens::new(&[], &[], None);
        assert_eq!(open.authorize("DELETE", "/v1/meshes/x", None), Ok(None));
    }

    #[test]
    fn grants_are_checked() {
        assert!(grant("x", "a", Scope::Read).check().is_ok());
        assert!(grant("x", "", Scope::Read).check().is_err());
        assert!(grant("x", "../a", Scope::Read).check().is_err());
        assert!(grant(" ", "a", Scope::Read).check().is_err());
        let both = TokenGrant {
            sha256: Some("0".repeat(64)),
            ..grant("x", "a", Scope::Read)
        };
        assert!(both.check().is_err());
        let short = TokenGrant {
            token: None,
            sha256: Some("abc".into()),
            ..grant("x", "a", Scope::Read)
        };
        assert!(short.check().is_err());
    }
}
