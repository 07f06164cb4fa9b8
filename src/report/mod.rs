//! What people read: charts (plotters, SVG with a PNG twin), frames with the actions drawn on
//! them, and one self-contained HTML page per run. Every stage's report writer builds on these.

pub mod arrows;
pub mod chart;
pub mod dataset;
pub mod page;
pub mod png;

pub use chart::{Axis, Bars, Histogram, LineChart, Marker, Series};
pub use dataset::write_action_histograms;
pub use page::{Card, Page, Tone};
pub use png::write_chart;
