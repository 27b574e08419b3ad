//! Bearer tokens: one for workers, one for clients. Compared in constant time.

use tonic::{Request, Status, service::Interceptor};

/// Checks `authorization: Bearer <token>` when a token is set.
#[derive(Clone)]
pub struct BearerAuth {
    token: Option<String>,
}

impl BearerAuth {
    pub fn new(token: Option<String>) -> Self {
        Self { token }
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Interceptor for BearerAuth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(want) = &self.token else {
            return Ok(req);
        };
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match got {
            Some(t) if constant_time_eq(t.as_bytes(), want.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("wrong token")),
            None => Err(Status::unauthenticated("missing bearer token")),
        }
    }
}

pub use fetalfarm_worker::token_from_env;

/// What a client may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Submits jobs and sees and cancels their own.
    Researcher,
    /// Sees and cancels every job.
    Admin,
}

/// Who a client is.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Principal {
    pub user: String,
    pub role: Role,
}

/// The one user every holder of the client token is (there is one client token).
pub const CLIENT_USER: &str = "client";

impl Principal {
    /// Whether this client may see (and cancel) a job owned by `owner` (`None`: a job
    /// stored without an owner, which every client sees).
    pub fn may_see(&self, owner: Option<&str>) -> bool {
        match owner {
            None => true,
            Some(o) => self.role == Role::Admin || o == self.user,
        }
    }
}

/// Why a client was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("missing bearer token")]
    Missing,
    #[error("wrong token")]
    Wrong,
}

/// Who presents `token` to a coordinator whose client token is `client_token`: the same
/// rule as the gRPC client API. With no client token set (a loopback coordinator), every
/// client is the one client user.
pub fn client_principal(
    client_token: Option<&str>,
    token: Option<&str>,
) -> Result<Principal, AuthError> {
    let one = || Principal {
        user: CLIENT_USER.to_string(),
        role: Role::Researcher,
    };
    let Some(want) = client_token else {
        return Ok(one());
    };
    match token {
        None => Err(AuthError::Missing),
        Some(t) if constant_time_eq(t.as_bytes(), want.as_bytes()) => Ok(one()),
        Some(_) => Err(AuthError::Wrong),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_client_token_names_the_client_user() {
        let p = client_principal(Some("s3cret-token"), Some("s3cret-token")).unwrap();
        assert_eq!(p.user, CLIENT_USER);
        assert_eq!(
            client_principal(Some("s3cret-token"), Some("s3cret-tokeN")),
            Err(AuthError::Wrong)
        );
        assert_eq!(
            client_principal(Some("s3cret-token"), None),
            Err(AuthError::Missing)
        );
        assert!(client_principal(None, None).is_ok());
        assert!(p.may_see(None) && p.may_see(Some(CLIENT_USER)) && !p.may_see(Some("other")));
    }
}
