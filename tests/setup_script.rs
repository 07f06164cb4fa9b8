//! `scripts/setup.sh --find-libclang` finds libclang the way clang-sys (bindgen's loader) does,
//! on fake library trees: a Debian image with only LLVM's libclang-cpp has none (setup must
//! install libclang-dev), a versioned `libclang-14.so` counts, and LIBCLANG_PATH wins.

use std::path::Path;
use std::process::Command;

/// The library setup.sh reports under the fake root `root`, or None when it finds none.
fn find(root: &Path, libclang_path: Option<&Path>) -> Option<String> {
    let mut c = Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/setup.sh"));
    c.arg("--find-libclang")
        .env("SETUP_ROOT", root)
        .env_remove("LIBCLANG_PATH")
        .env_remove("LLVM_CONFIG_PATH");
    if let Some(p) = libclang_path {
        c.env("LIBCLANG_PATH", p);
    }
    let o = c.output().expect("run scripts/setup.sh");
    let out = String::from_utf8_lossy(&o.stdout).trim().to_string();
    match o.status.code() {
        Some(0) => Some(out),
        Some(1) => {
            assert!(out.is_empty(), "no libclang, yet it printed {out:?}");
            None
        }
        c => panic!("setup.sh --find-libclang exited {c:?}: {o:?}"),
    }
}

fn touch(root: &Path, rel: &str) -> std::path::PathBuf {
    let p = root.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(&p, b"").unwrap();
    p
}

#[test]
fn libclang_cpp_alone_is_not_libclang() {
    let t = tempfile::tempdir().unwrap();
    touch(t.path(), "usr/lib/llvm-14/lib/libclang-cpp.so.14");
    touch(t.path(), "usr/lib/x86_64-linux-gnu/libclang-cpp.so.14");
    touch(t.path(), "usr/lib/llvm-14/lib/libclang-cpp.so");
    assert_eq!(find(t.path(), None), None);
}

#[test]
fn versioned_and_plain_names_are_found() {
    let t = tempfile::tempdir().unwrap();
    touch(t.path(), "usr/lib/x86_64-linux-gnu/libclang-cpp.so.14");
    let lib = touch(t.path(), "usr/lib/llvm-14/lib/libclang-14.so");
    assert_eq!(find(t.path(), None), Some(lib.display().to_string()));

    let t = tempfile::tempdir().unwrap();
    let lib = touch(t.path(), "usr/lib/x86_64-linux-gnu/libclang-14.so.14.0.6");
    assert_eq!(find(t.path(), None), Some(lib.display().to_string()));

    let t = tempfile::tempdir().unwrap();
    let lib = touch(t.path(), "usr/lib/llvm-16/lib/libclang.so.1");
    assert_eq!(find(t.path(), None), Some(lib.display().to_string()));
}

#[test]
fn libclang_path_is_taken_as_a_folder_or_a_file() {
    let t = tempfile::tempdir().unwrap();
    touch(t.path(), "usr/lib/llvm-14/lib/libclang-cpp.so.14");
    let own = touch(t.path(), "opt/llvm/lib/libclang.so");
    let dir = own.parent().unwrap();
    assert_eq!(find(t.path(), Some(dir)), Some(own.display().to_string()));
    assert_eq!(find(t.path(), Some(&own)), Some(own.display().to_string()));
    // A LIBCLANG_PATH that holds only libclang-cpp finds nothing there, and nothing elsewhere
    // under this root either.
    let cpp_only = touch(t.path(), "opt/cpp/libclang-cpp.so.14");
    assert_eq!(find(t.path(), Some(cpp_only.parent().unwrap())), None);
    assert_eq!(find(t.path(), Some(&cpp_only)), None);
}
