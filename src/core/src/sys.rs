//! Process facts that benchmarks and reports quote: peak memory and elapsed time.

use std::time::Instant;

/// Peak resident set size of this process so far, in MiB (Linux `VmHWM`); `None` where the OS
/// does not report it.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Bytes this process can still expect to allocate: the smaller of the kernel's MemAvailable
/// and the room left under the address-space limit (`ulimit -v`); `None` where the OS reports
/// neither.
pub fn available_memory_bytes() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        let line = t.lines().find(|l| l.starts_with("MemAvailable:"))?;
        line.split_whitespace()
            .nth(1)?
            .parse::<u64>()
            .ok()
            .map(|kb| kb * 1024)
    });
    let address_room = std::fs::read_to_string("/proc/self/limits")
        .ok()
        .and_then(|t| {
            let line = t.lines().find(|l| l.starts_with("Max address space"))?;
            let soft = line.split_whitespace().nth(3)?;
            let limit: u64 = soft.parse().ok()?; // "unlimited" does not parse: no limit
            let status = std::fs::read_to_string("/proc/self/status").ok()?;
            let vm = status.lines().find(|l| l.starts_with("VmSize:"))?;
            let used = vm.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024;
            Some(limit.saturating_sub(used))
        });
    match (meminfo, address_room) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// Milliseconds elapsed since `t`.
pub fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
