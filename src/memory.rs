//! The process's peak resident memory, per stage: Linux keeps the high-water mark of the
//! resident set (`VmHWM` in `/proc/self/status`) and resets it to the current size when `5`
//! is written to `/proc/self/clear_refs` (proc(5), Linux ≥ 4.0). Elsewhere both are no-ops
//! and the peak is unknown.

/// Starts a new peak: the high-water mark becomes the current resident size. False where the
/// system does not allow it (then the peak is that of the whole process so far).
pub fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// The resident set's high-water mark since the last [`reset_peak`] (MiB), if known.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.trim_start_matches("VmHWM:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_peak_follows_a_large_allocation_and_resets() {
        let Some(before) = peak_rss_mib() else {
            // Not Linux: nothing to measure (the functions are no-ops there).
            assert!(!std::path::Path::new("/proc/self/status").exists());
            return;
        };
        let resets = reset_peak();
        // 256 MiB, touched so that it is resident (large against what the tests running
        // beside this one allocate in the same moment).
        let v = vec![1u8; 256 << 20];
        let during = peak_rss_mib().unwrap();
        assert!(v.iter().step_by(4096).all(|b| *b == 1));
        drop(v);
        assert!(during >= 250.0, "peak {during} MiB after touching 256 MiB (before {before})");
        if !resets {
            eprintln!("note: /proc/self/clear_refs is not writable here: the reset is not checked");
            return;
        }
        reset_peak();
        let after = peak_rss_mib().unwrap();
        assert!(after < during - 128.0, "the reset peak {after} MiB stays at {during}");
    }
}
