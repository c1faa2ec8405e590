//! The crate's one error type.

/// gRPC status codes, as a server answers them (numbering of the gRPC specification).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[allow(missing_docs)]
pub enum Code {
    Ok = 0,
    Cancelled = 1,
    Unknown = 2,
    InvalidArgument = 3,
    DeadlineExceeded = 4,
    NotFound = 5,
    AlreadyExists = 6,
    PermissionDenied = 7,
    ResourceExhausted = 8,
    FailedPrecondition = 9,
    Aborted = 10,
    OutOfRange = 11,
    Unimplemented = 12,
    Internal = 13,
    Unavailable = 14,
    DataLoss = 15,
    Unauthenticated = 16,
}

impl Code {
    /// The code with this number; unknown numbers are [`Code::Unknown`].
    pub fn from_i32(n: i32) -> Code {
        use Code::*;
        const ALL: [Code; 17] = [
            Ok,
            Cancelled,
            Unknown,
            InvalidArgument,
            DeadlineExceeded,
            NotFound,
            AlreadyExists,
            PermissionDenied,
            ResourceExhausted,
            FailedPrecondition,
            Aborted,
            OutOfRange,
            Unimplemented,
            Internal,
            Unavailable,
            DataLoss,
            Unauthenticated,
        ];
        usize::try_from(n).ok().and_then(|i| ALL.get(i).copied()).unwrap_or(Unknown)
    }
}

/// Everything that can go wrong talking to a server or starting one.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server answered the request with an error status.
    #[error("{message} ({code:?})")]
    Status {
        /// The status code.
        code: Code,
        /// The server's message.
        message: String,
    },
    /// The server could not be reached (within `connect_timeout`), or the connection or stream
    /// went away.
    #[error("cannot reach the TissueScan server at {address}: {reason}")]
    Unreachable {
        /// The address tried.
        address: String,
        /// Why.
        reason: String,
    },
    /// A request took longer than the client's `timeout`.
    #[error("request timed out after {0:?}")]
    Timeout(std::time::Duration),
    /// A client option is unusable (address, TLS file, token); `field` names it.
    #[error("invalid `{field}`: {reason}")]
    InvalidOption {
        /// The option.
        field: &'static str,
        /// Why.
        reason: String,
    },
    /// The client's own runtime could not start.
    #[error("client runtime: {0}")]
    Runtime(#[source] std::io::Error),
    /// The server's answer does not follow the contract.
    #[error("invalid response from the server: {0}")]
    Protocol(String),
    /// A local server could not be started.
    #[error("cannot start {binary}: {reason}")]
    Launch {
        /// The binary tried.
        binary: String,
        /// Why.
        reason: String,
    },
}

impl ClientError {
    /// The gRPC status code this error stands for: the server's for [`ClientError::Status`],
    /// else the code a gRPC client would report for it.
    pub fn code(&self) -> Code {
        match self {
            ClientError::Status { code, .. } => *code,
            ClientError::Unreachable { .. } => Code::Unavailable,
            ClientError::Timeout(_) => Code::DeadlineExceeded,
            ClientError::InvalidOption { .. } => Code::InvalidArgument,
            ClientError::Runtime(_) | ClientError::Protocol(_) | ClientError::Launch { .. } => Code::Internal,
        }
    }

    /// The server's message for [`ClientError::Status`], else this error's text.
    pub fn message(&self) -> String {
        match self {
            ClientError::Status { message, .. } => message.clone(),
            other => other.to_string(),
        }
    }
}

/// A status from tonic (the server's answer, or a transport failure tonic reports as one). Kept
/// out of the public API: callers never see tonic types.
pub(crate) fn from_status(s: tonic::Status) -> ClientError {
    ClientError::Status { code: Code::from_i32(s.code() as i32), message: s.message().to_string() }
}
