//! Bearer-token authentication, as a tower layer in front of every service: a request must carry
//! `authorization: Bearer <token>` with one of the configured tokens, or it is answered
//! UNAUTHENTICATED before any handler runs. The health and reflection services can stay open,
//! so probes and tools such as grpcurl need no token.
//!
//! Tokens are compared as SHA-256 digests, byte by byte without an early exit and against every
//! configured token, so the time taken tells nothing about a token's content or length.

use std::path::Path;
use std::sync::Arc;
use std::task::{Context, Poll};

use sha2::{Digest, Sha256};
use tower::{Layer, Service};

/// Services that answer without a token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenService {
    /// `grpc.health.v1.Health`.
    Health,
    /// `grpc.reflection.v1` and `v1alpha`.
    Reflection,
}

impl OpenService {
    fn path_prefixes(self) -> &'static [&'static str] {
        match self {
            OpenService::Health => &["/grpc.health.v1.Health/"],
            OpenService::Reflection => &[
                "/grpc.reflection.v1.ServerReflection/",
                "/grpc.reflection.v1alpha.ServerReflection/",
            ],
        }
    }

    /// `health`, `reflection`, comma-separated; `none` or empty for none.
    pub fn parse_list(list: &str) -> Result<Vec<OpenService>, String> {
        let mut out = Vec::new();
        for name in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            match name {
                "health" => out.push(OpenService::Health),
                "reflection" => out.push(OpenService::Reflection),
                "none" => {}
                other => {
                    return Err(format!(
                        "`{other}`: expected health, reflection or none (comma-separated)"
                    ));
                }
            }
        }
        Ok(out)
    }
}

#[derive(Clone)]
pub struct Auth {
    digests: Vec<[u8; 32]>,
    open: Vec<OpenService>,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Auth")
            .field("tokens", &self.digests.len())
            .field("open", &self.open)
            .finish()
    }
}

fn digest(token: &[u8]) -> [u8; 32] {
    Sha256::digest(token).into()
}

impl Auth {
    /// Accepts `tokens` (each non-empty, no whitespace inside); `open` services need none.
    pub fn new(tokens: &[String], open: Vec<OpenService>) -> Result<Auth, String> {
        if tokens.is_empty() {
            return Err("no tokens: expected at least one".into());
        }
        for (i, t) in tokens.iter().enumerate() {
            if t.is_empty() || !t.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(format!(
                    "token {}: expected printable ASCII without spaces",
                    i + 1
                ));
            }
        }
        Ok(Auth {
            digests: tokens.iter().map(|t| digest(t.as_bytes())).collect(),
            open,
        })
    }

    /// One token per line; blank lines and lines starting with `#` are skipped.
    pub fn from_file(path: &Path, open: Vec<OpenService>) -> Result<Auth, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("--auth-token-file {}: cannot read it: {e}", path.display()))?;
        let tokens: Vec<String> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(str::to_string)
            .collect();
        Auth::new(&tokens, open).map_err(|e| format!("--auth-token-file {}: {e}", path.display()))
    }

    fn is_open(&self, path: &str) -> bool {
        self.open
            .iter()
            .flat_map(|s| s.path_prefixes())
            .any(|p| path.starts_with(p))
    }

    /// Whether `header` (the `authorization` value) carries a configured token.
    pub fn accepts(&self, header: Option<&[u8]>) -> bool {
        // The scheme is case-insensitive (RFC 7235).
        let Some(token) = header
            .filter(|h| {
                h.get(..7)
                    .is_some_and(|p| p.eq_ignore_ascii_case(b"bearer "))
            })
            .map(|h| &h[7..])
        else {
            return false;
        };
        let given = digest(token);
        let mut any = 0u8;
        for d in &self.digests {
            let diff = d.iter().zip(&given).fold(0u8, |acc, (a, b)| acc | (a ^ b));
            any |= u8::from(diff == 0);
        }
        any == 1
    }
}

/// The layer; with no [`Auth`] it passes every request through.
#[derive(Clone, Default)]
pub struct AuthLayer(Option<Arc<Auth>>);

impl AuthLayer {
    pub fn new(auth: Option<Auth>) -> AuthLayer {
        AuthLayer(auth.map(Arc::new))
    }
}

impl<S> Layer<S> for AuthLayer {
    type Service = AuthService<S>;
    fn layer(&self, inner: S) -> AuthService<S> {
        AuthService {
            auth: self.0.clone(),
            inner,
        }
    }
}

#[derive(Clone)]
pub struct AuthService<S> {
    auth: Option<Arc<Auth>>,
    inner: S,
}

type BoxFuture<T> = std::pin::Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, B, R> Service<http::Request<B>> for AuthService<S>
where
    S: Service<http::Request<B>, Response = http::Response<R>>,
    S::Future: Send + 'static,
    R: Default + Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = BoxFuture<Result<http::Response<R>, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if let Some(auth) = &self.auth
            && !auth.is_open(req.uri().path())
            && !auth.accepts(
                req.headers()
                    .get(http::header::AUTHORIZATION)
                    .map(http::HeaderValue::as_bytes),
            )
        {
            let missing = !req.headers().contains_key(http::header::AUTHORIZATION);
            let status = tonic::Status::unauthenticated(if missing {
                "expected an `authorization: Bearer <token>` header (the server requires a token)"
            } else {
                "the bearer token is not one the server accepts"
            });
            let res = status.into_http::<R>();
            return Box::pin(async move { Ok(res) });
        }
        Box::pin(self.inner.call(req))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_matched_exactly() {
        let auth = Auth::new(&["alpha".into(), "beta-2".into()], vec![]).unwrap();
        assert!(auth.accepts(Some(b"Bearer alpha")));
        assert!(auth.accepts(Some(b"Bearer beta-2")));
        assert!(!auth.accepts(Some(b"Bearer alph")));
        assert!(!auth.accepts(Some(b"Bearer alphaa")));
        assert!(auth.accepts(Some(b"bearer alpha")));
        assert!(!auth.accepts(Some(b"Basic alpha")));
        assert!(!auth.accepts(Some(b"alpha")));
        assert!(!auth.accepts(None));
    }

    #[test]
    fn open_services_and_bad_lists() {
        let open = OpenService::parse_list("health, reflection").unwrap();
        let auth = Auth::new(&["t".into()], open).unwrap();
        assert!(auth.is_open("/grpc.health.v1.Health/Check"));
        assert!(auth.is_open("/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"));
        assert!(auth.is_open("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"));
        assert!(!auth.is_open("/wmunit.v1.WorldModel/Rollout"));
        assert!(Auth::new(&["tab\there".into()], vec![]).is_err());
        assert_eq!(OpenService::parse_list("none").unwrap(), vec![]);
        assert!(
            OpenService::parse_list("metrics")
                .unwrap_err()
                .contains("`metrics`")
        );
        assert!(Auth::new(&[], vec![]).is_err());
        assert!(
            Auth::new(&["has space".into()], vec![])
                .unwrap_err()
                .contains("token 1")
        );
    }
}
