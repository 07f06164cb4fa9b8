//! Small SVG charts for reports (loss curves, histograms, scatter plots, sweeps): plain
//! text, no plotting dependency, readable in any browser.

use std::fmt::Write;

const W: f64 = 640.0;
const H: f64 = 360.0;
const M: f64 = 48.0;
const COLORS: [&str; 4] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"];

/// One named series of (x, y) points.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: Vec<(f64, f64)>,
}

/// Axis range covering `values`, never empty.
fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    (lo, hi)
}

struct Frame {
    x: (f64, f64),
    y: (f64, f64),
    svg: String,
}

impl Frame {
    fn new(title: &str, xlabel: &str, ylabel: &str, x: (f64, f64), y: (f64, f64)) -> Self {
        let mut svg = format!(
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif"><rect width="100%" height="100%" fill="white"/>"#
        );
        let (b, r) = (H - M, W - M);
        let _ = write!(
            svg,
            r#"<text x="{M}" y="20" font-size="14">{}</text><line x1="{M}" y1="{b}" x2="{r}" y2="{b}" stroke="black"/><line x1="{M}" y1="{M}" x2="{M}" y2="{b}" stroke="black"/>"#,
            escape(title)
        );
        let _ = write!(
            svg,
            r#"<text x="{}" y="{}" font-size="12" text-anchor="middle">{}</text><text x="14" y="{}" font-size="12" transform="rotate(-90 14 {})" text-anchor="middle">{}</text>"#,
            W / 2.0,
            H - 8.0,
            escape(xlabel),
            H / 2.0,
            H / 2.0,
            escape(ylabel)
        );
        for (v, px, anchor) in [(x.0, M, "start"), (x.1, r, "end")] {
            let _ = write!(
                svg,
                r#"<text x="{px}" y="{}" font-size="10" text-anchor="{anchor}">{}</text>"#,
                b + 14.0,
                tick(v)
            );
        }
        for (v, py) in [(y.0, b), (y.1, M)] {
            let _ = write!(
                svg,
                r#"<text x="{}" y="{py}" font-size="10" text-anchor="end">{}</text>"#,
                M - 4.0,
                tick(v)
            );
        }
        Frame { x, y, svg }
    }

    fn px(&self, x: f64) -> f64 {
        M + (W - 2.0 * M) * (x - self.x.0) / (self.x.1 - self.x.0)
    }

    fn py(&self, y: f64) -> f64 {
        H - M - (H - 2.0 * M) * (y - self.y.0) / (self.y.1 - self.y.0)
    }

    fn legend(&mut self, names: &[&str]) {
        if names.len() < 2 {
            return;
        }
        for (i, name) in names.iter().enumerate() {
            let y = M + 14.0 * i as f64;
            let _ = write!(
                self.svg,
                r#"<rect x="{}" y="{}" width="10" height="10" fill="{}"/><text x="{}" y="{}" font-size="11">{}</text>"#,
                W - M - 150.0,
                y - 9.0,
                COLORS[i % COLORS.len()],
                W - M - 135.0,
                y,
                escape(name)
            );
        }
    }

    fn finish(mut self) -> String {
        self.svg.push_str("</svg>\n");
        self.svg
    }
}

fn tick(v: f64) -> String {
    if v != 0.0 && (v.abs() >= 1e4 || v.abs() < 1e-2) {
        format!("{v:.2e}")
    } else {
        format!("{v:.3}")
    }
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// Lines through each series' points (loss curves, success against latency), with markers.
pub fn line_chart(title: &str, xlabel: &str, ylabel: &str, series: &[Series]) -> String {
    let all = || series.iter().flat_map(|s| s.points.iter());
    let mut f = Frame::new(
        title,
        xlabel,
        ylabel,
        range(all().map(|p| p.0)),
        range(all().map(|p| p.1).chain([0.0])),
    );
    for (i, s) in series.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let pts: Vec<String> = s
            .points
            .iter()
            .map(|&(x, y)| format!("{:.1},{:.1}", f.px(x), f.py(y)))
            .collect();
        let _ = write!(
            f.svg,
            r#"<polyline fill="none" stroke="{color}" stroke-width="1.5" points="{}"/>"#,
            pts.join(" ")
        );
        if s.points.len() <= 40 {
            for &(x, y) in &s.points {
                let _ = write!(
                    f.svg,
                    r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{color}"/>"#,
                    f.px(x),
                    f.py(y)
                );
            }
        }
    }
    f.legend(&series.iter().map(|s| s.name).collect::<Vec<_>>());
    f.finish()
}

/// Points only, with the y = x diagonal (reference against candidate).
pub fn scatter(title: &str, xlabel: &str, ylabel: &str, series: &[Series]) -> String {
    let all = || series.iter().flat_map(|s| s.points.iter());
    let r = range(all().flat_map(|p| [p.0, p.1]));
    let mut f = Frame::new(title, xlabel, ylabel, r, r);
    let _ = write!(
        f.svg,
        "<line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#999\" stroke-dasharray=\"4\"/>",
        f.px(r.0),
        f.py(r.0),
        f.px(r.1),
        f.py(r.1)
    );
    for (i, s) in series.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        for &(x, y) in &s.points {
            let _ = write!(
                f.svg,
                r#"<circle cx="{:.1}" cy="{:.1}" r="2.5" fill="{color}" fill-opacity="0.6"/>"#,
                f.px(x),
                f.py(y)
            );
        }
    }
    f.legend(&series.iter().map(|s| s.name).collect::<Vec<_>>());
    f.finish()
}

/// Bars of `counts` over equal-width bins starting at `lo` (histograms).
pub fn histogram(
    title: &str,
    xlabel: &str,
    lo: f64,
    width: f64,
    series: &[(&str, Vec<u64>)],
) -> String {
    let nbins = series.iter().map(|s| s.1.len()).max().unwrap_or(1).max(1);
    let max = series
        .iter()
        .flat_map(|s| s.1.iter())
        .copied()
        .max()
        .unwrap_or(1)
        .max(1);
    let mut f = Frame::new(
        title,
        xlabel,
        "count",
        (lo, lo + width * nbins as f64),
        (0.0, max as f64),
    );
    let k = series.len().max(1) as f64;
    for (i, (_, counts)) in series.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        for (b, &c) in counts.iter().enumerate() {
            let x0 = f.px(lo + width * b as f64);
            let bw = (f.px(lo + width * (b + 1) as f64) - x0) / k;
            let y = f.py(c as f64);
            let _ = write!(
                f.svg,
                r#"<rect x="{:.1}" y="{y:.1}" width="{:.1}" height="{:.1}" fill="{color}"/>"#,
                x0 + bw * i as f64,
                bw.max(0.5),
                (H - M - y).max(0.0)
            );
        }
    }
    f.legend(&series.iter().map(|s| s.0).collect::<Vec<_>>());
    f.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_are_closed_svg_with_one_mark_per_point() {
        let s = [Series {
            name: "a <b>",
            points: vec![(0.0, 1.0), (1.0, 2.0), (2.0, 0.5)],
        }];
        let line = line_chart("t", "x", "y", &s);
        assert!(line.starts_with("<svg") && line.ends_with("</svg>\n"));
        assert_eq!(line.matches("<circle").count(), 3);
        let sc = scatter("t", "x", "y", &s);
        assert_eq!(sc.matches("<circle").count(), 3);
        let h = histogram("t", "x", 0.0, 1.0, &[("a", vec![1, 0, 4]), ("b", vec![2])]);
        // One rect for the background, one per bar, one legend swatch per series.
        assert_eq!(h.matches("<rect").count(), 1 + 4 + 2);
        // Legends (drawn for two or more series) escape markup.
        let two = [
            Series {
                name: "a <b>",
                points: vec![(0.0, 1.0)],
            },
            Series {
                name: "c",
                points: vec![(1.0, 0.0)],
            },
        ];
        let svg = line_chart("t", "x", "y", &two);
        assert!(svg.contains("a &lt;b&gt;") && !svg.contains("<b>"));
    }

    #[test]
    fn degenerate_ranges_still_draw() {
        assert_eq!(range([3.0, 3.0].into_iter()), (2.5, 3.5));
        assert_eq!(range(std::iter::empty()), (0.0, 1.0));
        assert_eq!(range([f64::NAN, 1.0, 2.0].into_iter()), (1.0, 2.0));
    }
}
