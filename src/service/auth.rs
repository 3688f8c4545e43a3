//! Access control: bearer tokens with roles, on gRPC and HTTP alike.
//!
//! | role | may |
//! | --- | --- |
//! | `worker` | open sessions and stream rollouts, fetch and watch policies, act, read runs |
//! | `labeler` | lease and submit labels, read the queue, read runs and policies |
//! | `admin` | everything, including creating runs |
//!
//! Tokens come from the config file (`tokens = ["admin:…", "worker:…"]`) or the environment
//! (`APPRENTICE_TOKENS="admin:…,worker:…"`), never from the command line, where other users of
//! the machine could read them. They are compared in constant time (`subtle`) and never logged. With no
//! token configured the server is open, and says so at start. Health checks, reflection,
//! `/healthz` and `/metrics` need no token.

use std::fmt;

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

/// The configured tokens. `Debug` shows the roles only.
#[derive(Clone, Default)]
pub struct Tokens {
    entries: Vec<(Vec<u8>, Role)>,
}

impl fmt::Debug for Tokens {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let roles: Vec<&str> = self.entries.iter().map(|(_, r)| r.as_str()).collect();
        write!(f, "Tokens({} configured: {roles:?})", self.entries.len())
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
}

impl Tokens {
    /// Parses `role:token` entries. Tokens must be at least 16 characters.
    pub fn parse<'a>(entries: impl IntoIterator<Item = &'a str>) -> Result<Tokens, TokenError> {
        let mut tokens = Tokens::default();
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
            if token.len() < 16 {
                return Err(TokenError::TooShort { entry, role });
            }
            tokens.entries.push((token.as_bytes().to_vec(), role));
        }
        Ok(tokens)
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
        let tokens = Tokens {
            entries: vec![
                (generated.admin.as_bytes().to_vec(), Role::Admin),
                (generated.worker.as_bytes().to_vec(), Role::Worker),
                (generated.labeler.as_bytes().to_vec(), Role::Labeler),
            ],
        };
        (tokens, generated)
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Checks an `authorization` header value against what the call needs.
    pub fn authorize(&self, header: Option<&str>, needed: Permission) -> Result<(), ApiError> {
        self.role(header, needed).map(|_| ())
    }

    /// The role of the token in `header`, if it allows `needed`. With no token configured the
    /// server is open and every caller is an admin.
    pub fn role(&self, header: Option<&str>, needed: Permission) -> Result<Role, ApiError> {
        if self.entries.is_empty() {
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
        // Every entry is compared, so the time taken does not tell which one matched.
        let mut role = None;
        for (token, r) in &self.entries {
            if bool::from(token.as_slice().ct_eq(presented)) {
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
    fn malformed_entries_are_refused() {
        assert!(Tokens::parse(["wizard:aaaaaaaaaaaaaaaa"]).is_err());
        assert!(Tokens::parse(["admin:short"]).is_err());
        assert!(Tokens::parse(["just-a-token-without-role"]).is_err());
        assert!(Tokens::parse([]).expect("empty is fine").is_empty());
    }
}
