//! The core's error type: what went wrong, in terms both transports can map exhaustively.

use crate::cluster::ClusterError;
use crate::features::FeatureError;
use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum UrsaError {
    /// The client's request is wrong; `field` names what to fix (`features[3][1]`, `k`, ...).
    #[error("{field}: {message}")]
    InvalidArgument { field: String, message: String },
    /// A referenced resource does not exist; `hint` (empty, or starting with "; ") says
    /// how to make one where a newcomer would not know.
    #[error("{resource} {id} not found{hint}")]
    NotFound {
        resource: &'static str,
        id: String,
        hint: &'static str,
    },
    /// The request body is over the configured limit.
    #[error("request body is larger than the limit of {limit} bytes")]
    TooLarge { limit: usize },
    /// The request would need more of a resource (memory, compute time) than its budget
    /// allows; `message` says what would fit. Nothing was allocated or stored.
    #[error("{what} needs {needed} but the limit is {limit} ({flag}); {hint}")]
    ResourceExhausted {
        what: String,
        needed: String,
        limit: String,
        /// The setting that sets the limit (`--max-request-memory`).
        flag: &'static str,
        hint: String,
    },
    /// The request's deadline passed; the work was stopped.
    #[error("the work could not finish within the deadline of {seconds:.1} s; {hint}")]
    DeadlineExceeded { seconds: f64, hint: String },
    /// The work was cancelled before it finished.
    #[error("cancelled")]
    Cancelled,
    /// The work could not go on with the data it met (trajectory learning whose fitted
    /// models admit no update): nothing is wrong with the request or the server.
    #[error("the work stopped: {0}")]
    Aborted(String),
    /// A dependency (the database) is not usable right now.
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// A bug or a broken environment. The message is logged, not sent to clients.
    #[error("internal error: {0}")]
    Internal(String),
    /// No credential, or one that opens nothing (unknown, revoked, malformed).
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    /// A valid credential that may not do this; the message names the scope needed.
    #[error("permission denied: {0}")]
    PermissionDenied(String),
}

impl UrsaError {
    /// The same error with `prefix` before the field it names (`params.` for a job's
    /// parameters); other errors unchanged.
    pub fn prefixed(self, prefix: &str) -> Self {
        match self {
            UrsaError::InvalidArgument { field, message } => UrsaError::InvalidArgument {
                field: format!("{prefix}{field}"),
                message,
            },
            other => other,
        }
    }

    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        UrsaError::InvalidArgument {
            field: field.into(),
            message: message.into(),
        }
    }

    /// A deadline passed; the core fills in the seconds where it knows them
    /// ([`super::budget::Deadline::explain`]).
    pub fn deadline() -> Self {
        UrsaError::DeadlineExceeded {
            seconds: 0.0,
            hint: super::budget::DEADLINE_HINT.to_string(),
        }
    }

    pub fn not_found(resource: &'static str, id: impl Into<String>) -> Self {
        UrsaError::NotFound {
            resource,
            id: id.into(),
            hint: "",
        }
    }

    /// A view scorer that is not stored: a fresh install has none, so say how to train one.
    pub fn no_view_scorer(name: impl Into<String>) -> Self {
        UrsaError::NotFound {
            resource: "view scorer",
            id: name.into(),
            hint: VIEW_SCORER_HINT,
        }
    }
}

/// How a view scorer comes to exist (README, "Semantic view selection").
pub const VIEW_SCORER_HINT: &str = "; a fresh install has none: train one with POST \
     /v1/view-scorers, a `view-scorer` job over an image set whose pictures carry `label` and \
     `view` metadata (README, \"Semantic view selection\"), then score with its name";

impl From<StoreError> for UrsaError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Database(sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed) => {
                UrsaError::Unavailable(e.to_string())
            }
            other => UrsaError::Internal(other.to_string()),
        }
    }
}

/// Why trajectory learning stopped, in the terms of a request or a `Drive` session.
impl From<crate::trajopt::LearnError> for UrsaError {
    fn from(e: crate::trajopt::LearnError) -> Self {
        use crate::robot::BackendError;
        use crate::trajopt::LearnError;
        match e {
            LearnError::Settings => UrsaError::invalid("params", e.to_string()),
            // The cell closed its stream: its client is gone.
            LearnError::Backend(BackendError::Gone) => UrsaError::Cancelled,
            LearnError::Backend(BackendError::Silent { seconds }) => UrsaError::DeadlineExceeded {
                seconds: seconds as f64,
                hint: "the cell must answer each command within --drive-idle-timeout".into(),
            },
            LearnError::Backend(BackendError::BadAnswer(why)) => UrsaError::invalid("state", why),
            LearnError::Numerical(why) => UrsaError::Aborted(format!("learning stopped: {why}")),
        }
    }
}

/// Clustering rules map to the request field that broke them.
impl From<ClusterError> for UrsaError {
    fn from(e: ClusterError) -> Self {
        let field = match &e {
            ClusterError::Interrupted(crate::work::Interrupted::Cancelled) => {
                return UrsaError::Cancelled;
            }
            ClusterError::Interrupted(crate::work::Interrupted::DeadlineExceeded) => {
                return UrsaError::deadline();
            }
            ClusterError::EmptyData
            | ClusterError::NoFeatures
            | ClusterError::NonFinite { .. }
            | ClusterError::TooLarge { .. } => "features".to_string(),
            ClusterError::InvalidK { .. } => "k".to_string(),
            ClusterError::InvalidParam { name, .. } => format!("params.{name}"),
            ClusterError::InvalidDistances(_) => "distances".to_string(),
            // Network training failing is the server's (a tensor shape it built), not the
            // client's.
            ClusterError::Training(why) => {
                return UrsaError::Internal(format!("network training: {why}"));
            }
        };
        UrsaError::InvalidArgument {
            field,
            message: e.to_string(),
        }
    }
}

/// Feature extraction failures: an unknown model is the client's (it names `features.model`),
/// a missing runtime or an unusable model is the deployment's.
impl From<FeatureError> for UrsaError {
    fn from(e: FeatureError) -> Self {
        match e {
            FeatureError::UnknownModel(_) => UrsaError::invalid(
                "features.model",
                format!("{e}; GET /v1/models lists the models"),
            ),
            FeatureError::RuntimeUnavailable(_) | FeatureError::Model { .. } => {
                UrsaError::Unavailable(e.to_string())
            }
            FeatureError::Cancelled => UrsaError::Cancelled,
            FeatureError::Image { .. } | FeatureError::Inference(_) => {
                UrsaError::Internal(e.to_string())
            }
        }
    }
}
