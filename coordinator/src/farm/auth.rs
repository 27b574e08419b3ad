//! Who may do what: bearer tokens, each naming a user and a role.
//!
//! Tokens come from a tokens file (`fetalfarm serve --tokens FILE`, format in docs/FARM.md)
//! or, for one user, from the two environment variables `FETALFARM_WORKER_TOKEN` and
//! `FETALFARM_CLIENT_TOKEN`. Tokens are compared in constant time. A worker token opens the
//! worker RPCs only; a researcher's or admin's token opens the client RPCs and the web page
//! only.

use std::path::Path;
use std::sync::Arc;

use tonic::{Request, Status, service::Interceptor};

pub use fetalfarm_worker::token_from_env;

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Submits jobs, and lists, reads, watches, cancels and deletes their own.
    Researcher,
    /// Sees, cancels and deletes every job.
    Admin,
    /// Runs tasks: the worker RPCs and nothing else.
    Worker,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Self::Researcher => "researcher",
            Self::Admin => "admin",
            Self::Worker => "worker",
        }
    }
}

/// Who a client is.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Principal {
    pub user: String,
    pub role: Role,
}

/// The one user every holder of `FETALFARM_CLIENT_TOKEN` is, and the owner of the jobs
/// stored before jobs had owners.
pub const CLIENT_USER: &str = "client";
/// The user of `FETALFARM_WORKER_TOKEN`.
pub const WORKER_USER: &str = "worker";

impl Principal {
    /// Whether this client may see, cancel and delete a job owned by `owner`.
    pub fn may_see(&self, owner: &str) -> bool {
        match self.role {
            Role::Admin => true,
            Role::Researcher => owner == self.user,
            Role::Worker => false,
        }
    }
}

/// Why a request was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("missing bearer token")]
    Missing,
    #[error("wrong token")]
    Wrong,
    #[error("a worker token cannot act as a client")]
    WorkerAsClient,
    #[error("only a worker token can act as a worker")]
    ClientAsWorker,
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Shortest token accepted.
pub const MIN_TOKEN_LEN: usize = 16;

/// Refuses a token that is empty, short, or one of the examples (`change-me…`).
pub fn check_token(name: &str, token: &str) -> anyhow::Result<()> {
    if token.trim().is_empty() {
        anyhow::bail!("{name} is empty");
    }
    if token.len() < MIN_TOKEN_LEN {
        anyhow::bail!(
            "{name} is {} characters long: use at least {MIN_TOKEN_LEN} (e.g. `openssl rand -hex 16`)",
            token.len()
        );
    }
    if token.to_ascii_lowercase().starts_with("change-me") {
        anyhow::bail!("{name} is an example token (change-me…): set a secret of your own");
    }
    if token.chars().any(|c| c.is_whitespace() || c.is_control()) {
        anyhow::bail!("{name} contains white space or control characters");
    }
    Ok(())
}

/// A user name: 1 to 64 of letters, digits and `. _ @ -`.
pub fn check_user(user: &str) -> Result<(), String> {
    if user.is_empty() || user.len() > 64 {
        return Err("must be 1 to 64 characters".into());
    }
    if !user
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || "._@-".contains(c))
    {
        return Err("may hold only letters, digits and `. _ @ -`".into());
    }
    Ok(())
}

/// The tokens a coordinator accepts.
#[derive(Clone, Default)]
pub struct Tokens {
    entries: Vec<(String, Principal)>,
    /// No worker token: any caller may use the worker RPCs (loopback only).
    open_workers: bool,
    /// No client token: every client is the one client user (loopback only).
    open_clients: bool,
}

/// Tokens are never printed.
impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokens")
            .field(
                "users",
                &self
                    .entries
                    .iter()
                    .map(|(_, p)| format!("{} ({})", p.user, p.role.name()))
                    .collect::<Vec<_>>(),
            )
            .field("open_workers", &self.open_workers)
            .field("open_clients", &self.open_clients)
            .finish()
    }
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TokensFile {
    #[serde(default)]
    token: Vec<TokenEntry>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenEntry {
    user: toml::Spanned<String>,
    role: Role,
    token: toml::Spanned<String>,
}

impl Tokens {
    /// No tokens at all: everything open (a loopback coordinator).
    pub fn open() -> Self {
        Self {
            entries: Vec::new(),
            open_workers: true,
            open_clients: true,
        }
    }

    /// The single-user setting: a worker token and a client token (either may be absent,
    /// which opens that side). Each is checked; the two must differ.
    pub fn single(worker: Option<&str>, client: Option<&str>) -> anyhow::Result<Self> {
        let mut entries = Vec::new();
        if let Some(w) = worker {
            check_token("FETALFARM_WORKER_TOKEN", w)?;
            entries.push((
                w.to_string(),
                Principal {
                    user: WORKER_USER.into(),
                    role: Role::Worker,
                },
            ));
        }
        if let Some(c) = client {
            check_token("FETALFARM_CLIENT_TOKEN", c)?;
            anyhow::ensure!(
                worker.is_none_or(|w| !constant_time_eq(w.as_bytes(), c.as_bytes())),
                "FETALFARM_WORKER_TOKEN and FETALFARM_CLIENT_TOKEN are the same: a client could act as a worker; set two different secrets"
            );
            entries.push((
                c.to_string(),
                Principal {
                    user: CLIENT_USER.into(),
                    role: Role::Researcher,
                },
            ));
        }
        Ok(Self {
            entries,
            open_workers: worker.is_none(),
            open_clients: client.is_none(),
        })
    }

    /// Reads a tokens file (TOML, `[[token]]` tables of `user`, `role`, `token`).
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("tokens file {}: {e}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses a tokens file's text; errors name `origin` and the line.
    pub fn parse(text: &str, origin: &str) -> anyhow::Result<Self> {
        let f: TokensFile = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| line_of(text, s.start));
            match line {
                Some(l) => anyhow::anyhow!("{origin}:{l}: {}", e.message()),
                None => anyhow::anyhow!("{origin}: {}", e.message()),
            }
        })?;
        anyhow::ensure!(
            !f.token.is_empty(),
            "{origin}: no tokens: add a [[token]] table with user, role and token"
        );
        let mut entries: Vec<(String, Principal)> = Vec::new();
        for e in f.token {
            let at = |s: &toml::Spanned<String>| line_of(text, s.span().start);
            let user = e.user.get_ref();
            check_user(user)
                .map_err(|m| anyhow::anyhow!("{origin}:{}: user `{user}`: {m}", at(&e.user)))?;
            let l = at(&e.token);
            check_token(
                &format!("{origin}:{l}: the token of user `{user}`"),
                e.token.get_ref(),
            )?;
            if entries
                .iter()
                .any(|(t, _)| constant_time_eq(t.as_bytes(), e.token.get_ref().as_bytes()))
            {
                anyhow::bail!(
                    "{origin}:{l}: the token of user `{user}` is given twice: each token must be unique"
                );
            }
            if let Some((_, p)) = entries.iter().find(|(_, p)| p.user == *user)
                && (p.role == Role::Worker) != (e.role == Role::Worker)
            {
                anyhow::bail!(
                    "{origin}:{}: user `{user}` is both a worker and a client: give workers a user of their own",
                    at(&e.user)
                );
            }
            entries.push((
                e.token.into_inner(),
                Principal {
                    user: e.user.into_inner(),
                    role: e.role,
                },
            ));
        }
        Ok(Self {
            entries,
            open_workers: false,
            open_clients: false,
        })
    }

    /// Whether clients need a token.
    pub fn clients_need_token(&self) -> bool {
        !self.open_clients
    }

    /// Whether workers need a token.
    pub fn workers_need_token(&self) -> bool {
        !self.open_workers
    }

    /// The users and roles, for the log.
    pub fn users(&self) -> Vec<(String, Role)> {
        self.entries
            .iter()
            .map(|(_, p)| (p.user.clone(), p.role))
            .collect()
    }

    /// The principal of `token`, looked at against every token (no early exit).
    fn lookup(&self, token: &str) -> Option<&Principal> {
        let mut found = None;
        for (t, p) in &self.entries {
            if constant_time_eq(t.as_bytes(), token.as_bytes()) {
                found = Some(p);
            }
        }
        found
    }

    /// Who presents `token` to the client side (the client RPCs, the web page).
    pub fn client(&self, token: Option<&str>) -> Result<Principal, AuthError> {
        if self.open_clients {
            return Ok(Principal {
                user: CLIENT_USER.into(),
                role: Role::Researcher,
            });
        }
        let t = token.ok_or(AuthError::Missing)?;
        match self.lookup(t) {
            Some(p) if p.role == Role::Worker => Err(AuthError::WorkerAsClient),
            Some(p) => Ok(p.clone()),
            None => Err(AuthError::Wrong),
        }
    }

    /// Whether `token` opens the worker side.
    pub fn worker(&self, token: Option<&str>) -> Result<(), AuthError> {
        if self.open_workers {
            return Ok(());
        }
        let t = token.ok_or(AuthError::Missing)?;
        match self.lookup(t) {
            Some(p) if p.role == Role::Worker => Ok(()),
            Some(_) => Err(AuthError::ClientAsWorker),
            None => Err(AuthError::Wrong),
        }
    }
}

/// The 1-based line of byte `offset` in `text`.
fn line_of(text: &str, offset: usize) -> usize {
    1 + text.as_bytes()[..offset.min(text.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
}

/// Which side of the gRPC API an interceptor guards.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Worker,
    Client,
}

/// Checks `authorization: Bearer <token>` for one side; on the client side, the request
/// carries the caller's [`Principal`] on to the service.
#[derive(Clone)]
pub struct BearerAuth {
    tokens: Arc<Tokens>,
    side: Side,
}

impl BearerAuth {
    pub fn new(tokens: Arc<Tokens>, side: Side) -> Self {
        Self { tokens, side }
    }
}

impl Interceptor for BearerAuth {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        let refuse = |e: AuthError| match e {
            AuthError::Missing | AuthError::Wrong => Status::unauthenticated(e.to_string()),
            _ => Status::permission_denied(e.to_string()),
        };
        match self.side {
            Side::Worker => self.tokens.worker(got).map_err(refuse)?,
            Side::Client => {
                let p = self.tokens.client(got).map_err(refuse)?;
                req.extensions_mut().insert(p);
            }
        }
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"
# researchers
[[token]]
user = "alice"
role = "researcher"
token = "alice-0123456789abcdef"

[[token]]
user = "root"
role = "admin"
token = "root-0123456789abcdef"

[[token]]
user = "node"
role = "worker"
token = "node-0123456789abcdef"
"#;

    #[test]
    fn a_tokens_file_maps_tokens_to_users_and_roles() {
        let t = Tokens::parse(FILE, "tokens.toml").unwrap();
        let alice = t.client(Some("alice-0123456789abcdef")).unwrap();
        assert_eq!(
            (alice.user.as_str(), alice.role),
            ("alice", Role::Researcher)
        );
        assert!(alice.may_see("alice") && !alice.may_see("bob"));
        let root = t.client(Some("root-0123456789abcdef")).unwrap();
        assert!(root.role == Role::Admin && root.may_see("bob"));
        assert_eq!(
            t.client(Some("node-0123456789abcdef")),
            Err(AuthError::WorkerAsClient)
        );
        assert_eq!(t.worker(Some("node-0123456789abcdef")), Ok(()));
        assert_eq!(
            t.worker(Some("alice-0123456789abcdef")),
            Err(AuthError::ClientAsWorker)
        );
        assert_eq!(
            t.worker(Some("root-0123456789abcdef")),
            Err(AuthError::ClientAsWorker)
        );
        assert_eq!(
            t.client(Some("alice-0123456789abcdeF")),
            Err(AuthError::Wrong)
        );
        assert_eq!(t.client(None), Err(AuthError::Missing));
        assert!(!format!("{t:?}").contains("0123456789"), "{t:?}");
    }

    #[test]
    fn bad_tokens_in_the_file_are_refused_naming_the_line() {
        let bad = |find: &str, put: &str| {
            Tokens::parse(&FILE.replace(find, put), "t.toml")
                .unwrap_err()
                .to_string()
        };
        let e = bad("alice-0123456789abcdef", "short");
        assert!(
            e.starts_with("t.toml:6: the token of user `alice`") && e.contains("5 characters"),
            "{e}"
        );
        let e = bad("root-0123456789abcdef", "change-me-admin-token");
        assert!(
            e.starts_with("t.toml:11:") && e.contains("example token"),
            "{e}"
        );
        let e = bad("node-0123456789abcdef", "");
        assert!(e.starts_with("t.toml:16:") && e.contains("is empty"), "{e}");
        let e = bad("root-0123456789abcdef", "alice-0123456789abcdef");
        assert!(e.starts_with("t.toml:11:") && e.contains("twice"), "{e}");
        let e = bad("\"admin\"", "\"boss\"");
        assert!(e.starts_with("t.toml:10:") && e.contains("boss"), "{e}");
        let e = bad("user = \"root\"", "user = \"ro ot\"");
        assert!(e.starts_with("t.toml:9: user `ro ot`"), "{e}");
        let e = bad("user = \"node\"", "user = \"alice\"");
        assert!(
            e.starts_with("t.toml:14:") && e.contains("both a worker"),
            "{e}"
        );
        let e = Tokens::parse("# nothing\n", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no tokens"), "{e}");
    }

    #[test]
    fn the_single_token_variables_are_one_user() {
        let t = Tokens::single(Some("worker-secret-0123"), Some("client-secret-0123")).unwrap();
        let p = t.client(Some("client-secret-0123")).unwrap();
        assert_eq!((p.user.as_str(), p.role), (CLIENT_USER, Role::Researcher));
        assert_eq!(
            t.client(Some("worker-secret-0123")),
            Err(AuthError::WorkerAsClient)
        );
        assert_eq!(
            t.worker(Some("client-secret-0123")),
            Err(AuthError::ClientAsWorker)
        );
        assert!(Tokens::single(Some("same-secret-012345"), Some("same-secret-012345")).is_err());
        let e = Tokens::single(None, Some("change-me-client-x"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.starts_with("FETALFARM_CLIENT_TOKEN"), "{e}");
        // No client token: every client is the one client user; no worker token: open.
        let open = Tokens::single(None, None).unwrap();
        assert_eq!(open.client(None).unwrap().user, CLIENT_USER);
        assert_eq!(open.worker(None), Ok(()));
    }
}
