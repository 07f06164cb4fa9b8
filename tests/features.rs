//! Turning `candle-cuda` on must leave llama-cpp-sys-2's build as it is: cargo gives the crate's
//! build script a new output folder (and so compiles llama.cpp again, 75 min with CUDA on 2
//! cores) whenever a crate that script is built from changes features. candle's kernel build
//! turns on features of crates bindgen uses; Cargo.toml's `[build-dependencies]` pin them.

use std::collections::BTreeSet;
use std::process::Command;

/// llama-cpp-sys-2 and everything under it, each with its features, under `features`.
fn llama_closure(features: &str) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(env!("CARGO_MANIFEST_DIR")).args([
        "tree",
        "-e",
        "normal,build",
        "-f",
        "{p} [{f}]",
        "--prefix",
        "depth",
        "--no-dedupe",
    ]);
    if !features.is_empty() {
        cmd.args(["--features", features]);
    }
    let o = cmd.output().expect("cargo runs");
    assert!(
        o.status.success(),
        "cargo tree --features {features:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let text = String::from_utf8(o.stdout).unwrap();
    let depth = |l: &str| -> usize {
        l.chars()
            .take_while(char::is_ascii_digit)
            .collect::<String>()
            .parse()
            .unwrap()
    };
    let mut lines = text
        .lines()
        .skip_while(|l| !l.starts_with("1llama-cpp-sys-2 "));
    let top = lines
        .next()
        .unwrap_or_else(|| panic!("no llama-cpp-sys-2 under litevla with {features:?}"));
    let mut out: BTreeSet<String> = lines
        .take_while(|l| depth(l) > 1)
        .map(|l| {
            l.trim_start_matches(|c: char| c.is_ascii_digit())
                .to_string()
        })
        .collect();
    out.insert(top[1..].to_string());
    out
}

#[test]
fn candle_cuda_leaves_llama_cpp_sys_2_and_its_build_dependencies_as_they_are() {
    for llama in ["", "cuda"] {
        let with = if llama.is_empty() {
            "candle-cuda".to_string()
        } else {
            format!("{llama},candle-cuda")
        };
        let (a, b) = (llama_closure(llama), llama_closure(&with));
        assert!(a.len() > 10, "{a:?}");
        let differ: Vec<_> = a.symmetric_difference(&b).collect();
        assert!(
            differ.is_empty(),
            "with candle-cuda (over {llama:?}) llama-cpp-sys-2's build would start over: {differ:?}"
        );
    }
}
