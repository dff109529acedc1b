//! Which vector width the solver's hot loops run at. The assembly is compiled twice, once for
//! the baseline target and once with AVX2 (x86-64), and picks the second at run time where the
//! CPU has it. Neither copy uses fused multiply-add, so both give the same bits: a block
//! adjusted on an old and on a new CPU agrees to the last digit.

use std::sync::atomic::{AtomicBool, Ordering};

static WIDE_DISABLED: AtomicBool = AtomicBool::new(false);

/// Whether the wide copy may run here: the CPU has the features and it is not switched off
/// (by [`set_wide_enabled`] or the environment variable `ISOPIPE_NO_SIMD`).
pub fn wide_available() -> bool {
    if WIDE_DISABLED.load(Ordering::Relaxed) || std::env::var_os("ISOPIPE_NO_SIMD").is_some() {
        return false;
    }
    cpu_has_wide()
}

/// Switches the wide copy off (or back on) for this process: for benches and for the test
/// that both copies agree.
pub fn set_wide_enabled(enabled: bool) {
    WIDE_DISABLED.store(!enabled, Ordering::Relaxed);
}

/// Held by every test that switches the wide copy, so that one test's switch does not run
/// another's "plain" half wide (the tests of a binary run in parallel).
#[cfg(test)]
pub static SWITCH_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[cfg(target_arch = "x86_64")]
fn cpu_has_wide() -> bool {
    std::arch::is_x86_feature_detected!("avx2")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_has_wide() -> bool {
    false
}
