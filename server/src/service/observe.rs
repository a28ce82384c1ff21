//! Request ids and the one timing/metrics record every route and RPC goes
//! through: `objloc_requests_total{transport, route, outcome}` and
//! `objloc_request_seconds{transport, route}`.

use std::time::Duration;

/// Header (HTTP) and metadata key (gRPC) naming a request in logs.
pub const REQUEST_ID: &str = "x-request-id";

/// Records one finished request.
pub fn record(transport: &'static str, route: &str, ok: bool, elapsed: Duration) {
    let outcome = if ok { "ok" } else { "error" };
    let route = route.to_string();
    metrics::counter!("objloc_requests_total", "transport" => transport, "route" => route.clone(), "outcome" => outcome)
        .increment(1);
    metrics::histogram!("objloc_request_seconds", "transport" => transport, "route" => route)
        .record(elapsed.as_secs_f64());
}

/// A request id for logs: the caller's (trimmed to 64 printable characters)
/// or a new process-unique one.
pub fn request_id_or_new(given: Option<&str>) -> String {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    match given.map(|g| g.chars().filter(|c| c.is_ascii_graphic()).take(64).collect::<String>()) {
        Some(g) if !g.is_empty() => g,
        _ => format!("srv-{:x}-{}", std::process::id(), NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_ids_are_trimmed_or_made() {
        assert_eq!(request_id_or_new(Some("car-7 #12\n")), "car-7#12");
        assert_eq!(request_id_or_new(Some(&"x".repeat(100))).len(), 64);
        let (a, b) = (request_id_or_new(None), request_id_or_new(Some(" ")));
        assert!(a.starts_with("srv-") && b.starts_with("srv-") && a != b);
    }
}
