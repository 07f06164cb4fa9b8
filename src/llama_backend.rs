//! Process-wide llama.cpp setup that export (the quantizer) and runtime (the engine) both
//! need: below both, so neither imports the other.

use llama_cpp_sys_2 as sys;
use std::ffi::{c_char, CStr};
use std::sync::Once;

/// `llama_backend_init` once per process (it only sets up ggml's tables; never freed), with
/// llama/ggml/mtmd logs routed to `tracing` (visible with `-v`).
pub(crate) fn init_backend() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default());
        // SAFETY: no arguments; idempotent in llama.cpp.
        unsafe { sys::llama_backend_init() };
    });
}

/// Runs `f` with llama.cpp's (and ggml's) log cut to errors, then routes it to `tracing`
/// again. Swaps a process-wide callback: only while no other thread uses llama.cpp.
pub(crate) fn with_llama_log_errors_only<T>(f: impl FnOnce() -> T) -> T {
    unsafe extern "C" fn errors_only(
        level: sys::ggml_log_level,
        text: *const c_char,
        _: *mut std::ffi::c_void,
    ) {
        if level == sys::GGML_LOG_LEVEL_ERROR && !text.is_null() {
            // SAFETY: llama.cpp passes a NUL-terminated message.
            let msg = unsafe { CStr::from_ptr(text) }.to_string_lossy();
            tracing::error!(target: "llama-cpp-2", "{}", msg.trim_end());
        }
    }
    init_backend();
    // SAFETY: a plain function pointer with no user data, valid for the whole process.
    unsafe { sys::llama_log_set(Some(errors_only), std::ptr::null_mut()) };
    let r = f();
    // The same states as at init (they are created once), so the log continues as before.
    llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default());
    r
}

/// ggml's own list of the CPU features it was compiled with ("CPU : SSE3 = 1 | AVX2 = 1 | ..."),
/// the line stock llama.cpp tools log as `system_info`.
pub(crate) fn system_info() -> String {
    init_backend();
    // SAFETY: returns a NUL-terminated static buffer that lives for the process.
    let p = unsafe { sys::llama_print_system_info() };
    unsafe { CStr::from_ptr(p) }
        .to_string_lossy()
        .trim()
        .to_string()
}
