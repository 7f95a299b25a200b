//! Typed errors of the synthetic field generator.

use std::path::PathBuf;

use thiserror::Error;

/// Why a domain could not be loaded, a request is invalid, or a dataset could not be written.
#[derive(Debug, Error)]
pub enum SynthError {
    /// No shipped domain has this name.
    #[error("unknown domain `{name}` (available: {}; or pass a path to a domain .json file)", available.join(", "))]
    UnknownDomain {
        /// The requested name.
        name: String,
        /// The names found in the domain folders.
        available: Vec<String>,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The domain JSON is malformed or does not match the schema.
    #[error("{context}: invalid domain JSON: {message}")]
    DomainJson {
        /// The file or "domain".
        context: String,
        /// serde's message (names the field and the position).
        message: String,
    },
    /// A domain field holds an invalid value.
    #[error("{context}: domain field `{field}` {reason}")]
    DomainInvalid {
        /// The file or "domain".
        context: String,
        /// The dotted field name.
        field: String,
        /// What is wrong, with the value.
        reason: String,
    },
    /// The `--splits` specification is malformed or does not fit the frame count.
    #[error("invalid splits `{spec}`: {reason}")]
    Splits {
        /// The specification as given.
        spec: String,
        /// What is wrong.
        reason: String,
    },
    /// A generation request is invalid (pose ranges, frame count, rig/domain mismatch).
    #[error("invalid request: {0}")]
    Request(String),
    /// The rig is not valid for this domain.
    #[error(transparent)]
    Rig(#[from] adacrop_geometry::RigError),
    /// The geometry has no finite keypoints for a sampled pose.
    #[error("frame {frame}: {source}")]
    Geometry {
        /// The frame index.
        frame: u64,
        /// The cause.
        source: adacrop_geometry::GeometryError,
    },
    /// PNG encoding failed.
    #[error("{path}: cannot encode PNG: {message}")]
    Png {
        /// The file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
}
