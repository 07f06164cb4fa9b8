//! Progress output, chosen once per process by the CLI: indicatif's bars on a terminal, a plain
//! line per running bar at a steady interval off one (indicatif draws nothing when stderr is a
//! file or a pipe, so a redirected run would be silent for minutes), nothing with `--quiet`.
//! Every command makes its bars with [`bar`], so they all behave alike; library code never
//! looks at the terminal itself.

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, WeakProgressBar};
use std::io::IsTerminal;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// Where progress goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// Nowhere: `--quiet`, and library callers that never chose.
    Off,
    /// indicatif's bars on stderr, a terminal.
    Bars,
    /// A plain line to stderr for every running bar, every `every`.
    Lines { every: Duration },
}

static OUTPUT: OnceLock<Output> = OnceLock::new();

/// Sets the process's progress output before any bar is made; the first call wins.
pub fn set_output(output: Output) {
    let _ = OUTPUT.set(output);
}

fn output() -> Output {
    OUTPUT.get().copied().unwrap_or(Output::Off)
}

/// Whether the process shows no progress (`--quiet`, or a library caller that never chose):
/// what a child program that prints its own progress is told.
pub fn is_off() -> bool {
    output() == Output::Off
}

/// Overrides the interval of plain lines, in seconds (tests set it small).
pub const INTERVAL_VAR: &str = "LITEVLA_PROGRESS_INTERVAL_SECS";

/// Often enough that a log shows a stage is alive long before anyone wonders whether it hung,
/// seldom enough that a 16-minute pretraining writes about a hundred lines, not thousands.
const DEFAULT_INTERVAL: Duration = Duration::from_secs(10);

/// The command line's choice: off when `quiet`, bars when stderr is a terminal, else plain
/// lines every [`INTERVAL_VAR`] seconds (10 by default).
pub fn choose(quiet: bool) -> Output {
    if quiet {
        return Output::Off;
    }
    if std::io::stderr().is_terminal() {
        return Output::Bars;
    }
    let every = match std::env::var(INTERVAL_VAR) {
        Err(_) => DEFAULT_INTERVAL,
        Ok(s) => match s.trim().parse::<f64>().map(Duration::try_from_secs_f64) {
            Ok(Ok(d)) if !d.is_zero() => d,
            _ => {
                tracing::warn!(
                    "{INTERVAL_VAR}={s:?} is not a positive number of seconds; using 10"
                );
                DEFAULT_INTERVAL
            }
        },
    };
    Output::Lines { every }
}

/// A bar over `len` `unit`s (0 when the length comes later, by `set_length`), called `what` in
/// plain lines. The caller styles it for the terminal.
pub fn bar(len: u64, what: &str, unit: &str) -> ProgressBar {
    match output() {
        Output::Bars => ProgressBar::new(len),
        Output::Off => ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::hidden()),
        Output::Lines { every } => {
            // Hidden, but it keeps counting; a thread of its own reads it, so a line comes
            // even while a long step holds the caller.
            let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::hidden());
            let (weak, what, unit) = (bar.downgrade(), what.to_string(), unit.to_string());
            // Progress is best effort: a thread that cannot start costs the lines only.
            let _ = std::thread::Builder::new()
                .name("progress".into())
                .spawn(move || report_every(every, &weak, &what, &unit));
            bar
        }
    }
}

/// How often a line's thread looks at its bar: a new phase of the bar is noticed, and a
/// finished bar's thread ends, within this.
const LOOK: Duration = Duration::from_millis(250);

/// Prints `weak`'s line every `every` until the bar is finished or dropped.
fn report_every(every: Duration, weak: &WeakProgressBar, what: &str, unit: &str) {
    // Counted from the first look, not from the bar's making: a resumed run's jump to its
    // checkpoint's step, set right after, is not speed.
    let mut rate: Option<Rate> = None;
    let mut next = Instant::now() + every;
    loop {
        std::thread::sleep(LOOK.min(next.saturating_duration_since(Instant::now())));
        let Some(bar) = weak.upgrade() else { return };
        if bar.is_finished() {
            return;
        }
        let (now, pos, len) = (Instant::now(), bar.position(), bar.length());
        let per_sec = rate
            .get_or_insert_with(|| Rate::new(now, pos, len))
            .observe(now, pos, len);
        if now < next {
            continue;
        }
        next += every;
        let message = bar.message();
        let snapshot = Snapshot {
            pos,
            len,
            per_sec,
            elapsed: bar.elapsed(),
            message: if message == what { "" } else { &message },
        };
        eprintln!("{}", line(what, unit, &snapshot));
    }
}

/// The average rate of a bar's current phase. An average, unlike indicatif's decaying
/// estimate, does not sink towards zero during one long step or episode, so the ETA it gives
/// stays sane. A bar reused for the next part of the work (its position going back, its length
/// changing) starts a new phase.
struct Rate {
    since: Instant,
    from: u64,
    last: u64,
    len: Option<u64>,
}

impl Rate {
    fn new(now: Instant, pos: u64, len: Option<u64>) -> Self {
        Rate {
            since: now,
            from: pos,
            last: pos,
            len,
        }
    }

    /// Units a second, given what the bar says at `now`; 0 before any progress.
    fn observe(&mut self, now: Instant, pos: u64, len: Option<u64>) -> f64 {
        if pos < self.last || len != self.len {
            *self = Rate::new(now, pos, len);
        }
        self.last = pos;
        let secs = now.saturating_duration_since(self.since).as_secs_f64();
        if pos > self.from && secs > 0.0 {
            (pos - self.from) as f64 / secs
        } else {
            0.0
        }
    }
}

/// A group of bars drawn together on a terminal; off one, each bar's own lines report.
pub fn multi() -> MultiProgress {
    match output() {
        Output::Bars => MultiProgress::new(),
        _ => MultiProgress::with_draw_target(ProgressDrawTarget::hidden()),
    }
}

/// Prints `text` on a line of its own when progress goes to plain lines: what a terminal's bar
/// says by its message (the demo's stage starts and ends).
pub fn note(text: impl std::fmt::Display) {
    if matches!(output(), Output::Lines { .. }) {
        eprintln!("{text}");
    }
}

/// What a plain line says of a bar.
struct Snapshot<'a> {
    pos: u64,
    /// `None` (or 0, before the caller sets it) while unknown.
    len: Option<u64>,
    per_sec: f64,
    elapsed: Duration,
    message: &'a str,
}

/// `fine-tune: 40/80 steps (50%), 2.31 steps/s, elapsed 17s, ETA 17s | loss 0.5210`.
fn line(what: &str, unit: &str, s: &Snapshot) -> String {
    let rate = if s.per_sec >= 1.0 {
        format!("{} {unit}/s", significant(s.per_sec))
    } else if s.per_sec > 0.0 {
        // Slow steps read better as time each than as 0.12 steps/s.
        format!("{} s each", significant(1.0 / s.per_sec))
    } else {
        "no rate yet".to_string()
    };
    let mut out = match s.len.filter(|&n| n > 0) {
        Some(len) => {
            let left = len.saturating_sub(s.pos);
            let eta = if left == 0 {
                clock(Duration::ZERO)
            } else if s.per_sec > 0.0 {
                Duration::try_from_secs_f64(left as f64 / s.per_sec).map_or("-".into(), clock)
            } else {
                "-".into()
            };
            format!(
                "{what}: {}/{len} {unit} ({}%), {rate}, elapsed {}, ETA {eta}",
                s.pos,
                (100 * s.pos.min(len)) / len,
                clock(s.elapsed)
            )
        }
        None => format!(
            "{what}: {} {unit}, {rate}, elapsed {}",
            s.pos,
            clock(s.elapsed)
        ),
    };
    if !s.message.is_empty() {
        out.push_str(" | ");
        out.push_str(s.message);
    }
    out
}

/// Three significant digits, at most two decimals: 123, 12.3, 1.23.
fn significant(x: f64) -> String {
    match x {
        x if x >= 100.0 => format!("{x:.0}"),
        x if x >= 10.0 => format!("{x:.1}"),
        x => format!("{x:.2}"),
    }
}

/// 17s, 2m05s, 1h02m.
pub(crate) fn clock(d: Duration) -> String {
    let s = d.as_secs();
    match s {
        s if s < 60 => format!("{s}s"),
        s if s < 3600 => format!("{}m{:02}s", s / 60, s % 60),
        s => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snap(pos: u64, len: Option<u64>, per_sec: f64, secs: u64) -> Snapshot<'static> {
        Snapshot {
            pos,
            len,
            per_sec,
            elapsed: Duration::from_secs(secs),
            message: "",
        }
    }

    #[test]
    fn a_line_has_the_count_the_rate_and_the_eta() {
        assert_eq!(
            line("fine-tune", "steps", &snap(40, Some(80), 2.5, 17)),
            "fine-tune: 40/80 steps (50%), 2.50 steps/s, elapsed 17s, ETA 16s"
        );
        // 960 frames left at 12.3 a second: 78 s.
        assert_eq!(
            line("validate", "frames", &snap(40, Some(1000), 12.3, 125)),
            "validate: 40/1000 frames (4%), 12.3 frames/s, elapsed 2m05s, ETA 1m18s"
        );
    }

    #[test]
    fn slow_work_reads_as_seconds_each() {
        // One step every 8 s: 1780 steps left are 3 h 57 min.
        assert_eq!(
            line("pretrain", "steps", &snap(20, Some(1800), 0.125, 160)),
            "pretrain: 20/1800 steps (1%), 8.00 s each, elapsed 2m40s, ETA 3h57m"
        );
    }

    #[test]
    fn no_rate_no_length_and_a_message() {
        assert_eq!(
            line("sim", "episodes", &snap(0, Some(24), 0.0, 3)),
            "sim: 0/24 episodes (0%), no rate yet, elapsed 3s, ETA -"
        );
        assert_eq!(
            line("import", "frames", &snap(1500, None, 250.0, 6)),
            "import: 1500 frames, 250 frames/s, elapsed 6s"
        );
        let s = Snapshot {
            message: "loss 0.5210",
            ..snap(80, Some(80), 3.0, 30)
        };
        assert_eq!(
            line("fine-tune", "steps", &s),
            "fine-tune: 80/80 steps (100%), 3.00 steps/s, elapsed 30s, ETA 0s | loss 0.5210"
        );
    }

    #[test]
    fn the_rate_averages_a_phase_and_restarts_with_the_next() {
        let t0 = Instant::now();
        let at = |secs| t0 + Duration::from_secs(secs);
        // First seen at step 100 (a resumed run): only what this run did counts.
        let mut r = Rate::new(t0, 100, Some(200));
        assert_eq!(r.observe(t0, 100, Some(200)), 0.0);
        assert_eq!(r.observe(at(10), 120, Some(200)), 2.0);
        // A long step: the average falls slowly, not towards zero.
        assert_eq!(r.observe(at(20), 120, Some(200)), 1.0);
        // The bar set to a new length (the next part of the work) starts over.
        assert_eq!(r.observe(at(30), 0, Some(40)), 0.0);
        assert_eq!(r.observe(at(34), 8, Some(40)), 2.0);
        // And so does a position going back under the same length.
        assert_eq!(r.observe(at(40), 3, Some(40)), 0.0);
        assert_eq!(r.observe(at(41), 4, Some(40)), 1.0);
    }

    #[test]
    fn clock_shows_the_two_largest_units() {
        assert_eq!(clock(Duration::from_millis(59_999)), "59s");
        assert_eq!(clock(Duration::from_secs(60)), "1m00s");
        assert_eq!(clock(Duration::from_secs(3725)), "1h02m");
    }
}
