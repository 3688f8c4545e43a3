//! [`ArtifactError`]: why a policy artifact does not read, in a variant callers can match: the
//! bytes of the stored form (truncated, an unknown format or tag, bytes left over), a shape
//! (a count, a map, a required field), or a builder of the learners refusing the numbers. An
//! error about one field carries its path ([`ArtifactError::At`]), which the wire hands the
//! client as a [`FieldError`] and the store writes into its log.

use crate::domain::FieldError;
use crate::learn::adam::NnError;
use crate::learn::LearnError;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArtifactError {
    /// The bytes end before the policy does (or a count asks for more than they hold).
    #[error("the bytes end before the policy does")]
    Truncated,
    /// The first byte names no layout this build reads.
    #[error("unknown policy format {0}")]
    UnknownFormat(u8),
    /// A tag of the layout of formats 1 and 2 (an action space, a structure, a noise, a part
    /// kind, a basis) that the layout does not have.
    #[error("unknown {what} {tag}")]
    UnknownTag { what: &'static str, tag: u8 },
    /// Postcard refused format 3's bytes for another reason than their end (an enum variant out
    /// of range, an overlong varint).
    #[error("malformed policy bytes: {0}")]
    Malformed(postcard::Error),
    /// Bytes left after the whole policy was read.
    #[error("{0} bytes after the policy")]
    TrailingBytes(usize),
    /// The bytes name another number of shared feature maps than were given.
    #[error("names {named} feature maps, {given} given")]
    MapCount { named: usize, given: usize },
    /// A linear part names a shared feature map the version does not.
    #[error("names shared feature map {index} of {maps}")]
    UnknownMap { index: usize, maps: usize },
    /// A required field is absent (on the wire, a message left unset).
    #[error("is required")]
    Missing,
    /// A list has another number of values than its neighbours say.
    #[error("has {found} values, not {expected} ({what})")]
    BadCount {
        found: usize,
        expected: usize,
        what: &'static str,
    },
    /// A box's bound is not finite, or not above its low bound.
    #[error("the bounds must be finite with low < high")]
    Bounds,
    /// A linear learner's check refused the numbers (a feature map, the weights, the policy).
    #[error(transparent)]
    Invalid(#[from] LearnError),
    /// A network's check refused the numbers (a layer, an MLP, a CNN, a Beta policy).
    #[error(transparent)]
    InvalidNetwork(#[from] NnError),
    /// Any of the above, in the field at this path (`parts[2].feature_map.input_scale`).
    #[error("{field}: {source}")]
    At {
        field: String,
        source: Box<ArtifactError>,
    },
}

impl ArtifactError {
    /// The error inside `parent`: its path prefixed, as [`FieldError::within`] does.
    pub fn within(self, parent: &str) -> Self {
        match self {
            ArtifactError::At { field, source } => ArtifactError::At {
                field: format!("{parent}.{field}"),
                source,
            },
            other => ArtifactError::At {
                field: parent.to_string(),
                source: Box::new(other),
            },
        }
    }

    /// The path of the field at fault; empty for the policy as a whole.
    pub fn field(&self) -> &str {
        match self {
            ArtifactError::At { field, .. } => field,
            _ => "",
        }
    }

    /// What is wrong, without the path.
    pub fn cause(&self) -> &ArtifactError {
        match self {
            ArtifactError::At { source, .. } => source,
            other => other,
        }
    }
}

/// The error as the wire reports a client's message: the field, and what is wrong with it.
impl From<ArtifactError> for FieldError {
    fn from(err: ArtifactError) -> Self {
        FieldError::new(err.field(), err.cause().to_string())
    }
}

impl From<postcard::Error> for ArtifactError {
    fn from(err: postcard::Error) -> Self {
        match err {
            postcard::Error::DeserializeUnexpectedEnd => ArtifactError::Truncated,
            other => ArtifactError::Malformed(other),
        }
    }
}
