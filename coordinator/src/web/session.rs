//! Who is asking: a bearer header, or a session cookie set by logging in with the token.
//!
//! Sessions are random 128-bit ids kept in memory (a restarted coordinator asks for the
//! token again); the cookie is `HttpOnly` and `SameSite=Strict`, and also `Secure` when the
//! page is served over TLS (a browser then never sends it in plain text). Requests that
//! change something with a cookie — logging out included — must also carry
//! `X-Requested-With: fetalfarm`, which a page on another site cannot add without the
//! browser asking first.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use rand::RngCore;

use super::App;
use super::api::ApiError;
use std::sync::Arc;

use crate::farm::auth::{AuthError, Principal, Tokens};

/// The session cookie's name.
pub const COOKIE: &str = "fetalfarm_session";
/// How long a login lasts.
pub const SESSION_TTL: Duration = Duration::from_secs(12 * 3600);
/// Most sessions kept at once (the oldest go first).
const MAX_SESSIONS: usize = 10_000;

pub struct Sessions {
    tokens: Arc<Tokens>,
    live: Mutex<HashMap<String, (Principal, Instant)>>,
    /// The page is served over TLS: cookies are `Secure`.
    secure: bool,
}

/// How a request was authenticated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Via {
    Bearer,
    Cookie,
    /// No token is set on this coordinator.
    Open,
}

fn cookie_value<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|kv| {
            let (k, v) = kv.trim().split_once('=')?;
            (k == name).then_some(v)
        })
}

impl Sessions {
    /// `secure`: the page is served over TLS, and its cookies say so.
    pub fn new(tokens: Arc<Tokens>, secure: bool) -> Self {
        Self {
            tokens,
            live: Mutex::new(HashMap::new()),
            secure,
        }
    }

    /// The `Set-Cookie` value of session `id` (empty with `max_age` 0: forget it).
    fn cookie(&self, id: &str, max_age: u64) -> String {
        let secure = if self.secure { "; Secure" } else { "" };
        format!("{COOKIE}={id}; Path=/; HttpOnly; SameSite=Strict{secure}; Max-Age={max_age}")
    }

    pub fn open(&self) -> bool {
        !self.tokens.clients_need_token()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, (Principal, Instant)>> {
        self.live.lock().expect("no panics while sessions are held")
    }

    /// The principal of a request, or why not.
    pub fn who(&self, headers: &HeaderMap) -> Result<(Principal, Via), ApiError> {
        let refuse = |e: AuthError| match e {
            AuthError::Missing | AuthError::Wrong => {
                ApiError::new(StatusCode::UNAUTHORIZED, e.to_string())
            }
            _ => ApiError::new(StatusCode::FORBIDDEN, e.to_string()),
        };
        if let Some(v) = headers.get(header::AUTHORIZATION) {
            let t = v.to_str().ok().and_then(|v| v.strip_prefix("Bearer "));
            let Some(t) = t else {
                return Err(ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "authorization: expected `Bearer <token>`",
                ));
            };
            return self
                .tokens
                .client(Some(t))
                .map(|p| (p, Via::Bearer))
                .map_err(refuse);
        }
        if self.open() {
            return self
                .tokens
                .client(None)
                .map(|p| (p, Via::Open))
                .map_err(refuse);
        }
        if let Some(id) = cookie_value(headers, COOKIE) {
            let mut g = self.lock();
            match g.get(id) {
                Some((p, t)) if t.elapsed() < SESSION_TTL => return Ok((p.clone(), Via::Cookie)),
                Some(_) => {
                    g.remove(id);
                }
                None => {}
            }
            return Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                "session expired: log in again",
            ));
        }
        Err(refuse(AuthError::Missing))
    }

    /// Like [`who`](Self::who), for requests that change something: a cookie alone is not
    /// enough without the `X-Requested-With: fetalfarm` header.
    pub fn who_for_change(&self, headers: &HeaderMap) -> Result<Principal, ApiError> {
        let (p, via) = self.who(headers)?;
        if via == Via::Cookie {
            page_header(headers)?;
        }
        Ok(p)
    }

    fn create(&self, p: Principal) -> String {
        let mut b = [0u8; 16];
        rand::rng().fill_bytes(&mut b);
        let id = hex::encode(b);
        let mut g = self.lock();
        g.retain(|_, (_, t)| t.elapsed() < SESSION_TTL);
        if g.len() >= MAX_SESSIONS
            && let Some(oldest) = g
                .iter()
                .min_by_key(|(_, (_, t))| *t)
                .map(|(k, _)| k.clone())
        {
            g.remove(&oldest);
        }
        g.insert(id.clone(), (p, Instant::now()));
        id
    }
}

/// The cross-site check of a request that changes something with a session cookie: the
/// page's `X-Requested-With: fetalfarm` header, which another site's page cannot send
/// without the browser asking first.
fn page_header(headers: &HeaderMap) -> Result<(), ApiError> {
    if headers
        .get("x-requested-with")
        .and_then(|v| v.to_str().ok())
        == Some("fetalfarm")
    {
        Ok(())
    } else {
        Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "x-requested-with: `fetalfarm` is required with a session cookie",
        ))
    }
}

#[derive(serde::Deserialize)]
pub struct Login {
    token: String,
}

/// `POST /api/login` `{"token": "…"}`: checks the token, sets the session cookie.
pub async fn login(State(app): State<App>, body: Option<Json<Login>>) -> Response {
    let Some(Json(l)) = body else {
        return ApiError::new(
            StatusCode::BAD_REQUEST,
            "token: expected a JSON body {\"token\": \"…\"}",
        )
        .into_response();
    };
    if l.token.len() > 4096 {
        return ApiError::new(StatusCode::BAD_REQUEST, "token: too long").into_response();
    }
    let s = &app.sessions;
    let p = match s.tokens.client(Some(&l.token)) {
        Ok(p) => p,
        Err(e @ (AuthError::Missing | AuthError::Wrong)) => {
            return ApiError::new(StatusCode::UNAUTHORIZED, e.to_string()).into_response();
        }
        Err(e) => return ApiError::new(StatusCode::FORBIDDEN, e.to_string()).into_response(),
    };
    let id = s.create(p.clone());
    let cookie = s.cookie(&id, SESSION_TTL.as_secs());
    let mut r = Json(p).into_response();
    if let Ok(v) = HeaderValue::from_str(&cookie) {
        r.headers_mut().insert(header::SET_COOKIE, v);
    }
    r
}

/// `POST /api/logout`: forgets the session. With a session cookie it takes the page's
/// header as every other change does: another site must not log a user out.
pub async fn logout(State(app): State<App>, headers: HeaderMap) -> Response {
    if let Some(id) = cookie_value(&headers, COOKIE) {
        if let Err(e) = page_header(&headers) {
            return e.into_response();
        }
        app.sessions.lock().remove(id);
    }
    let mut r = StatusCode::NO_CONTENT.into_response();
    if let Ok(v) = HeaderValue::from_str(&app.sessions.cookie("", 0)) {
        r.headers_mut().insert(header::SET_COOKIE, v);
    }
    r
}

#[derive(serde::Serialize)]
struct WhoAmI {
    user: String,
    role: crate::farm::auth::Role,
    /// Whether this coordinator asks for a token at all.
    token_required: bool,
}

/// `GET /api/whoami`.
pub async fn whoami(State(app): State<App>, headers: HeaderMap) -> Result<Response, ApiError> {
    let (p, _) = app.sessions.who(&headers)?;
    Ok(Json(WhoAmI {
        user: p.user,
        role: p.role,
        token_required: !app.sessions.open(),
    })
    .into_response())
}
