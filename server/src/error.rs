//! The server's errors and their one mapping per transport (gRPC codes,
//! HTTP statuses), both exhaustive. [`StartupError`] is what stops a server
//! from starting; [`ServiceError`] is what one request can fail with.

use axum::http::StatusCode;

use crate::store::StoreError;

/// Why the server cannot start: bad settings, a matcher that does not load,
/// unusable TLS files. Never a request's fault.
#[derive(Debug, thiserror::Error)]
pub enum StartupError {
    /// A setting is out of range (named).
    #[error("settings: {0}")]
    Settings(String),
    /// The matcher (e.g. the learned model or ONNX Runtime) cannot be loaded.
    #[error("matcher: {0}")]
    Matcher(String),
}

/// Why a request failed. "Not localised" is not here: it is an answer.
#[derive(Debug, Clone, thiserror::Error)]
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
    /// The request's body did not arrive within the body read timeout (ms).
    #[error("the request body did not arrive within {0} ms (http_body_read_timeout_ms)")]
    BodyTimeout(u64),
    /// The request body is larger than allowed.
    #[error("request of {size} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        /// Bytes received.
        size: usize,
        /// The limit.
        limit: usize,
    },
    /// A drive bound (open drives, keyframes per drive) would be passed.
    #[error("drive limit: {0}")]
    DriveLimit(String),
    /// The search area leaves a regional node's region (`cluster/region.rs`).
    #[error("outside this node's region: {0}")]
    OutsideRegion(String),
    /// The store failed.
    #[error("{0}")]
    Store(#[from] StoreError),
    /// The server failed (a matcher's inference, a panicked or cancelled
    /// blocking task): not the caller's fault.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// The gRPC code.
    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            ServiceError::InvalidArgument(_) | ServiceError::TooLarge { .. } => tonic::Code::InvalidArgument,
            ServiceError::Unauthenticated(_) => tonic::Code::Unauthenticated,
            ServiceError::NotFound(_) => tonic::Code::NotFound,
            ServiceError::LabelSetMismatch(_) | ServiceError::ExtractionMismatch(_) => tonic::Code::FailedPrecondition,
            ServiceError::Overloaded(_) | ServiceError::RateLimited(_) => tonic::Code::ResourceExhausted,
            ServiceError::DeadlineExceeded(_) | ServiceError::BodyTimeout(_) => tonic::Code::DeadlineExceeded,
            ServiceError::Store(StoreError::Unavailable(_)) => tonic::Code::Unavailable,
            ServiceError::Store(StoreError::Full(_)) | ServiceError::DriveLimit(_) => tonic::Code::ResourceExhausted,
            ServiceError::Store(StoreError::Conflict(_)) => tonic::Code::AlreadyExists,
            ServiceError::OutsideRegion(_) => tonic::Code::OutOfRange,
            ServiceError::Store(StoreError::Regional(_)) => tonic::Code::FailedPrecondition,
            ServiceError::Store(_) | ServiceError::Internal(_) => tonic::Code::Internal,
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
            ServiceError::BodyTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ServiceError::Store(StoreError::Unavailable(_)) => StatusCode::SERVICE_UNAVAILABLE,
            ServiceError::Store(StoreError::Full(_)) => StatusCode::INSUFFICIENT_STORAGE,
            ServiceError::Store(StoreError::Conflict(_)) => StatusCode::CONFLICT,
            ServiceError::DriveLimit(_) => StatusCode::TOO_MANY_REQUESTS,
            // Misdirected: another node (one that follows the area, or the
            // whole map) answers it.
            ServiceError::OutsideRegion(_) | ServiceError::Store(StoreError::Regional(_)) => {
                StatusCode::MISDIRECTED_REQUEST
            }
            ServiceError::Store(_) | ServiceError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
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
            ServiceError::BodyTimeout(_) => "body_timeout",
            ServiceError::Store(StoreError::Unavailable(_)) => "map_store_unavailable",
            ServiceError::Store(StoreError::Full(_)) => "store_full",
            ServiceError::Store(StoreError::Conflict(_)) => "keyframe_conflict",
            ServiceError::DriveLimit(_) => "drive_limit",
            ServiceError::OutsideRegion(_) => "outside_region",
            ServiceError::Store(StoreError::Regional(_)) => "regional_read_only",
            ServiceError::Store(_) | ServiceError::Internal(_) => "internal",
        }
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> tonic::Status {
        tonic::Status::new(e.grpc_code(), e.to_string())
    }
}

/// The JSON body of every HTTP error (`{"error": kind, "message": …}`).
#[derive(Debug, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// [`ServiceError::kind`].
    pub error: String,
    /// What went wrong, for a person.
    pub message: String,
}

impl axum::response::IntoResponse for ServiceError {
    fn into_response(self) -> axum::response::Response {
        let body = ErrorBody { error: self.kind().to_string(), message: self.to_string() };
        (self.http_status(), axum::Json(body)).into_response()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn internal_failures_are_not_the_callers() {
        let e = ServiceError::Internal("matcher learned failed: onnx".into());
        assert_eq!(e.grpc_code(), tonic::Code::Internal);
        assert_eq!(e.http_status(), StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(tonic::Status::from(ServiceError::InvalidArgument("x".into())).code(), tonic::Code::InvalidArgument);
        // A regional node's refusals: another node answers them.
        let outside = ServiceError::OutsideRegion("x".into());
        let write = ServiceError::Store(StoreError::Regional("x".into()));
        assert_eq!(
            (outside.grpc_code(), write.grpc_code()),
            (tonic::Code::OutOfRange, tonic::Code::FailedPrecondition)
        );
        assert_eq!(
            (outside.http_status(), write.http_status()),
            (StatusCode::MISDIRECTED_REQUEST, StatusCode::MISDIRECTED_REQUEST)
        );
    }
}
