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

/// Ticks per second of `/proc/{pid}/stat`'s times: Linux reports them in
/// USER_HZ, 100 on every architecture it runs on (whatever the kernel's HZ).
const USER_HZ: f64 = 100.0;

/// CPU seconds a process has used, user and system together (fields 14 and
/// 15 of `/proc/{pid}/stat`); `None` when it is gone or unreadable.
pub fn cpu_s(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces: count from its ')'.
    let after = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / USER_HZ)
}
