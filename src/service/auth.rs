//! Who may do what: API tokens with scopes, checked here once for both faces.
//!
//! A token reads `ursa_<id>_<secret>`: the id finds the row (so the lookup does not depend on
//! the secret), and the SHA-256 of the secret is compared in constant time with the stored
//! one (`subtle`). The secret is 32 random bytes from the operating system's generator
//! (through `rand`'s thread generator, a CSPRNG), so a plain hash is the right store: there is
//! nothing to brute-force that a slow password hash would protect. The database keeps the
//! hash only; the token is shown once, when it is made.
//!
//! The dashboard keeps the token in an `HttpOnly`, `SameSite=Strict` cookie after its login
//! form. A write authenticated by that cookie must also carry the cookie's CSRF token
//! ([`csrf_token`], sent by the pages' script as `x-csrf-token`): a page of another site can
//! make a browser send the cookie (were SameSite to fail) but cannot read the CSRF cookie.

use rand::Rng;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::{Ursa, UrsaError, resource_name};
use crate::model::{ApiToken, Scope, now_rfc3339};

/// The start of every token, so that scanners of leaked secrets can find them.
pub const TOKEN_PREFIX: &str = "ursa_";

/// When requests need a token.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AuthPolicy {
    /// When at least one token exists (listeners on loopback only: a newcomer's `make run`).
    #[default]
    WhenTokensExist,
    /// Always (a listener off loopback): with no token, nobody gets in.
    Always,
    /// Never (`--insecure-no-auth`).
    Off,
}

/// What a request presents.
#[derive(Debug, Clone, Copy)]
pub enum Credential<'a> {
    None,
    /// `Authorization: Bearer` (HTTP) or `authorization` metadata (gRPC).
    Bearer(&'a str),
    /// The dashboard's session cookie, with the CSRF token the request carried.
    Cookie {
        token: &'a str,
        csrf: Option<&'a str>,
    },
}

/// Who is asking: a token, or anyone (no authentication in force).
#[derive(Debug, Clone, PartialEq)]
pub struct Principal {
    pub token: Option<ApiToken>,
}

/// A token just made: the only time its secret is seen.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct NewToken {
    /// Keep it: only its hash is stored.
    pub token: String,
    #[serde(flatten)]
    pub info: ApiToken,
}

/// The body of `POST /v1/tokens`.
#[derive(Debug, Clone, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewTokenRequest {
    /// Who holds it (`cell-3`, `dashboard-anna`).
    pub name: String,
    pub scope: Scope,
}

fn sha256_hex(text: &str) -> String {
    hex::encode(Sha256::digest(text.as_bytes()))
}

/// The token of an `authorization` value (`Bearer <token>`, the scheme in any case): the
/// one reading of HTTP's header and gRPC's metadata.
pub fn bearer_token(authorization: &str) -> Option<&str> {
    let (scheme, token) = authorization.trim().split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// The CSRF token that goes with a session cookie holding `token`: derived from it, so the
/// server keeps no state, and unguessable without it.
pub fn csrf_token(token: &str) -> String {
    sha256_hex(&format!("ursa-csrf\0{token}"))[..32].to_string()
}

fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && bool::from(a.as_bytes().ct_eq(b.as_bytes()))
}

/// `(id, secret)` of a token's text.
fn parts(token: &str) -> Option<(&str, &str)> {
    let rest = token.trim().strip_prefix(TOKEN_PREFIX)?;
    let (id, secret) = rest.split_once('_')?;
    (!id.is_empty() && !secret.is_empty()).then_some((id, secret))
}

impl Ursa {
    /// Whether a request presenting `credential` may do what needs `needed`.
    pub async fn authorize(
        &self,
        credential: Credential<'_>,
        needed: Scope,
    ) -> Result<Principal, UrsaError> {
        if self.auth == AuthPolicy::Off {
            return Ok(Principal { token: None });
        }
        let (text, csrf) = match credential {
            Credential::None => {
                return self
                    .open_or(UrsaError::Unauthenticated(format!(
                        "this needs a token with scope {} (HTTP: Authorization: Bearer <token>; \
                     gRPC: authorization metadata; `ursa tokens create` makes one)",
                        needed.as_str()
                    )))
                    .await;
            }
            Credential::Bearer(text) => (text, None),
            Credential::Cookie { token, csrf } => (token, Some(csrf)),
        };
        // A presented token is looked up first: a valid one costs one read, not two.
        let found = match parts(text) {
            Some((id, secret)) => self
                .store
                .get_token(id)
                .await?
                .filter(|(_, stored)| same(&sha256_hex(secret), stored)),
            None => None,
        };
        let Some((token, _)) = found else {
            return self
                .open_or(UrsaError::Unauthenticated(
                    "the token is not valid (unknown, revoked or mistyped)".into(),
                ))
                .await;
        };
        if token.scope < needed {
            return Err(UrsaError::PermissionDenied(format!(
                "this needs scope {}; token '{}' has scope {}",
                needed.as_str(),
                token.name,
                token.scope.as_str()
            )));
        }
        // A write through the session cookie must prove it comes from ursa's own page.
        if let Some(csrf) = csrf
            && needed > Scope::Read
            && !csrf.is_some_and(|c| same(c, &csrf_token(text)))
        {
            return Err(UrsaError::PermissionDenied(
                "a form's write needs its CSRF token (x-csrf-token): reload the page".into(),
            ));
        }
        Ok(Principal { token: Some(token) })
    }

    /// Anyone, when no authentication is in force (loopback, no token yet); else `refusal`.
    async fn open_or(&self, refusal: UrsaError) -> Result<Principal, UrsaError> {
        match self.auth {
            AuthPolicy::Off => Ok(Principal { token: None }),
            AuthPolicy::WhenTokensExist if !self.store.has_tokens().await? => {
                Ok(Principal { token: None })
            }
            AuthPolicy::WhenTokensExist | AuthPolicy::Always => Err(refusal),
        }
    }

    /// Makes a token; answers it once, with its secret.
    pub async fn create_token(&self, request: NewTokenRequest) -> Result<NewToken, UrsaError> {
        let name = resource_name(Some(request.name.trim().to_string()), "")?;
        // The thread's generator is not Send: drawn before any await.
        let (id, secret) = {
            let mut rng = rand::rng();
            (
                hex::encode(rng.random::<[u8; 6]>()),
                hex::encode(rng.random::<[u8; 32]>()),
            )
        };
        let info = ApiToken {
            id: id.clone(),
            name,
            scope: request.scope,
            created_at: now_rfc3339(),
        };
        self.store.insert_token(&info, &sha256_hex(&secret)).await?;
        tracing::info!(token = %info.id, name = %info.name, scope = info.scope.as_str(), "token created");
        Ok(NewToken {
            token: format!("{TOKEN_PREFIX}{id}_{secret}"),
            info,
        })
    }

    pub async fn list_tokens(&self) -> Result<Vec<ApiToken>, UrsaError> {
        Ok(self.store.list_tokens().await?)
    }

    /// Revokes a token: requests presenting it fail from now on.
    pub async fn revoke_token(&self, id: &str) -> Result<(), UrsaError> {
        if self.store.delete_token(id).await? {
            tracing::info!(token = %id, "token revoked");
            Ok(())
        } else {
            Err(UrsaError::not_found("token", id))
        }
    }

    /// The policy in force.
    pub fn auth_policy(&self) -> AuthPolicy {
        self.auth
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_split_into_id_and_secret() {
        assert_eq!(parts("ursa_ab12_ffee"), Some(("ab12", "ffee")));
        assert_eq!(parts(" ursa_ab12_ffee\n"), Some(("ab12", "ffee")));
        for bad in [
            "",
            "ursa_",
            "ursa__x",
            "ursa_ab12_",
            "token_ab12_ff",
            "ab12_ff",
        ] {
            assert_eq!(parts(bad), None, "{bad}");
        }
    }

    #[test]
    fn the_csrf_token_depends_on_the_session() {
        assert_ne!(csrf_token("ursa_a_b"), csrf_token("ursa_a_c"));
        assert_eq!(csrf_token("ursa_a_b").len(), 32);
        assert!(same("abc", "abc") && !same("abc", "abd") && !same("abc", "ab"));
    }
}
