//! Process-wide llama.cpp setup that export (the quantizer) and runtime (the engine) both
//! need: below both, so neither imports the other.

use llama_cpp_sys_2 as sys;
use std::ffi::{c_char, c_void, CStr, CString};
use std::sync::Once;

/// `llama_backend_init` once per process (it only sets up ggml's tables; never freed), with
/// llama/ggml/mtmd logs routed to `tracing` (visible with `-v`).
pub(crate) fn init_backend() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default());
        // SAFETY: no arguments; idempotent in llama.cpp.
        unsafe { sys::llama_backend_init() };
        if cfg!(feature = "cuda") && gpu_devices().is_empty() {
            // ggml registers no CUDA device when cudart finds no driver or no GPU; llama.cpp
            // then runs every layer on the CPU, which a user who built for the GPU must hear.
            tracing::warn!(
                "this litevla was built with CUDA, but llama.cpp found no CUDA device (no NVIDIA \
                 driver or no GPU; ggml_cuda_init's error says which): the engine runs on the CPU"
            );
        }
    });
}

/// The GPUs ggml registered, as "CUDA0: NVIDIA H100 80GB HBM3, 81079 MiB"; empty in a CPU build
/// and where the CUDA backend found no device.
pub(crate) fn gpu_devices() -> Vec<String> {
    let text = |p: *const c_char| {
        if p.is_null() {
            String::new()
        } else {
            // SAFETY: ggml returns NUL-terminated strings that live as long as the device.
            unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
        }
    };
    // SAFETY: the registry is filled by llama_backend_init (callers run init_backend first);
    // indices below the count are valid devices.
    unsafe {
        (0..sys::ggml_backend_dev_count())
            .map(|i| sys::ggml_backend_dev_get(i))
            .filter(|&d| sys::ggml_backend_dev_type(d) == sys::GGML_BACKEND_DEVICE_TYPE_GPU)
            .map(|d| {
                let (mut free, mut total) = (0usize, 0usize);
                sys::ggml_backend_dev_memory(d, &mut free, &mut total);
                format!(
                    "{}: {}, {} MiB",
                    text(sys::ggml_backend_dev_name(d)),
                    text(sys::ggml_backend_dev_description(d)),
                    total >> 20
                )
            })
            .collect()
    }
}

/// llama.cpp's and ggml's log callbacks as they are now, to put back after a swap.
#[derive(Clone, Copy)]
struct Callbacks {
    llama: (sys::ggml_log_callback, *mut c_void),
    ggml: (sys::ggml_log_callback, *mut c_void),
}

impl Callbacks {
    fn current() -> Self {
        let mut c = Callbacks {
            llama: (None, std::ptr::null_mut()),
            ggml: (None, std::ptr::null_mut()),
        };
        // SAFETY: both getters only write the two out-pointers.
        unsafe {
            sys::llama_log_get(&mut c.llama.0, &mut c.llama.1);
            sys::ggml_log_get(&mut c.ggml.0, &mut c.ggml.1);
        }
        c
    }
}

/// Puts the saved callbacks back when dropped, also when `f` panics (a callback left pointing
/// at a dead stack frame would be called by the next log line).
struct Restore(Callbacks);

impl Drop for Restore {
    fn drop(&mut self) {
        // SAFETY: callbacks and data pointers llama.cpp itself returned; llama_log_set also
        // sets ggml's, so ggml's own comes back after it.
        unsafe {
            sys::llama_log_set(self.0.llama.0, self.0.llama.1);
            sys::ggml_log_set(self.0.ggml.0, self.0.ggml.1);
        }
    }
}

/// Runs `f` with `cb` (given `data`) as llama.cpp's and ggml's log callback, then puts back the
/// callbacks from before, so these swaps nest. Process-wide: only while no other thread uses
/// llama.cpp.
fn with_log_callback<T>(
    cb: unsafe extern "C" fn(sys::ggml_log_level, *const c_char, *mut c_void),
    data: *mut c_void,
    f: impl FnOnce() -> T,
) -> T {
    init_backend();
    let _restore = Restore(Callbacks::current());
    // SAFETY: `data` outlives `f` (the caller's contract); the guard swaps the callback back.
    unsafe { sys::llama_log_set(Some(cb), data) };
    f()
}

/// Hands `text` at `level` to a saved callback (none: dropped).
fn forward(to: (sys::ggml_log_callback, *mut c_void), level: sys::ggml_log_level, text: &str) {
    if let (Some(cb), Ok(c)) = (to.0, CString::new(text)) {
        // SAFETY: a callback llama.cpp returned, with its own data pointer.
        unsafe { cb(level, c.as_ptr(), to.1) };
    }
}

/// Runs `f` with llama.cpp's (and ggml's) log cut to errors, sent to `tracing`.
pub(crate) fn with_llama_log_errors_only<T>(f: impl FnOnce() -> T) -> T {
    unsafe extern "C" fn errors_only(
        level: sys::ggml_log_level,
        text: *const c_char,
        _: *mut c_void,
    ) {
        if level == sys::GGML_LOG_LEVEL_ERROR && !text.is_null() {
            // SAFETY: llama.cpp passes a NUL-terminated message.
            let msg = unsafe { CStr::from_ptr(text) }.to_string_lossy();
            tracing::error!(target: "llama-cpp-2", "{}", msg.trim_end());
        }
    }
    with_log_callback(errors_only, std::ptr::null_mut(), f)
}

/// Runs `f` with llama.cpp's warnings joined into whole lines before they go on to the callback
/// in place (llama.cpp writes one warning in several calls without a newline, which the tracing
/// bridge logs as fragments flagged "buffered spuriously"), and the lines `demote` picks sent at
/// debug level instead (per-tensor noise). Everything else passes through as it comes. Nests
/// inside [`with_llama_log_errors_only`], whose filter then still applies.
pub(crate) fn with_llama_warnings_joined<T>(demote: fn(&str) -> bool, f: impl FnOnce() -> T) -> T {
    struct Held {
        text: String,
        /// Whether a continuation belongs to a warning.
        in_warning: bool,
        next: (sys::ggml_log_callback, *mut c_void),
    }
    unsafe extern "C" fn collect(
        level: sys::ggml_log_level,
        text: *const c_char,
        held: *mut c_void,
    ) {
        if text.is_null() || held.is_null() {
            return;
        }
        // SAFETY: llama.cpp passes a NUL-terminated message and the pointer we gave it, which
        // outlives the swap.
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
        } else {
            forward(held.next, level, &msg);
        }
    }
    init_backend();
    let next = Callbacks::current().llama;
    let held = std::sync::Mutex::new(Held {
        text: String::new(),
        in_warning: false,
        next,
    });
    let r = with_log_callback(collect, &held as *const _ as *mut c_void, f);
    let text = held.into_inner().unwrap_or_else(|e| e.into_inner()).text;
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let level = if demote(line) {
            sys::GGML_LOG_LEVEL_DEBUG
        } else {
            sys::GGML_LOG_LEVEL_WARN
        };
        forward(next, level, &format!("{line}\n"));
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    static SEEN: Mutex<Vec<(sys::ggml_log_level, String)>> = Mutex::new(Vec::new());

    unsafe extern "C" fn capture(level: sys::ggml_log_level, text: *const c_char, _: *mut c_void) {
        // SAFETY: `forward` passes a NUL-terminated string.
        let t = unsafe { CStr::from_ptr(text) }
            .to_string_lossy()
            .into_owned();
        // Other tests may log through llama.cpp meanwhile: keep this test's lines only.
        if t.contains("joined-test") {
            SEEN.lock().unwrap().push((level, t));
        }
    }

    /// What llama.cpp's own logging does: the callback in place, called with one fragment.
    fn emit(level: sys::ggml_log_level, text: &str) {
        forward(Callbacks::current().llama, level, text);
    }

    #[test]
    fn warnings_arrive_joined_the_demoted_at_debug_and_the_outer_callback_comes_back() {
        with_log_callback(capture, std::ptr::null_mut(), || {
            with_llama_warnings_joined(
                |l| l.contains("falling back"),
                || {
                    emit(sys::GGML_LOG_LEVEL_WARN, "joined-test: t - ncols 24 ");
                    emit(sys::GGML_LOG_LEVEL_WARN, "-> falling back to q5_0\n");
                    emit(sys::GGML_LOG_LEVEL_INFO, "joined-test info\n");
                    emit(sys::GGML_LOG_LEVEL_WARN, "joined-test other warning\n");
                },
            );
            emit(sys::GGML_LOG_LEVEL_ERROR, "joined-test after\n");
        });
        let seen = SEEN.lock().unwrap().clone();
        assert_eq!(
            seen,
            vec![
                (sys::GGML_LOG_LEVEL_INFO, "joined-test info\n".to_string()),
                (
                    sys::GGML_LOG_LEVEL_DEBUG,
                    "joined-test: t - ncols 24 -> falling back to q5_0\n".to_string()
                ),
                (
                    sys::GGML_LOG_LEVEL_WARN,
                    "joined-test other warning\n".to_string()
                ),
                (sys::GGML_LOG_LEVEL_ERROR, "joined-test after\n".to_string()),
            ]
        );
    }
}
