//! The PNG twin of every SVG chart, rendered by resvg: the same drawing, for viewers and
//! documents that take bitmaps.

use crate::{Error, Result};
use resvg::{tiny_skia, usvg};
use std::path::Path;
use std::sync::{Arc, OnceLock};

/// The system's fonts, loaded once. Charts ask for "sans-serif", which fontdb maps to Arial,
/// a family Linux rarely has; the first common sans family present takes its place.
fn fonts() -> Arc<usvg::fontdb::Database> {
    static DB: OnceLock<Arc<usvg::fontdb::Database>> = OnceLock::new();
    DB.get_or_init(|| {
        let mut db = usvg::fontdb::Database::new();
        db.load_system_fonts();
        let has = |family: &str| {
            db.faces()
                .any(|f| f.families.iter().any(|(name, _)| name == family))
        };
        let sans = ["DejaVu Sans", "Liberation Sans", "Noto Sans", "Arial", "Helvetica"]
            .into_iter()
            .find(|f| has(f))
            .map(str::to_string)
            .or_else(|| db.faces().next().and_then(|f| f.families.first()).map(|f| f.0.clone()));
        match sans {
            Some(family) => db.set_sans_serif_family(family),
            None => tracing::warn!(
                "no system fonts found: PNG charts are drawn without their text (the SVGs are complete)"
            ),
        }
        Arc::new(db)
    })
    .clone()
}

/// `svg` rasterized at its own size, on white.
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>> {
    let opt = usvg::Options {
        fontdb: fonts(),
        ..Default::default()
    };
    let tree = usvg::Tree::from_str(svg, &opt)
        .map_err(|e| Error::Invalid(format!("rendering a chart to PNG: {e}")))?;
    let size = tree.size().to_int_size();
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| Error::Invalid(format!("a chart of {size:?} pixels cannot be drawn")))?;
    pixmap.fill(tiny_skia::Color::WHITE);
    resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
    pixmap
        .encode_png()
        .map_err(|e| Error::Invalid(format!("encoding a chart as PNG: {e}")))
}

/// Writes the chart to `svg_path` and its PNG twin beside it (same stem), each atomically.
pub fn write_chart(svg_path: &Path, svg: &str) -> Result<()> {
    crate::fsutil::write_atomic(svg_path, svg.as_bytes())?;
    crate::fsutil::write_atomic(&svg_path.with_extension("png"), &svg_to_png(svg)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_rasterizes_at_its_size_with_its_ink() {
        let svg = r##"<svg xmlns="http://www.w3.org/2000/svg" width="40" height="20"><rect x="10" y="5" width="20" height="10" fill="#ff0000"/></svg>"##;
        let png = svg_to_png(svg).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (40, 20));
        assert_eq!(img.get_pixel(20, 10).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(2, 2).0, [255, 255, 255]);
        let err = svg_to_png("<svg").unwrap_err().to_string();
        assert!(err.contains("rendering a chart to PNG"), "{err}");
    }
}
