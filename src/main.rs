use clap::Parser;

fn main() -> std::process::ExitCode {
    keep_freed_memory();
    let cli = litevla::cli::Cli::parse();
    litevla::cli::init_tracing(cli.verbose);
    match litevla::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// glibc hands every freed block above its mmap threshold (128 KiB at first) back to the
/// kernel, so most tensors a training step allocates come back as fresh zeroed pages: page
/// faults, page zeroing and TLB shootdowns were 18 % of a fine-tune step (docs/train-bench.md).
/// Serving blocks up to 32 MiB (glibc's ceiling) from the heap and never trimming it lets the
/// allocator reuse them; the outputs are bit for bit the same. `LITEVLA_MALLOC_TUNING=off`
/// keeps glibc's defaults.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var("LITEVLA_MALLOC_TUNING").as_deref() != Ok("off") {
        // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            libc::mallopt(libc::M_TOP_PAD, 64 << 20);
        }
    }
}
