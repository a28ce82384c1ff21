//! The service's error enum and its one mapping per transport (gRPC codes,
//! HTTP statuses), both exhaustive.

use axum::http::StatusCode;

use crate::store::StoreError;

/// Why a request failed. "Not localised" is not here: it is an answer.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed or out of range (named in the message).
    #[error("invalid request: {0}")]
    InvalidArgument(String),
    /// Missing or wrong bearer token.
    #[error("unauthenticated: {0}")]
    Unauthenticated(&'static str),
    /// No such tile.
    #[error("not found: {0}")]
    NotFound(String),
    /// The set's label set differs from the map's.
    #[error("label set mismatch: {0}")]
    LabelSetMismatch(String),
    /// The set was extracted with other parameters than the map.
    #[error("extraction parameters mismatch: {0}")]
    ExtractionMismatch(String),
    /// Too many requests in flight.
    #[error("overloaded: {0} localisations in flight, retry later")]
    Overloaded(usize),
    /// The client exceeded its request rate.
    #[error("rate limit of {0} requests/s exceeded, retry later")]
    RateLimited(f64),
    /// The request ran past its deadline.
    #[error("deadline of {0} ms exceeded")]
    DeadlineExceeded(u64),
    /// The request body is larger than allowed.
    #[error("request of {size} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        /// Bytes received.
        size: usize,
        /// The limit.
        limit: usize,
    },
    /// The store failed.
    #[error("{0}")]
    Store(#[from] StoreError),
}

impl ServiceError {
    /// The gRPC status.
    pub fn to_status(&self) -> tonic::Status {
        let msg = self.to_string();
        match self {
            ServiceError::InvalidArgument(_) | ServiceError::TooLarge { .. } => tonic::Status::invalid_argument(msg),
            ServiceError::Unauthenticated(_) => tonic::Status::unauthenticated(msg),
            ServiceError::NotFound(_) => tonic::Status::not_found(msg),
            ServiceError::LabelSetMismatch(_) | ServiceError::ExtractionMismatch(_) => {
                tonic::Status::failed_precondition(msg)
            }
            ServiceError::Overloaded(_) | ServiceError::RateLimited(_) => tonic::Status::resource_exhausted(msg),
            ServiceError::DeadlineExceeded(_) => tonic::Status::deadline_exceeded(msg),
            ServiceError::Store(_) => tonic::Status::internal(msg),
        }
    }

    /// The HTTP status.
    pub fn http_status(&self) -> StatusCode {
        match self {
            ServiceError::InvalidArgument(_) => StatusCode::BAD_REQUEST,
            ServiceError::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ServiceError::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            ServiceError::NotFound(_) => StatusCode::NOT_FOUND,
            ServiceError::LabelSetMismatch(_) | ServiceError::ExtractionMismatch(_) => StatusCode::CONFLICT,
            ServiceError::Overloaded(_) => StatusCode::SERVICE_UNAVAILABLE,
            ServiceError::RateLimited(_) => StatusCode::TOO_MANY_REQUESTS,
            ServiceError::DeadlineExceeded(_) => StatusCode::GATEWAY_TIMEOUT,
            ServiceError::Store(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// A short machine-readable kind, for metrics and JSON bodies.
    pub fn kind(&self) -> &'static str {
        match self {
            ServiceError::InvalidArgument(_) => "invalid_argument",
            ServiceError::TooLarge { .. } => "too_large",
            ServiceError::Unauthenticated(_) => "unauthenticated",
            ServiceError::NotFound(_) => "not_found",
            ServiceError::LabelSetMismatch(_) => "label_set_mismatch",
            ServiceError::ExtractionMismatch(_) => "extraction_mismatch",
            ServiceError::Overloaded(_) => "overloaded",
            ServiceError::RateLimited(_) => "rate_limited",
            ServiceError::DeadlineExceeded(_) => "deadline_exceeded",
            ServiceError::Store(_) => "internal",
        }
    }
}
