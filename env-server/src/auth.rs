//! Who may call, and as whom: bearer tokens mapped to tenants. One `--token` is the one-tenant
//! case (tenant `default`); `--token-file` holds one `NAME TOKEN` per line and is re-read on
//! SIGHUP. Sessions belong to the tenant that created them ([`crate::service`]).

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use tonic::Status;

/// The caller's tenant: the name its token maps to ("" on a server without tokens).
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash)]
pub struct Tenant(pub Arc<str>);

impl std::fmt::Display for Tenant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_empty() { "-" } else { &self.0 })
    }
}

/// The tokens a server accepts.
#[derive(Default)]
pub struct Tokens {
    /// (tenant, expected `authorization` value `Bearer TOKEN`).
    entries: RwLock<Vec<(Tenant, String)>>,
    file: Option<PathBuf>,
}

// The tenants' names only: tokens never reach a log.
impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let entries = self.entries.read().unwrap_or_else(|p| p.into_inner());
        f.debug_struct("Tokens")
            .field("tenants", &entries.iter().map(|(t, _)| t.to_string()).collect::<Vec<_>>())
            .finish()
    }
}

impl Tokens {
    /// No tokens: every caller is the anonymous tenant.
    pub fn none() -> Self {
        Tokens::default()
    }

    /// One token, tenant `default`.
    pub fn single(token: &str) -> Self {
        let entries = vec![(Tenant("default".into()), format!("Bearer {token}"))];
        Tokens { entries: RwLock::new(entries), file: None }
    }

    /// The tenants of `path` (`NAME TOKEN` per line; blank lines and `#` comments skipped).
    pub fn from_file(path: &Path) -> Result<Self, String> {
        let tokens = Tokens { entries: RwLock::default(), file: Some(path.to_path_buf()) };
        tokens.reload()?;
        Ok(tokens)
    }

    /// Re-reads the token file (a bad file keeps the tenants loaded before); returns how many
    /// tenants it now holds.
    pub fn reload(&self) -> Result<usize, String> {
        let Some(path) = &self.file else { return Ok(self.len()) };
        let text = std::fs::read_to_string(path).map_err(|e| format!("--token-file {}: {e}", path.display()))?;
        let entries = parse(&text).map_err(|e| format!("--token-file {}: {e}", path.display()))?;
        let n = entries.len();
        *self.entries.write().unwrap_or_else(|p| p.into_inner()) = entries;
        Ok(n)
    }

    /// Number of tenants (0: no authentication).
    pub fn len(&self) -> usize {
        self.entries.read().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Whether the server accepts everyone.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether tokens come from a file (and SIGHUP reloads them).
    pub fn has_file(&self) -> bool {
        self.file.is_some()
    }

    /// The tenant of an `authorization` header value. Every token is compared, each in
    /// constant time, so the answer's timing says nothing about which or how much matched.
    pub fn check(&self, authorization: Option<&[u8]>) -> Result<Tenant, Status> {
        let entries = self.entries.read().unwrap_or_else(|p| p.into_inner());
        if entries.is_empty() {
            return Ok(Tenant::default());
        }
        let Some(given) = authorization else {
            return Err(Status::unauthenticated("missing `authorization: Bearer <token>` metadata"));
        };
        let mut found = None;
        for (tenant, expected) in entries.iter() {
            if constant_time_eq(given, expected.as_bytes()) {
                found = Some(tenant.clone());
            }
        }
        found.ok_or_else(|| Status::unauthenticated("wrong bearer token"))
    }
}

fn parse(text: &str) -> Result<Vec<(Tenant, String)>, String> {
    let mut entries: Vec<(Tenant, String)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_whitespace();
        let (Some(name), Some(token), None) = (words.next(), words.next(), words.next()) else {
            return Err(format!("line {}: expected `NAME TOKEN`", i + 1));
        };
        if token.len() < 8 {
            return Err(format!("line {}: the token of {name:?} is shorter than 8 characters", i + 1));
        }
        let bearer = format!("Bearer {token}");
        if entries.iter().any(|(t, b)| &*t.0 == name || *b == bearer) {
            return Err(format!("line {}: tenant {name:?} or its token is given twice", i + 1));
        }
        entries.push((Tenant(name.into()), bearer));
    }
    Ok(entries)
}

/// Compares two byte strings in time that depends only on their lengths, not on where they
/// first differ (a token check must not tell an attacker how much of a guess was right).
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        diff |= usize::from(a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0xff));
    }
    std::hint::black_box(diff) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_comparison_is_exact() {
        assert!(constant_time_eq(b"Bearer s3cret", b"Bearer s3cret"));
        assert!(!constant_time_eq(b"Bearer s3cret", b"Bearer s3creT"));
        assert!(!constant_time_eq(b"Bearer s3cret", b"Bearer s3cret!"));
        assert!(!constant_time_eq(b"", b"x") && constant_time_eq(b"", b""));
        // A prefix padded with what the missing bytes are compared against still differs.
        assert!(!constant_time_eq(b"ab", &[b'a', b'b', 0xff]));
    }

    #[test]
    fn token_files_map_tokens_to_tenants_and_bad_lines_are_named() {
        let entries = parse("# lab\nalice aaaaaaaa1\n\nbob   bbbbbbbb2\n").unwrap();
        assert_eq!(entries.len(), 2);
        let tokens = Tokens { entries: RwLock::new(entries), file: None };
        assert_eq!(&*tokens.check(Some(b"Bearer bbbbbbbb2")).unwrap().0, "bob");
        assert_eq!(tokens.check(Some(b"Bearer nope")).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(tokens.check(None).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert!(parse("alice\n").unwrap_err().contains("line 1"));
        assert!(parse("a aaaaaaaa1\nb short\n").unwrap_err().contains("line 2"));
        assert!(parse("a aaaaaaaa1\na cccccccc3\n").unwrap_err().contains("twice"));
        assert!(Tokens::none().check(None).unwrap().0.is_empty());
    }
}
