//! The gRPC face of authentication: a tower layer before every service that reads the
//! `authorization` metadata (`Bearer <token>`), names the scope the method needs, and asks
//! the core ([`Ursa::authorize`], the same check as HTTP's). Health and reflection stay open.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

use tonic::codegen::http;

use crate::model::Scope;
use crate::service::Ursa;
use crate::service::auth::{Credential, bearer_token};

/// The scope a method needs, from its name: reading (`Get`, `List`, `Watch`) needs `read`,
/// deleting `admin`, everything else (create, upload, run, score, cancel, drive) `write`:
/// the same classes as HTTP's methods.
pub fn needed(method: &str) -> Scope {
    if ["Get", "List", "Watch"]
        .iter()
        .any(|p| method.starts_with(p))
    {
        Scope::Read
    } else if method.starts_with("Delete") {
        Scope::Admin
    } else {
        Scope::Write
    }
}

/// Services anyone may call.
fn is_open(service: &str) -> bool {
    service.starts_with("grpc.health.") || service.starts_with("grpc.reflection.")
}

#[derive(Clone)]
pub struct AuthLayer {
    pub ursa: Ursa,
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = Authenticated<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Authenticated {
            inner,
            ursa: self.ursa.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Authenticated<S> {
    inner: S,
    ursa: Ursa,
}

impl<S, B> tower::Service<http::Request<B>> for Authenticated<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        // The clone that was made ready serves this call (tower's rule for cloned services).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let ursa = self.ursa.clone();
        Box::pin(async move {
            let path = request.uri().path().trim_start_matches('/').to_string();
            let (service, method) = path.split_once('/').unwrap_or((&path, ""));
            if is_open(service) {
                return inner.call(request).await;
            }
            let bearer = request
                .headers()
                .get("authorization")
                .and_then(|v| v.to_str().ok())
                .and_then(bearer_token)
                .map(str::to_string);
            let credential = match &bearer {
                Some(token) => Credential::Bearer(token),
                None => Credential::None,
            };
            match ursa.authorize(credential, needed(method)).await {
                Ok(principal) => {
                    request.extensions_mut().insert(principal);
                    inner.call(request).await
                }
                Err(e) => Ok(super::status(e).into_http()),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_need_the_scope_of_what_they_do() {
        assert_eq!(needed("GetJob"), Scope::Read);
        assert_eq!(needed("WatchTrajectory"), Scope::Read);
        assert_eq!(needed("ListModels"), Scope::Read);
        assert_eq!(needed("CreateJob"), Scope::Write);
        assert_eq!(needed("CancelJob"), Scope::Write);
        assert_eq!(needed("Drive"), Scope::Write);
        assert_eq!(needed("Score"), Scope::Write);
        assert_eq!(needed("DeleteImageSet"), Scope::Admin);
        assert!(is_open("grpc.health.v1.Health"));
        assert!(!is_open("ursa.v1.JobService"));
    }
}
