use clap::Parser;

fn main() -> std::process::ExitCode {
    keep_freed_memory();
    park_idle_candle_workers();
    let cli = litevla::cli::Cli::parse();
    litevla::cli::init_tracing(cli.verbose);
    match litevla::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            litevla::cli::exit::COULD_NOT_RUN.into()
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

/// candle runs its element-wise maps on a barrier pool of n-1 threads beside the rayon pool of
/// n threads that the matmuls use, and each barrier worker spins 25,000 times after every op
/// before it parks. On a small machine those spinning threads take the cores the next matmul
/// needs: on 2 cores they held a core for a third of a fine-tune step. Parking at once slows
/// the vision forward's run of small element-wise ops instead; measured on the 256M, 3
/// interleaved runs each, the step took 1.49-1.64 s at 25,000, 0.95-1.07 s at 0 and 0.94-0.99
/// s at 2,000, the vision forward 2.8-3.5, 2.8-3.4 and 2.5-3.2 s (docs/train-bench.md). A
/// value the user set is kept.
fn park_idle_candle_workers() {
    const SPIN_LIMIT: &str = "CANDLE_BARRIER_POOL_SPIN_LIMIT";
    if std::env::var_os(SPIN_LIMIT).is_none() {
        // Before any thread starts, so no other thread reads the environment meanwhile.
        std::env::set_var(SPIN_LIMIT, "2000");
    }
}
