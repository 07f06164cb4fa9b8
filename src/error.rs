//! Library error type. The CLI wraps these with `anyhow` context.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid config: {msg}")]
    Config { path: String, msg: String },
    #[error("{path}: tensor {name}: {msg}")]
    Tensor {
        path: String,
        name: String,
        msg: String,
    },
    #[error("weights {path}: {msg}")]
    Weights { path: String, msg: String },
    #[error("tokenizer {path}: {msg}")]
    Tokenizer { path: String, msg: String },
    #[error("model not found: {0}")]
    ModelNotFound(String),
    #[error("image {path}: {msg}")]
    Image { path: String, msg: String },
    #[error("{0}")]
    Invalid(String),
    /// A command-line flag whose value cannot be used (exit 2, like clap's own usage errors).
    #[error("{flag} {msg}")]
    Usage { flag: String, msg: String },
    #[error("refusing to overwrite non-empty directory {0} (pass --force to replace it)")]
    NotEmpty(PathBuf),
    #[error("action contract: {0}")]
    Contract(String),
    /// A dataset problem; `location` is `file` or `file:line`.
    #[error("{location}: {msg}")]
    Dataset { location: String, msg: String },
    /// The ROS 2 transport (DDS participant, topic, publisher).
    #[error("ROS: {0}")]
    Ros(String),
    /// A file's bytes are not the ones a manifest or release record names.
    #[error("{path}: {msg}")]
    Integrity { path: String, msg: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl Error {
    /// A dataset problem at `location` (a file, or `file:line`).
    pub fn dataset(location: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Dataset {
            location: location.as_ref().display().to_string(),
            msg: msg.into(),
        }
    }

    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

thread_local! {
    static GUARDED: std::cell::Cell<u32> = const { std::cell::Cell::new(0) };
}

/// Whether this thread is inside [`catch_panic`]: a panic hook that aborts on every panic (the
/// fuzzers') lets these through, since they come back as errors.
pub fn panic_is_guarded() -> bool {
    GUARDED.with(|g| g.get() > 0)
}

/// Runs `f`, turning a panic inside it into its message: for third-party readers that panic on
/// malformed input (candle's GGUF header, the parquet crate), so a bad file is an error naming
/// it, not a crash. Not for our own code, whose panics are bugs to fix.
pub fn catch_panic<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    GUARDED.with(|g| g.set(g.get() + 1));
    let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    GUARDED.with(|g| g.set(g.get() - 1));
    caught.map_err(|panic| {
        panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default()
    })
}
