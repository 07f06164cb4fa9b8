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

/// Runs `f` with llama.cpp's warnings held back and returned as whole lines, instead of logged
/// as they come: llama.cpp writes one warning in several calls without a newline, which the
/// tracing bridge logs as fragments, each flagged "buffered spuriously". Errors still go to
/// tracing at once, everything else at debug level. Swaps a process-wide callback: only while
/// no other thread uses llama.cpp.
pub(crate) fn with_llama_warnings_collected<T>(f: impl FnOnce() -> T) -> (T, Vec<String>) {
    #[derive(Default)]
    struct Held {
        text: String,
        /// Whether a continuation belongs to a warning.
        in_warning: bool,
    }
    unsafe extern "C" fn collect(
        level: sys::ggml_log_level,
        text: *const c_char,
        held: *mut std::ffi::c_void,
    ) {
        if text.is_null() || held.is_null() {
            return;
        }
        // SAFETY: llama.cpp passes a NUL-terminated message and the pointer we gave it, which
        // outlives the swap below.
        let (msg, held) = unsafe {
            (
                CStr::from_ptr(text).to_string_lossy(),
                &*(held as *const std::sync::Mutex<Held>),
            )
        };
        let mut held = held.lock().unwrap_or_else(|e| e.into_inner());
        let warning = match level {
            sys::GGML_LOG_LEVEL_WARN => true,
            sys::GGML_LOG_LEVEL_CONT => held.in_warning,
            _ => false,
        };
        held.in_warning = warning;
        if warning {
            held.text.push_str(&msg);
        } else if level == sys::GGML_LOG_LEVEL_ERROR {
            tracing::error!(target: "llama-cpp-2", "{}", msg.trim_end());
        } else {
            tracing::debug!(target: "llama-cpp-2", "{}", msg.trim_end());
        }
    }
    init_backend();
    let held = std::sync::Mutex::new(Held::default());
    // SAFETY: a plain function pointer; `held` lives until the callback is swapped back below.
    unsafe {
        sys::llama_log_set(
            Some(collect),
            &held as *const std::sync::Mutex<Held> as *mut std::ffi::c_void,
        )
    };
    let r = f();
    llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default());
    let text = held.into_inner().unwrap_or_else(|e| e.into_inner()).text;
    let lines = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect();
    (r, lines)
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
