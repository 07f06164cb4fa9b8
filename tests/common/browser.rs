//! Report pages checked in a real browser: headless Chromium loads each page from disk,
//! renders it to PNG, and its console must hold nothing but the page's own line saying every
//! image decoded ("litevla-report: N/N images loaded"). Without Chromium the checks skip with
//! a line, except under CI, where .ci/run installs Debian's chromium and a missing one fails.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `LITEVLA_CHROMIUM`, else the first of Debian's and the usual names on PATH.
pub fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("LITEVLA_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .flat_map(|name| std::env::split_paths(&path).map(move |d| d.join(name)))
        .find(|p| p.is_file())
}

/// The browser, or `None` after saying why the browser checks skip (a failure under CI).
pub fn chromium_or_skip() -> Option<PathBuf> {
    let found = chromium();
    if found.is_none() {
        assert!(
            !super::ci(),
            "CI=true but no chromium on PATH (nor LITEVLA_CHROMIUM): .ci/run installs Debian's chromium"
        );
        eprintln!("skipping the browser checks: no chromium on PATH (set LITEVLA_CHROMIUM)");
    }
    found
}

/// Renders `page` to `png` (a 1200 px wide window, `height` tall) and checks what the console
/// said; returns how many images the page had. Panics with the console's lines otherwise.
pub fn render_and_check(browser: &Path, page: &Path, png: &Path, height: u32) -> usize {
    let profile = tempfile::tempdir().unwrap();
    let page = page.canonicalize().unwrap();
    // The flags the machine notes give for a closed network: no background connections.
    let out = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            "--enable-logging=stderr",
            "--v=0",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg(format!("--window-size=1200,{height}"))
        .arg(format!("--screenshot={}", png.display()))
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("chromium runs");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "chromium failed on {}: {}\n{log}",
        page.display(),
        out.status
    );
    // Chromium logs every console message (errors, uncaught exceptions, logs) as a CONSOLE line.
    let console: Vec<&str> = log.lines().filter(|l| l.contains(":CONSOLE")).collect();
    let ours: Vec<&str> = console
        .iter()
        .filter_map(|l| l.split("\"litevla-report: ").nth(1))
        .collect();
    assert_eq!(
        (ours.len(), console.len()),
        (1, 1),
        "{}: the console should hold only the page's own check line:\n{}",
        page.display(),
        console.join("\n")
    );
    let counts = ours[0].split(' ').next().unwrap();
    let (loaded, total) = counts.split_once('/').unwrap();
    assert_eq!(
        loaded,
        total,
        "{}: images that did not load",
        page.display()
    );
    let img = image::open(png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
    assert_eq!(img.width(), 1200);
    total.parse().unwrap()
}
