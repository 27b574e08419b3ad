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

/// Adds the bearer token to outgoing requests.
#[derive(Clone)]
pub struct AddToken {
    header: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

impl AddToken {
    pub fn new(token: Option<&str>) -> Result<Self, String> {
        let header = match token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| "the token has characters a header cannot carry".to_string())?,
            ),
            None => None,
        };
        Ok(Self { header })
    }
}

impl Interceptor for AddToken {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(h) = &self.header {
            req.metadata_mut().insert("authorization", h.clone());
        }
        Ok(req)
    }
}

/// A token from the environment variable `var`, or from the file named by `var_FILE`.
pub fn token_from_env(var: &str) -> Result<Option<String>, String> {
    if let Ok(t) = std::env::var(var)
        && !t.trim().is_empty()
    {
        return Ok(Some(t.trim().to_string()));
    }
    let file_var = format!("{var}_FILE");
    if let Ok(path) = std::env::var(&file_var) {
        let t = std::fs::read_to_string(&path).map_err(|e| format!("{file_var}={path}: {e}"))?;
        let t = t.trim();
        if t.is_empty() {
            return Err(format!("{file_var}={path}: the file is empty"));
        }
        return Ok(Some(t.to_string()));
    }
    Ok(None)
}
