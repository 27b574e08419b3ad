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

pub use fetalfarm_worker::{check_private_file, token_from_env};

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
    /// The one owner whose jobs this client may see, or `None` for every owner (an admin).
    /// A worker sees no job: its own name matches no owner of a client's job.
    pub fn sees_only(&self) -> Option<&str> {
        match self.role {
            Role::Admin => None,
            Role::Researcher | Role::Worker => Some(&self.user),
        }
    }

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

/// Fewest bits a token must carry by [`token_bits`]. 32 random hex characters
/// (`openssl rand -hex 16`, about 108 bits by the estimate, never below 64 in 300 000 draws)
/// and `deploy/make-tokens.sh`'s 64 pass; a word, a keyboard row or a run does not.
pub const MIN_TOKEN_BITS: f64 = 64.0;

/// An estimate of the bits of guessing a token takes, from the token alone: the Shannon
/// entropy of its own characters (how often each occurs: one character repeated carries
/// nothing, two alternating one bit each) times the characters that add to it — not the
/// same as the one before, and not continuing a run of steps of one (`abc`, `321`). It
/// cannot know whether a token was drawn at random, so it errs low for short ones: 16
/// random letters and digits score about 60, 22 random base64 characters about 90.
pub fn token_bits(token: &str) -> f64 {
    let chars: Vec<u32> = token.chars().map(u32::from).collect();
    let n = chars.len() as f64;
    let mut counts = std::collections::HashMap::<u32, usize>::new();
    for &c in &chars {
        *counts.entry(c).or_default() += 1;
    }
    let per_char: f64 = counts
        .values()
        .map(|&k| {
            let p = k as f64 / n;
            -p * p.log2()
        })
        .sum();
    let step = |i: usize| i64::from(chars[i]) - i64::from(chars[i - 1]);
    let adding = (0..chars.len())
        .filter(|&i| {
            let repeat = i >= 1 && step(i) == 0;
            let run = i >= 2 && step(i).abs() == 1 && step(i) == step(i - 1);
            !repeat && !run
        })
        .count();
    per_char * adding as f64
}

/// Refuses a token that is empty, short, one of the examples (`change-me…`), holding white
/// space, or too predictable ([`token_bits`] below [`MIN_TOKEN_BITS`]). `name` says which
/// token (a variable, or a user in a tokens file); the token itself is never in the
/// message.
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
    let bits = token_bits(token);
    if bits < MIN_TOKEN_BITS {
        anyhow::bail!(
            "{name} is too easy to guess: about {bits:.0} bits by the estimate (repeated characters and runs such as `aaaa` or `1234` count for nothing), at least {MIN_TOKEN_BITS:.0} are needed; make one with `deploy/make-tokens.sh token` or `openssl rand -hex 16`"
        );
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

    /// Reads a tokens file (TOML, `[[token]]` tables of `user`, `role`, `token`), which
    /// only its owner may read ([`check_private_file`]: refused otherwise, saying `chmod 600`).
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        check_private_file("tokens file", path)?;
        // An operator's file, still read with a cap (a tokens file of 1 MiB holds ~5000).
        let text = fetalfarm_shared::files::read_text(path, 1 << 20)
            .map_err(|e| anyhow::anyhow!("tokens file: {e}"))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses a tokens file's text; errors name `origin` and the line.
    pub fn parse(text: &str, origin: &str) -> anyhow::Result<Self> {
        let f: TokensFile = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| line_of(text, s.start));
            let msg = without_values(e.message());
            match line {
                Some(l) => anyhow::anyhow!("{origin}:{l}: {msg}"),
                None => anyhow::anyhow!("{origin}: {msg}"),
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
            check_user(user).map_err(|m| {
                anyhow::anyhow!("{origin}:{}: user {}: {m}", at(&e.user), shown_user(user))
            })?;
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

/// A refused user name as its message shows it: in full, unless it holds what a quoting
/// mistake swallows (a quote, `=`, a line end: the fields after it, a token among them) or
/// is longer than a name.
fn shown_user(user: &str) -> String {
    let n = user.chars().count();
    if n <= 64 && !user.chars().any(|c| "\"'=\\".contains(c) || c.is_control()) {
        format!("`{user}`")
    } else {
        format!(
            "of {n} characters (not shown: it may hold the fields after it, a token among them)"
        )
    }
}

/// A TOML error's message without the values it quotes: a misplaced token (`token = "…"`
/// outside a `[[token]]` table, a number for a token, a token given as the role) would be
/// quoted in full by the parser. Every `"…"` or `` `…` `` becomes `"…"` unless it is one of
/// the file's own words (its keys and roles).
fn without_values(msg: &str) -> String {
    const WORDS: [&str; 6] = ["token", "user", "role", "researcher", "admin", "worker"];
    let mut out = String::with_capacity(msg.len());
    let mut rest = msg;
    while let Some(open) = rest.find(['"', '`']) {
        let q = rest[open..].chars().next().expect("found");
        out.push_str(&rest[..=open]);
        let after = &rest[open + 1..];
        // A quoted value may hold escaped quotes (`\"`): up to the last unescaped one.
        let mut end = None;
        let mut escaped = false;
        for (i, c) in after.char_indices() {
            match c {
                '\\' if !escaped => escaped = true,
                c if c == q && !escaped => {
                    end = Some(i);
                    break;
                }
                _ => escaped = false,
            }
        }
        let Some(end) = end else {
            // No closing quote: the rest is cut.
            out.push('…');
            return out;
        };
        let quoted = &after[..end];
        out.push_str(if WORDS.contains(&quoted) {
            quoted
        } else {
            "…"
        });
        out.push(q);
        rest = &after[end + 1..];
    }
    out.push_str(rest);
    out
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
token = "alice-80b5157f5882b91e5347"

[[token]]
user = "root"
role = "admin"
token = "root-5d3f213c02f6d100ba46"

[[token]]
user = "node"
role = "worker"
token = "node-1176efcf4d283f605d8e"
"#;

    #[test]
    fn a_tokens_file_maps_tokens_to_users_and_roles() {
        let t = Tokens::parse(FILE, "tokens.toml").unwrap();
        let alice = t.client(Some("alice-80b5157f5882b91e5347")).unwrap();
        assert_eq!(
            (alice.user.as_str(), alice.role),
            ("alice", Role::Researcher)
        );
        assert!(alice.may_see("alice") && !alice.may_see("bob"));
        let root = t.client(Some("root-5d3f213c02f6d100ba46")).unwrap();
        assert!(root.role == Role::Admin && root.may_see("bob"));
        assert_eq!(
            t.client(Some("node-1176efcf4d283f605d8e")),
            Err(AuthError::WorkerAsClient)
        );
        assert_eq!(t.worker(Some("node-1176efcf4d283f605d8e")), Ok(()));
        assert_eq!(
            t.worker(Some("alice-80b5157f5882b91e5347")),
            Err(AuthError::ClientAsWorker)
        );
        assert_eq!(
            t.worker(Some("root-5d3f213c02f6d100ba46")),
            Err(AuthError::ClientAsWorker)
        );
        assert_eq!(
            t.client(Some("alice-80b5157f5882b91e534F")),
            Err(AuthError::Wrong)
        );
        assert_eq!(t.client(None), Err(AuthError::Missing));
        assert!(!format!("{t:?}").contains("80b5157f"), "{t:?}");
    }

    #[test]
    fn bad_tokens_in_the_file_are_refused_naming_the_line() {
        let bad = |find: &str, put: &str| {
            Tokens::parse(&FILE.replace(find, put), "t.toml")
                .unwrap_err()
                .to_string()
        };
        let e = bad("alice-80b5157f5882b91e5347", "short");
        assert!(
            e.starts_with("t.toml:6: the token of user `alice`") && e.contains("5 characters"),
            "{e}"
        );
        let e = bad("root-5d3f213c02f6d100ba46", "change-me-admin-token");
        assert!(
            e.starts_with("t.toml:11:") && e.contains("example token"),
            "{e}"
        );
        let e = bad("node-1176efcf4d283f605d8e", "");
        assert!(e.starts_with("t.toml:16:") && e.contains("is empty"), "{e}");
        let e = bad("root-5d3f213c02f6d100ba46", "alice-80b5157f5882b91e5347");
        assert!(e.starts_with("t.toml:11:") && e.contains("twice"), "{e}");
        let e = bad("\"admin\"", "\"boss\"");
        // The role refused by its line and the roles there are, not quoted: it may be a
        // token in the wrong field.
        assert!(
            e.starts_with("t.toml:10:")
                && e.contains("expected one of `researcher`, `admin`, `worker`")
                && !e.contains("boss"),
            "{e}"
        );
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
        let t = Tokens::single(
            Some("worker-secret-221806c9a0b9e56c88e7"),
            Some("client-secret-f172c3b8d11cccdbe930"),
        )
        .unwrap();
        let p = t
            .client(Some("client-secret-f172c3b8d11cccdbe930"))
            .unwrap();
        assert_eq!((p.user.as_str(), p.role), (CLIENT_USER, Role::Researcher));
        assert_eq!(
            t.client(Some("worker-secret-221806c9a0b9e56c88e7")),
            Err(AuthError::WorkerAsClient)
        );
        assert_eq!(
            t.worker(Some("client-secret-f172c3b8d11cccdbe930")),
            Err(AuthError::ClientAsWorker)
        );
        assert!(
            Tokens::single(
                Some("same-secret-cd81b489a4d330c537ab"),
                Some("same-secret-cd81b489a4d330c537ab")
            )
            .is_err()
        );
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

    #[test]
    fn predictable_tokens_are_refused_naming_the_user_never_the_token() {
        for weak in [
            "abababababababababab",
            "0123456789abcdefghij",
            "passwordpassword",
            "qwertyuiopasdfgh",
        ] {
            let e = Tokens::parse(&FILE.replace("alice-80b5157f5882b91e5347", weak), "t.toml")
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("t.toml:6: the token of user `alice` is too easy to guess")
                    && e.contains("at least 64"),
                "{e}"
            );
            assert!(!e.contains(weak), "the token is echoed: {e}");
            let e = Tokens::single(Some(weak), None).err().unwrap().to_string();
            assert!(e.starts_with("FETALFARM_WORKER_TOKEN is too easy"), "{e}");
        }
        assert_eq!(token_bits("aaaaaaaaaaaaaaaa"), 0.0);
        assert_eq!(token_bits(""), 0.0);
        // Random hex as make-tokens.sh and `openssl rand -hex 16` make it always passes: 2000
        // draws of a fixed sequence (SplitMix64), 32 and 64 characters.
        let mut x = 0x9e37_79b9_7f4a_7c15_u64;
        let mut next = || {
            x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        };
        let mut lowest = f64::INFINITY;
        for _ in 0..2000 {
            let hex32 = format!("{:016x}{:016x}", next(), next());
            let hex64 = format!("{hex32}{:016x}{:016x}", next(), next());
            lowest = lowest.min(token_bits(&hex32));
            check_token("T", &hex32).unwrap();
            check_token("T", &hex64).unwrap();
        }
        assert!(lowest > MIN_TOKEN_BITS + 4.0, "{lowest}");
    }

    #[cfg(unix)]
    #[test]
    fn a_tokens_file_others_may_read_is_refused_naming_it_and_the_fix() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokens.toml");
        std::fs::write(&path, FILE).unwrap();
        for mode in [0o644, 0o640, 0o604, 0o660] {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = Tokens::from_file(&path).unwrap_err().to_string();
            let shown = path.display().to_string();
            assert!(
                e.contains(&shown)
                    && e.contains(&format!("mode {mode:03o}"))
                    && e.contains(&format!("chmod 600 {shown}")),
                "{e}"
            );
        }
        for mode in [0o600, 0o400] {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
            let t = Tokens::from_file(&path).unwrap();
            assert_eq!(t.users().len(), 3);
        }
    }
}
