//! One self-contained HTML page per run: the verdict first, then tables, charts inline as SVG
//! and images as data URIs, styled by inline CSS. Nothing is fetched at view time.
//!
//! A short script reports, in the browser console, every image that did not decode and how
//! many did ("litevla-report: 5/5 images loaded"), so a headless browser can check a page.

use base64::Engine;
use plotters::style::RGBColor;
use std::fmt::Write;
use std::path::Path;

use crate::Result;

/// How the verdict reads: a gate that passed, one that failed, or a run with no gate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tone {
    Pass,
    Fail,
    Info,
}

/// A frame (or any picture) with lines of text under it.
pub struct Card {
    pub png: Vec<u8>,
    pub alt: String,
    pub lines: Vec<String>,
}

pub struct Page {
    title: String,
    verdict: Option<(Tone, String)>,
    body: String,
}

/// `text` with HTML's special characters escaped.
pub fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn data_uri(png: &[u8]) -> String {
    format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(png)
    )
}

const STYLE: &str = "
body { font-family: system-ui, 'DejaVu Sans', sans-serif; margin: 2rem auto; max-width: 1100px; padding: 0 1rem; color: #222; line-height: 1.45; }
h1 { font-size: 1.5rem; margin-bottom: .4rem; }
h2 { font-size: 1.15rem; margin-top: 2rem; border-bottom: 1px solid #ddd; padding-bottom: .2rem; }
.verdict { font-size: 1.1rem; padding: .7rem 1rem; border-radius: 6px; margin: 1rem 0; }
.verdict.pass { background: #e6f4ea; border-left: 6px solid #2ca02c; }
.verdict.fail { background: #fdecea; border-left: 6px solid #d62728; }
.verdict.info { background: #eef3fb; border-left: 6px solid #1f77b4; }
table { border-collapse: collapse; margin: .6rem 0; font-size: .9rem; }
th, td { border: 1px solid #d5d5d5; padding: .25rem .55rem; text-align: right; }
th { background: #f4f4f4; } td:first-child, th:first-child { text-align: left; }
figure { margin: 1rem 0; } figure svg, figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: .85rem; color: #555; }
.cards { display: flex; flex-wrap: wrap; gap: 1rem; }
.card { width: 300px; font-size: .85rem; } .card img { width: 300px; image-rendering: pixelated; }
.key span { display: inline-block; width: .9em; height: .9em; margin: 0 .3em 0 .8em; vertical-align: -.1em; }
pre { background: #f6f6f6; padding: .6rem; overflow-x: auto; font-size: .85rem; }
img.broken { outline: 3px solid #d62728; }
";

const CHECK: &str = "addEventListener('load', () => {
  const imgs = Array.from(document.images);
  const bad = imgs.filter(i => !i.complete || i.naturalWidth === 0);
  for (const i of bad) { i.classList.add('broken'); console.error('image did not load: ' + i.alt); }
  console.log('litevla-report: ' + (imgs.length - bad.length) + '/' + imgs.length + ' images loaded');
});";

impl Page {
    pub fn new(title: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            verdict: None,
            body: String::new(),
        }
    }

    /// The one sentence a reader sees first: pass or fail and why.
    pub fn verdict(&mut self, tone: Tone, sentence: impl AsRef<str>) -> &mut Self {
        self.verdict = Some((tone, sentence.as_ref().to_string()));
        self
    }

    pub fn section(&mut self, heading: &str) -> &mut Self {
        let _ = writeln!(self.body, "<h2>{}</h2>", escape(heading));
        self
    }

    pub fn text(&mut self, text: &str) -> &mut Self {
        let _ = writeln!(self.body, "<p>{}</p>", escape(text));
        self
    }

    /// A paragraph of trusted markup (links, emphasis) built by the caller.
    pub fn html(&mut self, html: &str) -> &mut Self {
        let _ = writeln!(self.body, "<p>{html}</p>");
        self
    }

    pub fn code(&mut self, text: &str) -> &mut Self {
        let _ = writeln!(self.body, "<pre>{}</pre>", escape(text));
        self
    }

    /// A colour key: (colour, what it means).
    pub fn key(&mut self, items: &[(RGBColor, &str)]) -> &mut Self {
        self.body.push_str("<p class=\"key\">");
        for (RGBColor(r, g, b), label) in items {
            let _ = write!(
                self.body,
                "<span style=\"background:#{r:02x}{g:02x}{b:02x}\"></span>{}",
                escape(label)
            );
        }
        self.body.push_str("</p>\n");
        self
    }

    pub fn table<S: AsRef<str>>(&mut self, head: &[&str], rows: &[Vec<S>]) -> &mut Self {
        self.body.push_str("<table><tr>");
        for h in head {
            let _ = write!(self.body, "<th>{}</th>", escape(h));
        }
        self.body.push_str("</tr>\n");
        for row in rows {
            self.body.push_str("<tr>");
            for cell in row {
                let _ = write!(self.body, "<td>{}</td>", escape(cell.as_ref()));
            }
            self.body.push_str("</tr>\n");
        }
        self.body.push_str("</table>\n");
        self
    }

    /// A chart inline (its SVG markup), with a caption.
    pub fn chart(&mut self, svg: &str, caption: &str) -> &mut Self {
        let svg = svg.trim_start_matches(|c| c != '<');
        let svg = if svg.starts_with("<?xml") {
            svg.split_once("?>").map_or(svg, |(_, rest)| rest)
        } else {
            svg
        };
        let _ = writeln!(
            self.body,
            "<figure>{svg}<figcaption>{}</figcaption></figure>",
            escape(caption)
        );
        self
    }

    pub fn image(&mut self, png: &[u8], alt: &str, caption: &str) -> &mut Self {
        let _ = writeln!(
            self.body,
            "<figure><img alt=\"{}\" src=\"{}\"><figcaption>{}</figcaption></figure>",
            escape(alt),
            data_uri(png),
            escape(caption)
        );
        self
    }

    pub fn cards(&mut self, cards: &[Card]) -> &mut Self {
        self.body.push_str("<div class=\"cards\">\n");
        for c in cards {
            let _ = write!(
                self.body,
                "<div class=\"card\"><img alt=\"{}\" src=\"{}\">",
                escape(&c.alt),
                data_uri(&c.png)
            );
            for l in &c.lines {
                let _ = write!(self.body, "<div>{}</div>", escape(l));
            }
            self.body.push_str("</div>\n");
        }
        self.body.push_str("</div>\n");
        self
    }

    /// Links to other pages: (relative href, label, what it holds).
    pub fn links(&mut self, items: &[(String, String, String)]) -> &mut Self {
        self.body.push_str("<ul>\n");
        for (href, label, note) in items {
            let _ = writeln!(
                self.body,
                "<li><a href=\"{}\">{}</a> {}</li>",
                escape(href),
                escape(label),
                escape(note)
            );
        }
        self.body.push_str("</ul>\n");
        self
    }

    pub fn render(&self) -> String {
        let verdict = self.verdict.as_ref().map_or(String::new(), |(tone, s)| {
            let (class, word) = match tone {
                Tone::Pass => ("pass", "PASS: "),
                Tone::Fail => ("fail", "FAIL: "),
                Tone::Info => ("info", ""),
            };
            format!(
                "<div class=\"verdict {class}\"><strong>{word}</strong>{}</div>\n",
                escape(s)
            )
        });
        format!(
            "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
             <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
             <title>{title}</title><style>{STYLE}</style></head>\n<body>\n<h1>{title}</h1>\n{verdict}{}\
             <p style=\"color:#777;font-size:.8rem\">litevla {}</p>\n<script>{CHECK}</script>\n</body></html>\n",
            self.body,
            env!("CARGO_PKG_VERSION"),
            title = escape(&self.title),
        )
    }

    /// Writes the page to `path` atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::fsutil::write_atomic(path, self.render().as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_page_puts_the_verdict_first_and_escapes_what_it_is_given() {
        let mut p = Page::new("drift <q4>");
        p.section("Drift")
            .table(&["a", "b"], &[vec!["1 < 2".to_string(), "x".into()]])
            .chart("<?xml version=\"1.0\"?><svg></svg>", "c")
            .image(&[1, 2, 3], "frame \"7\"", "cap")
            .key(&[(RGBColor(44, 160, 44), "demonstration")]);
        p.verdict(Tone::Fail, "p99 angular_z 0.4 > 0.1");
        let html = p.render();
        let verdict = html.find("class=\"verdict fail\"").unwrap();
        assert!(verdict < html.find("<h2>Drift").unwrap());
        assert!(html.contains("<title>drift &lt;q4&gt;</title>"));
        assert!(html.contains("<td>1 &lt; 2</td>"));
        assert!(
            html.contains("<figure><svg></svg>"),
            "the XML prolog is dropped inline"
        );
        assert!(html.contains("alt=\"frame &quot;7&quot;\" src=\"data:image/png;base64,AQID\""));
        assert!(html.contains("background:#2ca02c\"></span>demonstration"));
        assert!(
            !html.contains("http://") && !html.contains("https://"),
            "nothing fetched"
        );
    }
}
