//! What `/proc` says of a child process (Linux): the memory figures the
//! soak and the city bench report.

/// A `/proc/{pid}/status` field given in kB (`VmRSS:`, `VmHWM:` …), in MiB;
/// 0 when the process or the field is gone.
pub fn status_mib(pid: u32, field: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}
