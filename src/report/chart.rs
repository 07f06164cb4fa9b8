// Long file: the chart kinds (line, histogram, bars, heat map) share one legend panel, span and tick code; a quarter of it is their SVG tests.
//! Charts for reports, drawn with plotters as SVG (text stays text, laid out by the browser or
//! by resvg for the PNG twin). Every chart keeps its legend in a panel beside the plot, so a
//! legend never covers a series, and labels its ticks from the axis' own span (integers for
//! steps and counts, as many decimals as the span needs otherwise).

use crate::{Error, Result};
use plotters::chart::DualCoordChartContext;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::element::{Drawable, PointCollection};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

const WIDTH: u32 = 780;
const HEIGHT: u32 = 420;
const FONT: &str = "sans-serif";
const GRID: RGBColor = RGBColor(225, 225, 225);
const GRID_FINE: RGBColor = RGBColor(243, 243, 243);
/// Series colours (matplotlib's first five): told apart by colour and by marker shape.
pub const PALETTE: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
];

/// One axis: its label (with the unit), whether its values are whole numbers (steps, counts),
/// and an optional fixed range (otherwise the data's, padded).
#[derive(Debug, Clone)]
pub struct Axis {
    pub label: String,
    pub integer: bool,
    pub range: Option<(f64, f64)>,
}

impl Axis {
    pub fn new(label: impl Into<String>) -> Self {
        Self {
            label: label.into(),
            integer: false,
            range: None,
        }
    }

    pub fn integer(mut self) -> Self {
        self.integer = true;
        self
    }

    pub fn range(mut self, lo: f64, hi: f64) -> Self {
        self.range = Some((lo, hi));
        self
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Marker {
    None,
    Circle,
    Triangle,
    Square,
    Cross,
}

impl Marker {
    /// A distinct shape per series index, so series differ without colour too.
    pub fn nth(i: usize) -> Self {
        [Self::Circle, Self::Triangle, Self::Square, Self::Cross][i % 4]
    }
}

/// A named series of (x, y) points.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub marker: Marker,
    /// Joined by a line (curves, sweeps) or points only (scatter).
    pub line: bool,
    /// Plotted against the right-hand axis.
    pub secondary: bool,
}

impl Series {
    pub fn line(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
            marker: Marker::None,
            line: true,
            secondary: false,
        }
    }

    pub fn points(name: impl Into<String>, points: Vec<(f64, f64)>, marker: Marker) -> Self {
        Self {
            name: name.into(),
            points,
            marker,
            line: false,
            secondary: false,
        }
    }

    pub fn marker(mut self, marker: Marker) -> Self {
        self.marker = marker;
        self
    }

    pub fn on_secondary(mut self) -> Self {
        self.secondary = true;
        self
    }

    /// The marker drawn: a line of a single point (one evaluation so far) gets a circle.
    fn shown_marker(&self) -> Marker {
        match self.marker {
            Marker::None if self.line && self.points.len() == 1 => Marker::Circle,
            m => m,
        }
    }
}

/// Lines and/or points against one or two y axes.
#[derive(Debug, Clone)]
pub struct LineChart {
    pub title: String,
    pub x: Axis,
    pub y: Axis,
    pub y2: Option<Axis>,
    pub series: Vec<Series>,
    /// Horizontal reference lines on the primary axis (a threshold, a baseline), in the legend.
    pub hlines: Vec<(String, f64)>,
}

/// Bars of counts over equal-width bins starting at `lo`, with labelled vertical marks (p50,
/// p99) drawn over them.
#[derive(Debug, Clone)]
pub struct Histogram {
    pub title: String,
    pub x: Axis,
    pub lo: f64,
    pub width: f64,
    pub series: Vec<(String, Vec<u64>)>,
    pub marks: Vec<(String, f64)>,
}

/// Horizontal bars, one per label, with an optional threshold line.
#[derive(Debug, Clone)]
pub struct Bars {
    pub title: String,
    pub x: Axis,
    pub labels: Vec<String>,
    pub values: Vec<f64>,
    pub threshold: Option<(String, f64)>,
}

fn draw_err(title: &str) -> impl Fn(&dyn std::fmt::Debug) -> Error + '_ {
    move |e| Error::Invalid(format!("drawing the chart \"{title}\": {e:?}"))
}

macro_rules! drawn {
    ($e:expr, $title:expr) => {
        $e.map_err(|e| draw_err($title)(&e))
    };
}

/// The data's span, never empty, padded by 5 % (and to 0 when `from_zero`).
fn span(values: impl Iterator<Item = f64>, from_zero: bool) -> (f64, f64) {
    let (mut lo, mut hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if from_zero {
        lo = lo.min(0.0);
        hi = hi.max(0.0);
    }
    if hi - lo < 1e-12 {
        let pad = (lo.abs() * 0.1).max(0.5);
        return (lo - pad, hi + pad);
    }
    let pad = 0.05 * (hi - lo);
    (
        if from_zero && lo == 0.0 {
            0.0
        } else {
            lo - pad
        },
        hi + pad,
    )
}

/// Tick labels for an axis spanning `lo..hi`: whole numbers only on an integer axis (a tick
/// between two steps gets no label), otherwise the fewest decimals that tell ticks ~1/8 of the
/// span apart.
pub fn tick_formatter(lo: f64, hi: f64, integer: bool) -> impl Fn(&f64) -> String {
    let step = ((hi - lo) / 8.0).abs().max(1e-12);
    let decimals = (-step.log10()).ceil().clamp(0.0, 6.0) as usize;
    let big = lo.abs().max(hi.abs()) >= 1e5;
    move |&v| {
        if integer {
            if (v - v.round()).abs() > 1e-9 {
                return String::new();
            }
            return format!("{}", v.round() as i64);
        }
        if big {
            return format!("{v:.2e}");
        }
        let s = format!("{v:.decimals$}");
        // "-0.00" reads as a bug.
        if s.trim_start_matches('-')
            .chars()
            .all(|c| c == '0' || c == '.')
        {
            s.trim_start_matches('-').to_string()
        } else {
            s
        }
    }
}

/// Draws `pts` as markers of shape `m` through `$obj.$draw(elements)` (a chart's series
/// call, or a drawing area's `draw` per element with `each`).
macro_rules! marks {
    ($obj:ident . $draw:ident, $pts:expr, $m:expr, $color:expr, $grow:expr, $title:expr) => {{
        let (fill, pts, g): (_, _, i32) = ($color.filled(), $pts, $grow);
        match $m {
            Marker::None => Ok(()),
            Marker::Circle => {
                drawn!($obj.$draw(pts.map(|p| Circle::new(p, 4 + g, fill))), $title).map(|_| ())
            }
            Marker::Triangle => drawn!(
                $obj.$draw(pts.map(|p| TriangleMarker::new(p, 6 + g, fill))),
                $title
            )
            .map(|_| ()),
            Marker::Square => drawn!(
                $obj.$draw(pts.map(|p| EmptyElement::at(p)
                    + Rectangle::new([(-4 - g, -4 - g), (4 + g, 4 + g)], fill))),
                $title
            )
            .map(|_| ()),
            Marker::Cross => drawn!(
                $obj.$draw(pts.map(|p| Cross::new(p, 5 + g, $color.stroke_width(2)))),
                $title
            )
            .map(|_| ()),
        }
    }};
}

/// One legend row: a line sample and/or a marker, then the name.
struct Entry {
    name: String,
    color: RGBColor,
    marker: Marker,
    line: bool,
    dashed: bool,
}

/// Splits `root` into the plot and, when there is anything to list, a legend panel sized to
/// the longest name.
fn with_legend<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    entries: &[Entry],
) -> (DrawingArea<DB, Shift>, Option<DrawingArea<DB, Shift>>) {
    if entries.is_empty() {
        return (root.clone(), None);
    }
    let longest = entries
        .iter()
        .map(|e| e.name.chars().count())
        .max()
        .unwrap_or(0) as u32;
    let w = (52 + 7 * longest).clamp(110, 300);
    let (plot, side) = root.split_horizontally(WIDTH - w);
    (plot, Some(side))
}

fn draw_legend<DB: DrawingBackend>(
    side: &DrawingArea<DB, Shift>,
    entries: &[Entry],
    title: &str,
) -> Result<()> {
    for (i, e) in entries.iter().enumerate() {
        let y = 52 + 22 * i as i32;
        if e.line {
            let style = e.color.stroke_width(2);
            if e.dashed {
                for x in (4..36).step_by(8) {
                    drawn!(
                        side.draw(&PathElement::new(vec![(x, y), (x + 5, y)], style)),
                        title
                    )?;
                }
            } else {
                drawn!(
                    side.draw(&PathElement::new(vec![(4, y), (36, y)], style)),
                    title
                )?;
            }
        }
        // A drawing area draws one element at a time; the legend's series of one.
        struct One<'a, DB: DrawingBackend>(&'a DrawingArea<DB, Shift>);
        impl<DB: DrawingBackend> One<'_, DB> {
            fn each<E>(
                &self,
                mut it: impl Iterator<Item = E>,
            ) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>>
            where
                for<'b> &'b E: PointCollection<'b, (i32, i32)>,
                E: Drawable<DB>,
            {
                it.try_for_each(|e| self.0.draw(&e))
            }
        }
        let one = One(side);
        marks!(
            one.each,
            std::iter::once((20, y)),
            e.marker,
            e.color,
            0,
            title
        )?;
        let style = TextStyle::from((FONT, 13).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
        drawn!(side.draw(&Text::new(e.name.clone(), (44, y), style)), title)?;
    }
    Ok(())
}

fn render(
    title: &str,
    draw: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Result<()>,
) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        drawn!(root.fill(&WHITE), title)?;
        draw(&root)?;
        drawn!(root.present(), title)?;
    }
    Ok(svg)
}

type Dual<'a, 'b> = DualCoordChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<RangedCoordf64, RangedCoordf64>,
    Cartesian2d<RangedCoordf64, RangedCoordf64>,
>;

/// The frame every x/y chart shares: caption, light grid, labelled axes (and the right-hand
/// one when `y2` is given).
fn axes<'a, 'b>(
    area: &'a DrawingArea<SVGBackend<'b>, Shift>,
    title: &str,
    x: (&Axis, (f64, f64)),
    y: (&Axis, (f64, f64)),
    y2: Option<(&Axis, (f64, f64))>,
) -> Result<Dual<'a, 'b>> {
    let ((xa, (x0, x1)), (ya, (y0, y1))) = (x, y);
    let mut b = ChartBuilder::on(area);
    b.caption(title, (FONT, 17))
        .margin(12)
        .x_label_area_size(46)
        .y_label_area_size(70);
    if y2.is_some() {
        b.right_y_label_area_size(70);
    }
    let (y2a, (s0, s1)) = y2.map_or((None, (y0, y1)), |(a, r)| (Some(a), r));
    let mut chart =
        drawn!(b.build_cartesian_2d(x0..x1, y0..y1), title)?.set_secondary_coord(x0..x1, s0..s1);
    let (fx, fy) = (
        tick_formatter(x0, x1, xa.integer),
        tick_formatter(y0, y1, ya.integer),
    );
    drawn!(
        chart
            .configure_mesh()
            .x_desc(&xa.label)
            .y_desc(&ya.label)
            .x_label_formatter(&fx)
            .y_label_formatter(&fy)
            .x_labels(10)
            .y_labels(8)
            .bold_line_style(GRID)
            .light_line_style(GRID_FINE)
            .label_style((FONT, 12))
            .axis_desc_style((FONT, 13))
            .draw(),
        title
    )?;
    if let Some(a) = y2a {
        let f2 = tick_formatter(s0, s1, a.integer);
        drawn!(
            chart
                .configure_secondary_axes()
                .y_desc(&a.label)
                .y_label_formatter(&f2)
                .y_labels(8)
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 13))
                .draw(),
            title
        )?;
    }
    Ok(chart)
}

/// Draws one series; `grow` widens its line and markers by that many pixels (so a series that
/// a later one covers still shows around it).
fn draw_series(
    chart: &mut Dual,
    s: &Series,
    color: RGBColor,
    grow: u32,
    title: &str,
) -> Result<()> {
    macro_rules! on {
        ($draw:ident) => {{
            // One point is no line (resvg would skip it with a warning): its marker shows it.
            if s.line && s.points.len() > 1 {
                drawn!(
                    chart.$draw(LineSeries::new(
                        s.points.iter().copied(),
                        color.stroke_width(2 + grow)
                    )),
                    title
                )?;
            }
            marks!(
                chart.$draw,
                s.points.iter().copied(),
                s.shown_marker(),
                color,
                grow as i32,
                title
            )?;
        }};
    }
    if s.secondary {
        on!(draw_secondary_series);
    } else {
        on!(draw_series);
    }
    Ok(())
}

fn shares_a_point(series: &[Series]) -> bool {
    series.iter().enumerate().any(|(i, a)| {
        series[i + 1..].iter().any(|b| {
            a.secondary == b.secondary
                && a.points.iter().any(|p| {
                    b.points
                        .iter()
                        .any(|q| (p.0 - q.0).abs() < 1e-9 && (p.1 - q.1).abs() < 1e-9)
                })
        })
    })
}

/// Lines and points against one or two y axes, with horizontal reference lines.
pub fn line_chart(c: &LineChart) -> Result<String> {
    let t = c.title.as_str();
    let values = |secondary: bool| {
        c.series
            .iter()
            .filter(move |s| s.secondary == secondary)
            .flat_map(|s| s.points.iter().map(|p| p.1))
    };
    let x = c.x.range.unwrap_or_else(|| {
        span(
            c.series.iter().flat_map(|s| s.points.iter().map(|p| p.0)),
            false,
        )
    });
    let y =
        c.y.range
            .unwrap_or_else(|| span(values(false).chain(c.hlines.iter().map(|h| h.1)), false));
    let y2 =
        c.y2.as_ref()
            .map(|a| (a, a.range.unwrap_or_else(|| span(values(true), false))));
    let mut entries: Vec<Entry> = c
        .series
        .iter()
        .enumerate()
        .map(|(i, s)| Entry {
            name: if s.secondary && c.y2.is_some() {
                format!("{} (right axis)", s.name)
            } else {
                s.name.clone()
            },
            color: PALETTE[i % PALETTE.len()],
            marker: s.shown_marker(),
            line: s.line,
            dashed: false,
        })
        .collect();
    let hline_color = |i: usize| [BLACK, RGBColor(120, 120, 120)][i % 2];
    entries.extend(dashed_entries(&c.hlines, hline_color));
    // Series that share a point (two policies equally successful) would hide one another:
    // then each is drawn wider than the ones after it, and the legend says so.
    let nested = shares_a_point(&c.series);
    if nested {
        entries.push(Entry {
            name: "(coinciding: earlier drawn wider)".into(),
            color: BLACK,
            marker: Marker::None,
            line: false,
            dashed: false,
        });
    }
    render(t, |root| {
        let (area, side) = with_legend(root, &entries);
        let mut chart = axes(&area, t, (&c.x, x), (&c.y, y), y2)?;
        for (i, (_, v)) in c.hlines.iter().enumerate() {
            drawn!(
                chart.draw_series(DashedLineSeries::new(
                    [(x.0, *v), (x.1, *v)],
                    6,
                    4,
                    hline_color(i).stroke_width(2)
                )),
                t
            )?;
        }
        for (i, s) in c.series.iter().enumerate() {
            let grow = if nested {
                3 * (c.series.len() - 1 - i) as u32
            } else {
                0
            };
            draw_series(&mut chart, s, PALETTE[i % PALETTE.len()], grow, t)?;
        }
        if let Some(side) = side {
            draw_legend(&side, &entries, t)?;
        }
        Ok(())
    })
}

/// Legend entries for named dashed reference lines (thresholds, p50/p99 marks).
fn dashed_entries<'a>(
    lines: &'a [(String, f64)],
    color: impl Fn(usize) -> RGBColor + 'a,
) -> impl Iterator<Item = Entry> + 'a {
    lines.iter().enumerate().map(move |(i, (name, _))| Entry {
        name: name.clone(),
        color: color(i),
        marker: Marker::None,
        line: true,
        dashed: true,
    })
}

/// Bars with the marks as dashed vertical lines, each named (with its value) in the legend.
pub fn histogram(h: &Histogram) -> Result<String> {
    let t = h.title.as_str();
    let nbins = h.series.iter().map(|s| s.1.len()).max().unwrap_or(1).max(1);
    let max = h
        .series
        .iter()
        .flat_map(|s| s.1.iter())
        .copied()
        .max()
        .unwrap_or(1)
        .max(1);
    // Padded, so a mark at the last bar's edge (p99 = the slowest run) is not on the frame.
    let full = h.width * nbins as f64;
    let x =
        h.x.range
            .unwrap_or((h.lo - 0.02 * full, h.lo + 1.02 * full));
    let y = (0.0, max as f64 * 1.08);
    let count = Axis::new("count").integer();
    let multi = h.series.len() > 1;
    let mark_color = |i: usize| [BLACK, RGBColor(120, 120, 120), RGBColor(140, 86, 75)][i % 3];
    let mut entries: Vec<Entry> = if multi {
        h.series
            .iter()
            .enumerate()
            .map(|(i, (name, _))| Entry {
                name: name.clone(),
                color: PALETTE[i % PALETTE.len()],
                marker: Marker::Square,
                line: false,
                dashed: false,
            })
            .collect()
    } else {
        Vec::new()
    };
    entries.extend(dashed_entries(&h.marks, mark_color));
    render(t, |root| {
        let (area, side) = with_legend(root, &entries);
        let mut chart = axes(&area, t, (&h.x, x), (&count, y), None)?;
        let k = h.series.len().max(1) as f64;
        for (i, (_, counts)) in h.series.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let bars = counts
                .iter()
                .enumerate()
                .filter(|(_, &c)| c > 0)
                .map(|(b, &c)| {
                    let x0 = h.lo + h.width * (b as f64 + i as f64 / k);
                    let x1 = x0 + h.width / k;
                    // A bin with frames in it stays visible (about 1.5 px) beside a tall one.
                    let top = (c as f64).max(y.1 * 0.004);
                    Rectangle::new([(x0, 0.0), (x1, top)], color.mix(0.85).filled())
                });
            drawn!(chart.draw_series(bars), t)?;
        }
        for (i, (_, v)) in h.marks.iter().enumerate() {
            drawn!(
                chart.draw_series(DashedLineSeries::new(
                    [(*v, 0.0), (*v, y.1)],
                    6,
                    4,
                    mark_color(i).stroke_width(2)
                )),
                t
            )?;
        }
        if let Some(side) = side {
            draw_legend(&side, &entries, t)?;
        }
        Ok(())
    })
}

/// Horizontal bars, one per label (top to bottom in the given order).
pub fn bars(b: &Bars) -> Result<String> {
    let t = b.title.as_str();
    let n = b.labels.len().max(1) as i32;
    let x = b.x.range.unwrap_or_else(|| {
        span(
            b.values
                .iter()
                .copied()
                .chain(b.threshold.iter().map(|t| t.1)),
            true,
        )
    });
    let entries: Vec<Entry> = b
        .threshold
        .iter()
        .map(|(name, _)| Entry {
            name: name.clone(),
            color: BLACK,
            marker: Marker::None,
            line: true,
            dashed: true,
        })
        .collect();
    let longest = b
        .labels
        .iter()
        .map(|l| l.chars().count())
        .max()
        .unwrap_or(4) as u32;
    let height = (HEIGHT as i32).max(90 + 22 * n) as u32;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, height)).into_drawing_area();
        drawn!(root.fill(&WHITE), t)?;
        let (area, side) = with_legend(&root, &entries);
        let mut chart = drawn!(
            ChartBuilder::on(&area)
                .caption(t, (FONT, 17))
                .margin(12)
                .x_label_area_size(46)
                .y_label_area_size((12 + 7 * longest).clamp(60, 320))
                // Row r is centred on r, so its tick (every whole number) is its label.
                .build_cartesian_2d(x.0..x.1, -0.5..n as f64 - 0.5),
            t
        )?;
        let fx = tick_formatter(x.0, x.1, b.x.integer);
        // Label i from the top: rows count upwards.
        let label_of = |v: &f64| match whole(*v) {
            Some(r) if r < n as usize => b.labels[n as usize - 1 - r].clone(),
            _ => String::new(),
        };
        drawn!(
            chart
                .configure_mesh()
                .x_desc(&b.x.label)
                .x_label_formatter(&fx)
                .y_label_formatter(&label_of)
                .y_labels(n as usize + 1)
                .disable_y_mesh()
                .bold_line_style(GRID)
                .light_line_style(GRID_FINE)
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 13))
                .draw(),
            t
        )?;
        // A zero bar is no rectangle: resvg warns on every zero-width one.
        let base = |v: f64| x.0.max(0.0).min(v);
        let rects = b
            .values
            .iter()
            .enumerate()
            .filter(|(_, &v)| v != base(v))
            .map(|(i, &v)| {
                let row = (n - 1 - i as i32) as f64;
                let mut r = Rectangle::new(
                    [(base(v), row - 0.5), (v, row + 0.5)],
                    PALETTE[0].mix(0.85).filled(),
                );
                r.set_margin(3, 3, 0, 0);
                r
            });
        drawn!(chart.draw_series(rects), t)?;
        if let Some((_, v)) = &b.threshold {
            drawn!(
                chart.draw_series(DashedLineSeries::new(
                    [(*v, -0.5), (*v, n as f64 - 0.5)],
                    6,
                    4,
                    BLACK.stroke_width(2)
                )),
                t
            )?;
        }
        if let Some(side) = side {
            draw_legend(&side, &entries, t)?;
        }
        drawn!(root.present(), t)?;
    }
    Ok(svg)
}

/// `v` as a whole number when it is one (a tick on a cell's or a row's centre).
fn whole(v: f64) -> Option<usize> {
    (v >= -1e-9 && (v - v.round()).abs() < 1e-6).then(|| v.round() as usize)
}

/// The cells of a heat map's axes, shared by both so that the diagonal is y = x: one equal cell
/// per distinct value when the values are few (a codec's bins), labelled with the value, so a
/// cell never spans values it does not hold; else equal ranges over the span, labelled with
/// their centres.
#[derive(Debug, Clone, PartialEq)]
enum Cells {
    Values(Vec<f64>),
    Ranges { lo: f64, width: f64, n: usize },
}

impl Cells {
    const MAX_VALUES: usize = 40;
    const RANGES: usize = 30;

    fn of(values: &[f64]) -> Self {
        let mut distinct: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
        distinct.sort_by(f64::total_cmp);
        distinct.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
        match distinct.len() {
            0 => Self::Values(vec![0.0]),
            n if n <= Self::MAX_VALUES => Self::Values(distinct),
            n => Self::Ranges {
                lo: distinct[0],
                width: (distinct[n - 1] - distinct[0]) / Self::RANGES as f64,
                n: Self::RANGES,
            },
        }
    }

    fn len(&self) -> usize {
        match self {
            Self::Values(v) => v.len(),
            Self::Ranges { n, .. } => *n,
        }
    }

    /// The cell holding `v` (the nearest value; the top edge belongs to the last range).
    fn index(&self, v: f64) -> usize {
        match self {
            Self::Values(vals) => vals
                .windows(2)
                .take_while(|w| v > 0.5 * (w[0] + w[1]))
                .count(),
            Self::Ranges { lo, width, n } => (((v - lo) / width).max(0.0) as usize).min(n - 1),
        }
    }

    /// Tick labels: as many decimals as tell neighbouring cells apart.
    fn labels(&self) -> Vec<String> {
        let (centres, step): (Vec<f64>, f64) = match self {
            Self::Values(v) => (
                v.clone(),
                v.windows(2)
                    .map(|w| w[1] - w[0])
                    .fold(f64::INFINITY, f64::min),
            ),
            Self::Ranges { lo, width, n } => (
                (0..*n).map(|i| lo + width * (i as f64 + 0.5)).collect(),
                *width,
            ),
        };
        // At least two decimals: a codec's 0.4921 m/s reads 0.49, not 0.5.
        let decimals = if step.is_finite() {
            (-step.log10()).ceil().clamp(2.0, 4.0) as usize
        } else {
            2
        };
        centres.iter().map(|c| format!("{c:.decimals$}")).collect()
    }
}

/// Counts of (x, y) pairs on one grid for both axes, as a heat map: darker is more, each
/// cell's count written in it when it has room, the y = x diagonal dashed, and the legend
/// saying how many pairs sit off it.
pub fn heatmap(title: &str, x: &Axis, y: &Axis, pairs: &[(f64, f64)]) -> Result<String> {
    let all: Vec<f64> = pairs.iter().flat_map(|p| [p.0, p.1]).collect();
    let cells = Cells::of(&all);
    let n = cells.len();
    let mut counts = vec![vec![0u64; n]; n];
    let mut off = 0usize;
    for &(a, b) in pairs {
        let (i, j) = (cells.index(a), cells.index(b));
        counts[j][i] += 1;
        off += (i != j) as usize;
    }
    let max = counts.iter().flatten().copied().max().unwrap_or(0).max(1);
    // Log scale: one frame off the diagonal must still show beside 500 on it.
    let shade = |c: u64| {
        let f = ((c as f64).ln_1p() / (max as f64).ln_1p()).clamp(0.0, 1.0);
        let lerp = |a: f64, b: f64| (a + (b - a) * (0.15 + 0.85 * f)) as u8;
        RGBColor(lerp(235.0, 8.0), lerp(243.0, 48.0), lerp(252.0, 107.0))
    };
    let levels: Vec<u64> = {
        let mut l: Vec<u64> = [1, max / 10, max / 2, max]
            .into_iter()
            .filter(|&c| c >= 1)
            .collect();
        l.dedup();
        l
    };
    let mut entries: Vec<Entry> = levels
        .iter()
        .map(|&c| Entry {
            name: format!("{c} {}", if c == 1 { "pair" } else { "pairs" }),
            color: shade(c),
            marker: Marker::Square,
            line: false,
            dashed: false,
        })
        .collect();
    let diagonal = RGBColor(120, 120, 120);
    entries.push(Entry {
        name: format!("y = x ({off} of {} off it)", pairs.len()),
        color: diagonal,
        marker: Marker::None,
        line: true,
        dashed: true,
    });
    let labels = cells.labels();
    // Cell i is centred on i on both axes, so a tick on a whole number is a cell's; about a
    // dozen are labelled.
    let every = n.div_ceil(12);
    let label_of = |v: &f64| match whole(*v) {
        Some(i) if i < n && i.is_multiple_of(every) => labels[i].clone(),
        _ => String::new(),
    };
    let nf = n as f64;
    render(title, |root| {
        let (area, side) = with_legend(root, &entries);
        let mut chart = drawn!(
            ChartBuilder::on(&area)
                .caption(title, (FONT, 17))
                .margin(12)
                .x_label_area_size(46)
                .y_label_area_size(70)
                .build_cartesian_2d(-0.5..nf - 0.5, -0.5..nf - 0.5),
            title
        )?;
        drawn!(
            chart
                .configure_mesh()
                .disable_mesh()
                .x_desc(&x.label)
                .y_desc(&y.label)
                .x_label_formatter(&label_of)
                .y_label_formatter(&label_of)
                .x_labels(n + 1)
                .y_labels(n + 1)
                .label_style((FONT, 12))
                .axis_desc_style((FONT, 13))
                .draw(),
            title
        )?;
        let grid = (0..n).flat_map(|j| (0..n).map(move |i| (i, j)));
        let count = |(i, j): (usize, usize)| counts[j][i];
        drawn!(
            chart.draw_series(grid.clone().map(|(i, j)| {
                let c = count((i, j));
                let fill = if c > 0 { shade(c) } else { GRID_FINE };
                let (x0, y0) = (i as f64 - 0.5, j as f64 - 0.5);
                let mut r = Rectangle::new([(x0, y0), (x0 + 1.0, y0 + 1.0)], fill.filled());
                r.set_margin(1, 1, 1, 1);
                r
            })),
            title
        )?;
        drawn!(
            chart.draw_series(DashedLineSeries::new(
                [(-0.5, -0.5), (nf - 0.5, nf - 0.5)],
                6,
                4,
                diagonal.stroke_width(1)
            )),
            title
        )?;
        // A count fits when a cell is wide enough for three digits.
        let (a, b) = (
            chart.backend_coord(&(0.0, 0.0)),
            chart.backend_coord(&(1.0, 0.0)),
        );
        if (b.0 - a.0).abs() >= 24 {
            let texts = grid.filter(|&c| count(c) > 0).map(|(i, j)| {
                let c = count((i, j));
                let ink: &RGBColor = if c as f64 > (max as f64).sqrt() {
                    &WHITE
                } else {
                    &BLACK
                };
                Text::new(
                    c.to_string(),
                    (i as f64, j as f64),
                    TextStyle::from((FONT, 11).into_font())
                        .color(ink)
                        .pos(Pos::new(HPos::Center, VPos::Center)),
                )
            });
            drawn!(chart.draw_series(texts), title)?;
        }
        if let Some(side) = side {
            draw_legend(&side, &entries, title)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|t| {
                t.split('>')
                    .nth(1)?
                    .split('<')
                    .next()
                    .map(|s| s.trim().to_string())
            })
            .collect()
    }

    #[test]
    fn tick_labels_follow_the_span() {
        let steps = tick_formatter(0.0, 200.0, true);
        assert_eq!(steps(&200.0), "200");
        assert_eq!(steps(&12.5), "", "no label between two steps");
        let loss = tick_formatter(0.0, 3.2, false);
        assert_eq!(loss(&0.4), "0.4");
        let small = tick_formatter(-0.004, 0.004, false);
        assert_eq!(small(&-0.001), "-0.001");
        assert_eq!(small(&-0.0), "0.000");
        assert_eq!(tick_formatter(0.0, 3e5, false)(&150000.0), "1.50e5");
    }

    #[test]
    fn a_line_chart_has_integer_steps_a_grid_and_a_legend_beside_the_plot() {
        let chart = LineChart {
            title: "loss <a&b>".into(),
            x: Axis::new("step").integer(),
            y: Axis::new("loss").range(0.0, 3.0),
            y2: Some(Axis::new("token accuracy").range(0.0, 1.0)),
            series: vec![
                Series::line(
                    "train loss",
                    (0..=200)
                        .map(|s| (s as f64, 3.0 / (1.0 + s as f64)))
                        .collect(),
                ),
                Series::points(
                    "eval token accuracy",
                    vec![(100.0, 0.5), (200.0, 0.7)],
                    Marker::Circle,
                )
                .on_secondary(),
            ],
            hlines: vec![("baseline".into(), 1.5)],
        };
        let svg = line_chart(&chart).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        let t = texts(&svg);
        assert!(t.iter().any(|s| s == "200"), "{t:?}");
        assert!(!t.iter().any(|s| s.contains("200.0")), "{t:?}");
        assert!(t.iter().any(|s| s == "eval token accuracy (right axis)"));
        assert!(t.iter().any(|s| s == "baseline"));
        assert!(svg.contains("loss &lt;a&amp;b&gt;"), "the title is escaped");
        // Two eval markers, and grid lines (many thin lines in the grid colours).
        assert_eq!(
            svg.matches("<circle").count(),
            2 + 1,
            "two points + the legend's marker"
        );
        assert!(svg.matches("#E1E1E1").count() + svg.matches("#e1e1e1").count() > 5);
    }

    #[test]
    fn a_line_of_one_point_is_drawn_as_a_marker() {
        let svg = line_chart(&LineChart {
            title: "one eval".into(),
            x: Axis::new("step").integer(),
            y: Axis::new("loss"),
            y2: None,
            series: vec![Series::line("eval loss", vec![(80.0, 1.3)])],
            hlines: Vec::new(),
        })
        .unwrap();
        assert!(
            !svg.split("<polyline")
                .skip(1)
                .any(|p| !attr(p, "points").trim().contains(' ')),
            "no polyline of a single point"
        );
        assert_eq!(svg.matches("<circle").count(), 2, "the point + its legend");
    }

    #[test]
    fn coinciding_series_are_nested_so_none_is_hidden() {
        let sweep =
            |name: &str, y: f64, m| Series::line(name, vec![(0.0, y), (500.0, y)]).marker(m);
        let chart = |series| LineChart {
            title: "sweep".into(),
            x: Axis::new("latency (ms)"),
            y: Axis::new("success").range(0.0, 1.0),
            y2: None,
            series,
            hlines: Vec::new(),
        };
        let widths = |svg: &str| -> Vec<String> {
            svg.split("<polyline")
                .skip(1)
                .filter(|p| attr(p, "stroke-width") != "1")
                .map(|p| attr(p, "stroke-width").to_string())
                .collect()
        };
        let apart = line_chart(&chart(vec![
            sweep("fp32", 0.5, Marker::Triangle),
            sweep("q4_k_m", 0.4, Marker::Square),
        ]))
        .unwrap();
        assert_eq!(widths(&apart)[..2], ["2", "2"]);
        let same = line_chart(&chart(vec![
            sweep("fp32", 0.5, Marker::Triangle),
            sweep("q4_k_m", 0.5, Marker::Square),
        ]))
        .unwrap();
        assert_eq!(widths(&same)[..2], ["5", "2"], "the first beneath, wider");
        assert!(texts(&same).iter().any(|t| t.starts_with("(coinciding")));
    }

    #[test]
    fn one_cell_and_one_bar_still_draw_with_positive_sizes() {
        let one = heatmap(
            "all alike",
            &Axis::new("reference"),
            &Axis::new("candidate"),
            &[(0.0, 0.0); 9],
        )
        .unwrap();
        let bar = bars(&Bars {
            title: "one group".into(),
            x: Axis::new("disagreement (%)"),
            labels: vec!["blk.0.attn_q".into()],
            values: vec![3.0],
            threshold: None,
        })
        .unwrap();
        for svg in [&one, &bar] {
            for r in svg.split("<rect").skip(1) {
                let (w, h): (f64, f64) = (
                    attr(r, "width").parse().unwrap(),
                    attr(r, "height").parse().unwrap(),
                );
                assert!(w > 0.0 && h > 0.0, "{r}");
            }
        }
        assert!(texts(&one).iter().any(|t| t == "9"));
        assert_eq!(
            texts(&one).iter().filter(|t| *t == "0.00").count(),
            2,
            "the one value labels both axes"
        );
        assert!(texts(&bar).iter().any(|t| t == "blk.0.attn_q"));
    }

    #[test]
    fn a_heatmap_counts_every_pair_and_names_those_off_the_diagonal() {
        let mut pairs = vec![(0.1, 0.1); 500];
        pairs.push((0.1, 0.3));
        pairs.extend([(0.3, 0.3); 7]);
        let svg = heatmap(
            "h",
            &Axis::new("reference"),
            &Axis::new("candidate"),
            &pairs,
        )
        .unwrap();
        let t = texts(&svg);
        assert!(t.iter().any(|s| s == "500"), "{t:?}");
        assert!(t.iter().any(|s| s == "7") && t.iter().any(|s| s == "1"));
        assert!(t.iter().any(|s| s == "y = x (1 of 508 off it)"), "{t:?}");
        for v in ["0.10", "0.30"] {
            assert_eq!(
                t.iter().filter(|s| *s == v).count(),
                2,
                "{v} on both axes: {t:?}"
            );
        }
        // Codec values with a gap between them: one equal cell each, labelled with the value.
        let codec = Cells::of(&[0.0f32, 0.0159, 0.4921, 0.4921].map(|v| v as f64));
        assert_eq!(codec.len(), 3);
        assert_eq!(codec.labels(), ["0.00", "0.02", "0.49"]);
        assert_eq!(
            (codec.index(0.0), codec.index(0.016), codec.index(0.49)),
            (0, 1, 2)
        );
        // Many values: equal ranges, the top edge in the last one.
        let many: Vec<f64> = (0..=100).map(|i| i as f64 / 100.0).collect();
        let ranges = Cells::of(&many);
        assert_eq!(ranges.len(), Cells::RANGES);
        assert_eq!(
            (ranges.index(0.0), ranges.index(1.0)),
            (0, Cells::RANGES - 1)
        );
    }

    /// The value of attribute `name` in the start of an element's markup.
    fn attr<'a>(element: &'a str, name: &str) -> &'a str {
        element
            .split(&format!(" {name}=\""))
            .nth(1)
            .and_then(|v| v.split('"').next())
            .unwrap_or_else(|| panic!("no {name} in {element}"))
    }

    #[test]
    fn histograms_and_bars_draw_their_marks_and_labels() {
        let h = Histogram {
            title: "latency".into(),
            x: Axis::new("ms per frame"),
            lo: 100.0,
            width: 1.0,
            series: vec![("runs".into(), vec![1, 5, 9, 2])],
            marks: vec![
                ("p50 102.4 ms".into(), 102.4),
                ("p99 103.9 ms".into(), 103.9),
            ],
        };
        let svg = histogram(&h).unwrap();
        assert!(texts(&svg).iter().any(|s| s == "p99 103.9 ms"));
        // One frame beside thousands is still a bar a reader (and resvg) can see.
        let lone = histogram(&Histogram {
            series: vec![("frames".into(), vec![5000, 0, 1])],
            marks: Vec::new(),
            ..h.clone()
        })
        .unwrap();
        let heights: Vec<f64> = lone
            .split("<rect")
            .skip(1)
            .filter(|r| r.contains("opacity=\"0.85\""))
            .map(|r| attr(r, "height").parse().unwrap())
            .collect();
        assert_eq!(heights.len(), 2, "one bar per non-empty bin");
        assert!(heights.iter().all(|&h| h >= 1.0), "{heights:?}");
        let b = Bars {
            title: "groups".into(),
            x: Axis::new("disagreement (%)"),
            labels: vec!["blk.0.attn_q".into(), "blk.1.ffn_up".into(), "blk.1".into()],
            values: vec![4.0, 1.0, 0.0],
            threshold: Some(("gate 2.0 %".into(), 2.0)),
        };
        let svg = bars(&b).unwrap();
        let t = texts(&svg);
        assert!(t.iter().any(|s| s == "blk.0.attn_q") && t.iter().any(|s| s == "gate 2.0 %"));
        assert!(t.iter().any(|s| s == "blk.1"), "a zero bar keeps its label");
        let drawn = svg
            .split("<rect")
            .skip(1)
            .filter(|r| r.contains("opacity=\"0.85\""))
            .count();
        assert_eq!(drawn, 2, "one rectangle per non-zero bar");
    }

    #[test]
    fn degenerate_spans_still_draw() {
        assert_eq!(span([3.0, 3.0].into_iter(), false), (2.5, 3.5));
        assert_eq!(span(std::iter::empty(), false), (0.0, 1.0));
        let (lo, hi) = span([f64::NAN, 1.0, 2.0].into_iter(), true);
        assert_eq!(lo, 0.0);
        assert!((hi - 2.1).abs() < 1e-9);
        let empty = LineChart {
            title: "empty".into(),
            x: Axis::new("x"),
            y: Axis::new("y"),
            y2: None,
            series: vec![],
            hlines: vec![],
        };
        assert!(line_chart(&empty).unwrap().contains("</svg>"));
    }
}
