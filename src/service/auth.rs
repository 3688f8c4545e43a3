//! Access control: bearer tokens with roles, on gRPC and HTTP alike.
//!
//! | role | may |
//! | --- | --- |
//! | `worker` | open sessions and stream rollouts, fetch and watch policies, act, read runs |
//! | `labeler` | lease and submit labels, read the queue, read runs and policies |
//! | `admin` | everything, including creating runs |
//!
//! Tokens come from the config file (`tokens = ["admin:…", "worker:…"]`), a tokens file
//! (`--tokens-file`, one entry a line) or the environment (`APPRENTICE_TOKENS="admin:…,worker:…"`),
//! never from the command line, where other users of the machine could read them. A role may
//! have several tokens (one per worker pool, an old and a new one while clients move over). An
//! entry is the token itself (`role:TOKEN`) or its SHA-256 in hex (`role:sha256:HEX`), so that
//! a config file or a Secret need hold no usable token. Only the digests are kept: a presented
//! token is hashed and compared with every configured digest in constant time (`subtle`), and
//! none is ever logged. The set is one shared handle ([`Tokens::replace`]): a reload (SIGHUP, a
//! changed tokens file) takes effect at the next call, so a removed token stops working at
//! once. With no token configured the server is open, and says so at start. Health checks,
//! reflection, `/healthz` and `/metrics` need no token.

use std::fmt;
use std::sync::{Arc, RwLock};

use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::domain::ApiError;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Worker,
    Labeler,
    Admin,
}

/// What a call needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Permission {
    /// Read runs and policies.
    Read,
    /// Stream rollouts, act.
    Rollout,
    /// Lease and submit labels, read the queue.
    Label,
    /// Create and change runs.
    Administer,
}

impl Role {
    pub fn allows(self, permission: Permission) -> bool {
        matches!(
            (self, permission),
            (Role::Admin, _)
                | (_, Permission::Read)
                | (Role::Worker, Permission::Rollout)
                | (Role::Labeler, Permission::Label)
        )
    }

    fn parse(text: &str) -> Option<Role> {
        match text {
            "worker" => Some(Role::Worker),
            "labeler" => Some(Role::Labeler),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Role::Worker => "worker",
            Role::Labeler => "labeler",
            Role::Admin => "admin",
        }
    }
}

/// Tokens made by [`Tokens::generate`], one per role.
pub struct Generated {
    pub admin: String,
    pub worker: String,
    pub labeler: String,
}

/// The SHA-256 of a token: all that is kept of it.
type TokenDigest = [u8; 32];

/// A set of tokens as the checks read it: replaced whole, never changed in place.
type Entries = Arc<[(TokenDigest, Role)]>;

fn digest(token: &[u8]) -> TokenDigest {
    Sha256::digest(token).into()
}

/// The configured tokens, as one handle that every clone shares: [`Tokens::replace`] changes
/// the set for all of them. `Debug` shows the roles only.
#[derive(Clone, Default)]
pub struct Tokens {
    entries: Arc<RwLock<Entries>>,
}

impl fmt::Debug for Tokens {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let entries = self.snapshot();
        let roles: Vec<&str> = entries.iter().map(|(_, r)| r.as_str()).collect();
        write!(f, "Tokens({} configured: {roles:?})", entries.len())
    }
}

/// Why a `role:token` entry is refused ([`Tokens::parse`]); `entry` is its index in the list.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TokenError {
    /// No `:` between the role and the token.
    #[error("token {entry}: write it as role:token (role is worker, labeler or admin)")]
    Format { entry: usize },
    /// The role is none of worker, labeler and admin.
    #[error("token {entry}: role {role:?} is not worker, labeler or admin")]
    Role { entry: usize, role: String },
    /// The token is shorter than 16 characters.
    #[error("token {entry} ({}): use at least 16 characters", role.as_str())]
    TooShort { entry: usize, role: Role },
    /// `role:sha256:…` whose digest is not 64 hex digits.
    #[error("token {entry} ({}): write a hashed token as sha256: and the 64 hex digits of its SHA-256", role.as_str())]
    Digest { entry: usize, role: Role },
}

impl Tokens {
    /// Parses `role:token` and `role:sha256:HEX` entries. Tokens must be at least 16
    /// characters; a hashed one is the SHA-256 of the token as 64 hex digits (`printf %s TOKEN
    /// | sha256sum`).
    pub fn parse<'a>(entries: impl IntoIterator<Item = &'a str>) -> Result<Tokens, TokenError> {
        let mut parsed = Vec::new();
        for (entry, text) in entries.into_iter().enumerate() {
            let text = text.trim();
            if text.is_empty() {
                continue;
            }
            let Some((role, token)) = text.split_once(':') else {
                return Err(TokenError::Format { entry });
            };
            let role = Role::parse(role.trim()).ok_or_else(|| TokenError::Role {
                entry,
                role: role.to_string(),
            })?;
            let token = token.trim();
            let digest = match token.strip_prefix("sha256:") {
                Some(hex_digest) => {
                    let mut digest = [0u8; 32];
                    hex::decode_to_slice(hex_digest, &mut digest)
                        .map_err(|_| TokenError::Digest { entry, role })?;
                    digest
                }
                None if token.len() < 16 => return Err(TokenError::TooShort { entry, role }),
                None => self::digest(token.as_bytes()),
            };
            parsed.push((digest, role));
        }
        Ok(Tokens::of(parsed))
    }

    fn of(entries: Vec<(TokenDigest, Role)>) -> Tokens {
        Tokens {
            entries: Arc::new(RwLock::new(entries.into())),
        }
    }

    /// The entries as they are now; a reload replaces the set, never changes this one.
    fn snapshot(&self) -> Entries {
        // A panic while the lock is held cannot leave a half-written set: the set is replaced
        // whole, so a poisoned lock still holds a whole one.
        self.entries
            .read()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .clone()
    }

    /// Puts `other`'s entries in place of these, for every clone of this handle: calls from
    /// now on are checked against the new set (a reload of the tokens).
    pub fn replace(&self, other: &Tokens) {
        let entries = other.snapshot();
        *self
            .entries
            .write()
            .unwrap_or_else(|poisoned| poisoned.into_inner()) = entries;
    }

    /// The entries of every set in `sets`, in one new set.
    pub fn union<'a>(sets: impl IntoIterator<Item = &'a Tokens>) -> Tokens {
        Tokens::of(
            sets.into_iter()
                .flat_map(|set| set.snapshot().to_vec())
                .collect(),
        )
    }

    /// How many entries the set holds.
    pub fn len(&self) -> usize {
        self.snapshot().len()
    }

    /// Fresh random tokens, one per role, for a server and its clients in one process (the
    /// demo, the benchmark).
    pub fn generate() -> (Tokens, Generated) {
        let fresh = || uuid::Uuid::new_v4().simple().to_string();
        let generated = Generated {
            admin: fresh(),
            worker: fresh(),
            labeler: fresh(),
        };
        let tokens = Tokens::of(vec![
            (digest(generated.admin.as_bytes()), Role::Admin),
            (digest(generated.worker.as_bytes()), Role::Worker),
            (digest(generated.labeler.as_bytes()), Role::Labeler),
        ]);
        (tokens, generated)
    }

    pub fn is_empty(&self) -> bool {
        self.snapshot().is_empty()
    }

    /// Checks an `authorization` header value against what the call needs.
    pub fn authorize(&self, header: Option<&str>, needed: Permission) -> Result<(), ApiError> {
        self.role(header, needed).map(|_| ())
    }

    /// The role of the token in `header`, if it allows `needed`. With no token configured the
    /// server is open and every caller is an admin.
    pub fn role(&self, header: Option<&str>, needed: Permission) -> Result<Role, ApiError> {
        let entries = self.snapshot();
        if entries.is_empty() {
            return Ok(Role::Admin);
        }
        let presented = header
            .and_then(|h| {
                h.strip_prefix("Bearer ")
                    .or_else(|| h.strip_prefix("bearer "))
            })
            .ok_or(ApiError::Unauthenticated)?
            .trim()
            .as_bytes();
        let presented = digest(presented);
        // Every entry is compared, so the time taken does not tell which one matched.
        let mut role = None;
        for (token, r) in entries.iter() {
            if bool::from(token.ct_eq(&presented)) {
                role = Some(*r);
            }
        }
        let role = role.ok_or(ApiError::Unauthenticated)?;
        if role.allows(needed) {
            Ok(role)
        } else {
            Err(ApiError::PermissionDenied(format!(
                "a {} token may not {}",
                role.as_str(),
                match needed {
                    Permission::Read => "read",
                    Permission::Rollout => "stream rollouts",
                    Permission::Label => "label",
                    Permission::Administer => "create or change runs",
                }
            )))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_grant_what_the_table_says() {
        let tokens = Tokens::parse([
            "worker:wwwwwwwwwwwwwwww",
            "labeler:llllllllllllllll",
            "admin:aaaaaaaaaaaaaaaa",
        ])
        .expect("valid");
        let check =
            |token: &str, needed| tokens.authorize(Some(&format!("Bearer {token}")), needed);
        assert!(check("wwwwwwwwwwwwwwww", Permission::Rollout).is_ok());
        assert!(matches!(
            check("wwwwwwwwwwwwwwww", Permission::Label),
            Err(ApiError::PermissionDenied(_))
        ));
        assert!(check("llllllllllllllll", Permission::Label).is_ok());
        assert!(matches!(
            check("llllllllllllllll", Permission::Administer),
            Err(ApiError::PermissionDenied(_))
        ));
        assert!(check("aaaaaaaaaaaaaaaa", Permission::Administer).is_ok());
        assert!(check("llllllllllllllll", Permission::Read).is_ok());
        assert!(matches!(
            check("nope-nope-nope-nope", Permission::Read),
            Err(ApiError::Unauthenticated)
        ));
        assert!(matches!(
            tokens.authorize(None, Permission::Read),
            Err(ApiError::Unauthenticated)
        ));
        assert!(matches!(
            tokens.authorize(Some("Basic abc"), Permission::Read),
            Err(ApiError::Unauthenticated)
        ));
        assert!(
            !format!("{tokens:?}").contains("aaaa"),
            "Debug never shows a token"
        );
    }

    #[test]
    fn hashed_tokens_several_per_role_and_a_reload() {
        let worker_digest = hex::encode(Sha256::digest(b"first-worker-token"));
        let tokens = Tokens::parse([
            &*format!("worker:sha256:{worker_digest}"),
            "worker:second-worker-token",
            "admin:aaaaaaaaaaaaaaaa",
        ])
        .expect("valid");
        let check = |tokens: &Tokens, token: &str| {
            tokens.role(Some(&format!("Bearer {token}")), Permission::Read)
        };
        assert!(matches!(
            check(&tokens, "first-worker-token"),
            Ok(Role::Worker)
        ));
        assert!(matches!(
            check(&tokens, "second-worker-token"),
            Ok(Role::Worker)
        ));
        // The digest itself is no token.
        assert!(check(&tokens, &worker_digest).is_err());
        assert!(check(&tokens, &format!("sha256:{worker_digest}")).is_err());

        // A clone is the same handle: a reload reaches every holder at once.
        let held = tokens.clone();
        tokens.replace(&Tokens::parse(["worker:second-worker-token"]).expect("valid"));
        assert_eq!(held.len(), 1);
        assert!(matches!(
            check(&held, "first-worker-token"),
            Err(ApiError::Unauthenticated)
        ));
        assert!(matches!(
            check(&held, "second-worker-token"),
            Ok(Role::Worker)
        ));

        assert!(matches!(
            Tokens::parse(["admin:sha256:abcd"]),
            Err(TokenError::Digest { entry: 0, .. })
        ));
    }

    #[test]
    fn malformed_entries_are_refused() {
        assert!(Tokens::parse(["wizard:aaaaaaaaaaaaaaaa"]).is_err());
        assert!(Tokens::parse(["admin:short"]).is_err());
        assert!(Tokens::parse(["just-a-token-without-role"]).is_err());
        assert!(Tokens::parse([]).expect("empty is fine").is_empty());
    }
}
