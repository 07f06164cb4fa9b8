//! Image side of the SmolVLM (Idefics3) processor, shared by training and inference.
//!
//! The tile layout is the one stock llama.cpp mtmd builds for idefics3
//! (`mtmd_image_preprocessor_idefics3::preprocess`, `preproc_image_size` path), so the candle
//! model and the exported GGUF see the same tiles: resize keeping the aspect ratio so the
//! longest side is `longest_edge`, resize to ceil-multiples of the tile size, crop a row-major
//! grid, then append an overview (the refined image resized to one tile). Every resize is a
//! bit-exact port of Pillow's LANCZOS, which mtmd's `resize_pillow` also reproduces. Rescale and
//! normalization follow transformers' `Idefics3ImageProcessor`.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};

use candle_core::{Device, Tensor};
use image::{DynamicImage, RgbImage};
use serde::{Deserialize, Deserializer, Serialize};

use crate::{Error, Result};

/// `PIL.Image.Resampling.LANCZOS`, the only filter mtmd uses for idefics3.
pub const PIL_LANCZOS: u32 = 1;

/// A `{"longest_edge": N}` size entry of `preprocessor_config.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LongestEdge {
    pub longest_edge: usize,
}

/// HF `preprocessor_config.json` for `Idefics3ImageProcessor`; missing keys take the defaults of
/// transformers 4.54.1 (`Idefics3ImageProcessor.__init__`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreprocessorConfig {
    #[serde(default = "d_processor_type")]
    pub image_processor_type: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub processor_class: Option<String>,
    #[serde(default = "d_true")]
    pub do_convert_rgb: bool,
    #[serde(default = "d_true")]
    pub do_resize: bool,
    #[serde(default = "d_size")]
    pub size: LongestEdge,
    #[serde(default = "d_max_image_size")]
    pub max_image_size: LongestEdge,
    #[serde(default = "d_resample")]
    pub resample: u32,
    #[serde(default = "d_true")]
    pub do_rescale: bool,
    #[serde(default = "d_rescale_factor")]
    pub rescale_factor: f64,
    #[serde(default = "d_true")]
    pub do_normalize: bool,
    #[serde(default = "d_half", deserialize_with = "per_channel")]
    pub image_mean: [f64; 3],
    #[serde(default = "d_half", deserialize_with = "per_channel")]
    pub image_std: [f64; 3],
    #[serde(default = "d_true")]
    pub do_image_splitting: bool,
    #[serde(default = "d_true")]
    pub do_pad: bool,
}

fn d_processor_type() -> String {
    "Idefics3ImageProcessor".into()
}
fn d_true() -> bool {
    true
}
fn d_size() -> LongestEdge {
    LongestEdge {
        longest_edge: 4 * 364,
    }
}
fn d_max_image_size() -> LongestEdge {
    LongestEdge { longest_edge: 364 }
}
fn d_resample() -> u32 {
    PIL_LANCZOS
}
fn d_rescale_factor() -> f64 {
    1.0 / 255.0
}
/// transformers' `IMAGENET_STANDARD_MEAN` / `IMAGENET_STANDARD_STD`.
fn d_half() -> [f64; 3] {
    [0.5; 3]
}

/// transformers accepts one float for all channels or a list of three.
fn per_channel<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<[f64; 3], D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrThree {
        One(f64),
        Three([f64; 3]),
    }
    Ok(match OneOrThree::deserialize(d)? {
        OneOrThree::One(v) => [v; 3],
        OneOrThree::Three(v) => v,
    })
}

impl Default for PreprocessorConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults deserialize")
    }
}

impl PreprocessorConfig {
    /// Parse `preprocessor_config.json` text; `origin` names the file in errors.
    pub fn from_json_str(text: &str, origin: &str) -> Result<Self> {
        let bad = |msg: String| Error::Config {
            path: origin.into(),
            msg,
        };
        let cfg: Self = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        cfg.check().map_err(bad)?;
        Ok(cfg)
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_text(path)?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    fn check(&self) -> std::result::Result<(), String> {
        if self.resample != PIL_LANCZOS {
            return Err(format!(
                "resample is {}, but only LANCZOS ({PIL_LANCZOS}) is supported: llama.cpp mtmd \
                 always resizes idefics3 images with LANCZOS",
                self.resample
            ));
        }
        if let Some(c) = self.image_std.iter().position(|&s| s == 0.0) {
            return Err(format!("image_std[{c}] is 0"));
        }
        if self.size.longest_edge == 0 || self.max_image_size.longest_edge == 0 {
            return Err("size.longest_edge and max_image_size.longest_edge must be > 0".into());
        }
        Ok(())
    }

    /// The pixel value of each byte per channel. HF's `rescale` multiplies in f64 and casts to
    /// f32; `normalize` then works in f32 with the mean/std cast to f32.
    fn value_table(&self) -> [[f32; 256]; 3] {
        let mut table = [[0f32; 256]; 3];
        for (c, row) in table.iter_mut().enumerate() {
            let (mean, std) = (self.image_mean[c] as f32, self.image_std[c] as f32);
            for (byte, v) in row.iter_mut().enumerate() {
                let x = if self.do_rescale {
                    (byte as f64 * self.rescale_factor) as f32
                } else {
                    byte as f32
                };
                *v = if self.do_normalize {
                    (x - mean) / std
                } else {
                    x
                };
            }
        }
        table
    }
}

/// Sizes of mtmd's idefics3 layout for one image: the aspect-preserving resize, the refined
/// (tile-multiple) size, and the tile grid. The tensor holds `rows * cols` tiles, then the overview.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileGrid {
    pub resized_width: usize,
    pub resized_height: usize,
    pub refined_width: usize,
    pub refined_height: usize,
    pub rows: usize,
    pub cols: usize,
}

impl TileGrid {
    /// Grid tiles plus the overview.
    pub fn n_tiles(&self) -> usize {
        self.rows * self.cols + 1
    }
}

/// mtmd's arithmetic: `ar = w / h` in f64, the short side is `(int)(longest_edge / ar)` (or
/// `* ar`) rounded up to even, then each side is rounded up to a multiple of `tile`.
pub fn tile_grid(width: u32, height: u32, longest_edge: usize, tile: usize) -> Result<TileGrid> {
    if width == 0 || height == 0 || longest_edge == 0 || tile == 0 {
        return Err(Error::Invalid(format!(
            "tile grid needs non-zero sizes, got image {width}x{height}, longest_edge \
             {longest_edge}, tile {tile}"
        )));
    }
    let aspect = width as f64 / height as f64;
    let (mut rw, mut rh) = (longest_edge, longest_edge);
    if width >= height {
        rh = (longest_edge as f64 / aspect) as usize;
        rh += rh % 2;
    } else {
        rw = (longest_edge as f64 * aspect) as usize;
        rw += rw % 2;
    }
    if rw == 0 || rh == 0 {
        // mtmd's resize rejects a zero side too, so neither engine can take this image.
        return Err(Error::Invalid(format!(
            "image {width}x{height} is too elongated: at longest_edge {longest_edge} its short \
             side rounds to 0"
        )));
    }
    let (cols, rows) = (rw.div_ceil(tile), rh.div_ceil(tile));
    Ok(TileGrid {
        resized_width: rw,
        resized_height: rh,
        refined_width: cols * tile,
        refined_height: rows * tile,
        rows,
        cols,
    })
}

/// Pixel values for one image: `(n_tiles, 3, tile, tile)` f32 on the CPU, tiles row-major then
/// the overview.
#[derive(Debug, Clone)]
pub struct PixelValues {
    pub tensor: Tensor,
    pub grid: TileGrid,
}

/// Resize, tile, rescale and normalize one RGB frame as mtmd does for idefics3. From `cfg` only
/// `resample` (must be LANCZOS), `do_rescale`, `rescale_factor`, `do_normalize`, `image_mean`
/// and `image_std` are used: the layout is always mtmd's, sized by `longest_edge` and `tile`
/// (canonically both equal the vision `image_size`, giving a 1x1 grid plus the overview).
pub fn preprocess(
    img: &RgbImage,
    cfg: &PreprocessorConfig,
    tile: usize,
    longest_edge: usize,
) -> Result<PixelValues> {
    cfg.check()
        .map_err(|e| Error::Invalid(format!("preprocessor config: {e}")))?;
    let grid = tile_grid(img.width(), img.height(), longest_edge, tile)?;
    let dim = |v: usize| {
        u32::try_from(v).map_err(|_| Error::Invalid(format!("image side {v} overflows u32")))
    };
    let resized = resize_lanczos(img, dim(grid.resized_width)?, dim(grid.resized_height)?);
    let refined = resize_lanczos(
        &resized,
        dim(grid.refined_width)?,
        dim(grid.refined_height)?,
    );
    let overview = resize_lanczos(&refined, dim(tile)?, dim(tile)?);

    let table = cfg.value_table();
    let mut data = Vec::with_capacity(grid.n_tiles() * 3 * tile * tile);
    for row in 0..grid.rows {
        for col in 0..grid.cols {
            push_tile_chw(&refined, col * tile, row * tile, tile, &table, &mut data);
        }
    }
    push_tile_chw(&overview, 0, 0, tile, &table, &mut data);
    let tensor = Tensor::from_vec(data, (grid.n_tiles(), 3, tile, tile), &Device::Cpu)?;
    Ok(PixelValues { tensor, grid })
}

/// Append the `tile`x`tile` crop at (x0, y0) as CHW pixel values.
fn push_tile_chw(
    img: &RgbImage,
    x0: usize,
    y0: usize,
    tile: usize,
    table: &[[f32; 256]; 3],
    out: &mut Vec<f32>,
) {
    let stride = img.width() as usize * 3;
    let raw = img.as_raw();
    for (c, lut) in table.iter().enumerate() {
        for y in y0..y0 + tile {
            let row = &raw[y * stride + x0 * 3..y * stride + (x0 + tile) * 3];
            out.extend(row.iter().skip(c).step_by(3).map(|&b| lut[b as usize]));
        }
    }
}

/// Load a PNG or JPEG frame as 8-bit RGB. Alpha is composited over white exactly as HF's
/// `convert_to_rgb` does (Pillow's `alpha_composite` on a white RGBA background).
/// A synthetic frame with structure at every scale (so vision features differ per patch), for
/// benches and tests that need a frame but no dataset.
pub fn pattern_frame(size: u32) -> RgbImage {
    RgbImage::from_fn(size, size, |x, y| {
        image::Rgb([
            (x * 7 % 256) as u8,
            (y * 5 % 256) as u8,
            ((x + y) * 3 % 256) as u8,
        ])
    })
}

pub fn load_frame(path: &Path) -> Result<RgbImage> {
    let bad = |msg: String| Error::Image {
        path: path.display().to_string(),
        msg,
    };
    let img = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| Error::io(path, e))?
        .decode()
        .map_err(|e| bad(e.to_string()))?;
    match img {
        DynamicImage::ImageRgb8(rgb) => Ok(rgb),
        DynamicImage::ImageLuma8(_) => Ok(img.to_rgb8()),
        DynamicImage::ImageRgba8(_) | DynamicImage::ImageLumaA8(_) => {
            Ok(composite_over_white(&img.to_rgba8()))
        }
        // Pillow maps 16-bit and float images to 8 bits in mode-specific ways; rather than
        // guess, ask for 8-bit frames.
        other => Err(bad(format!(
            "unsupported pixel format {:?}; save frames as 8-bit RGB/RGBA/gray",
            other.color()
        ))),
    }
}

/// Pillow's `ImagingAlphaComposite` (7-bit fixed point) with an opaque white destination.
fn composite_over_white(src: &image::RgbaImage) -> RgbImage {
    const PREC: u32 = 7;
    let div255 = |a: u32| ((a >> 8) + a) >> 8; // SHIFTFORDIV255
    let (dst_c, dst_a) = (255u32, 255u32);
    let mut out = RgbImage::new(src.width(), src.height());
    for (o, s) in out.pixels_mut().zip(src.pixels()) {
        let a = s[3] as u32;
        if a == 0 {
            *o = image::Rgb([255; 3]);
            continue;
        }
        let outa255 = a * 255 + dst_a * (255 - a);
        let coef1 = a * 255 * 255 * (1 << PREC) / outa255;
        let coef2 = 255 * (1 << PREC) - coef1;
        for c in 0..3 {
            let tmp = s[c] as u32 * coef1 + dst_c * coef2;
            o[c] = (div255(tmp + (0x80 << PREC)) >> PREC) as u8;
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Pillow LANCZOS (src/libImaging/Resample.c), 8 bits per channel.

/// Fractional bits of the fixed-point coefficients: 32 - 8 (pixel) - 2 (headroom for the
/// lobes' overshoot). With Lanczos-3 weights |sum| stays below ~1.5, so 255 * 1.5 * 2^22 fits i32.
const PRECISION_BITS: u32 = 32 - 8 - 2;
const LANCZOS_SUPPORT: f64 = 3.0;

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        return 1.0;
    }
    let x = x * std::f64::consts::PI;
    x.sin() / x
}

fn lanczos(x: f64) -> f64 {
    if (-3.0..3.0).contains(&x) {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}

/// Fixed-point coefficients for one axis (`precompute_coeffs` + `normalize_coeffs_8bpc`).
#[derive(Debug)]
struct AxisCoeffs {
    ksize: usize,
    /// Per output pixel: first input index and number of inputs.
    bounds: Vec<(usize, usize)>,
    /// `out_size * ksize` weights; entries past each pixel's count are zero.
    weights: Vec<i32>,
}

impl AxisCoeffs {
    fn new(in_size: u32, out_size: u32) -> Self {
        let scale = in_size as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = LANCZOS_SUPPORT * filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let inv_filterscale = 1.0 / filterscale;
        let mut bounds = Vec::with_capacity(out_size as usize);
        let mut weights = vec![0i32; out_size as usize * ksize];
        let mut k = vec![0f64; ksize];
        for (xx, kk) in weights.chunks_exact_mut(ksize).enumerate() {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) truncates toward zero, as `as i64` does.
            let xmin = ((center - support + 0.5) as i64).max(0);
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) - xmin;
            let (xmin, count) = (xmin as usize, xmax.max(0) as usize);
            let mut ww = 0.0;
            for (x, w) in k[..count].iter_mut().enumerate() {
                *w = lanczos(((x + xmin) as f64 - center + 0.5) * inv_filterscale);
                ww += *w;
            }
            for (w, q) in k[..count].iter().zip(kk.iter_mut()) {
                let w = if ww != 0.0 { w / ww } else { *w };
                let half = if w < 0.0 { -0.5 } else { 0.5 };
                *q = (half + w * (1u32 << PRECISION_BITS) as f64) as i32;
            }
            bounds.push((xmin, count));
        }
        AxisCoeffs {
            ksize,
            bounds,
            weights,
        }
    }

    fn of(&self, out: usize) -> (usize, &[i32]) {
        let (start, count) = self.bounds[out];
        let k = &self.weights[out * self.ksize..];
        (start, &k[..count])
    }
}

/// Coefficients depend only on (in, out) sizes and frames come at a fixed size, so compute
/// them once per pair.
fn axis_coeffs(in_size: u32, out_size: u32) -> Arc<AxisCoeffs> {
    type Cache = Mutex<HashMap<(u32, u32), Arc<AxisCoeffs>>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    let mut map = cache.lock().unwrap_or_else(|p| p.into_inner());
    if map.len() >= 64 && !map.contains_key(&(in_size, out_size)) {
        map.clear(); // bounded: a stream of odd sizes must not grow memory forever
    }
    map.entry((in_size, out_size))
        .or_insert_with(|| Arc::new(AxisCoeffs::new(in_size, out_size)))
        .clone()
}

#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

const ROUND_HALF: i32 = 1 << (PRECISION_BITS - 1);

/// Horizontal pass over source rows `rows`, into a `out_w`-wide RGB buffer.
fn resample_horizontal(
    src: &[u8],
    in_w: usize,
    rows: std::ops::Range<usize>,
    c: &AxisCoeffs,
) -> Vec<u8> {
    let out_w = c.bounds.len();
    let mut out = vec![0u8; out_w * rows.len() * 3];
    for (y, dst) in rows.zip(out.chunks_exact_mut(out_w * 3)) {
        let line = &src[y * in_w * 3..(y + 1) * in_w * 3];
        for (xx, px) in dst.chunks_exact_mut(3).enumerate() {
            let (start, k) = c.of(xx);
            let (mut s0, mut s1, mut s2) = (ROUND_HALF, ROUND_HALF, ROUND_HALF);
            for (&w, p) in k.iter().zip(line[start * 3..].chunks_exact(3)) {
                s0 += p[0] as i32 * w;
                s1 += p[1] as i32 * w;
                s2 += p[2] as i32 * w;
            }
            px[0] = clip8(s0);
            px[1] = clip8(s1);
            px[2] = clip8(s2);
        }
    }
    out
}

/// Vertical pass; `row_offset` is the first source row present in `src` (Pillow shifts the
/// bounds by the same amount after restricting the horizontal pass).
fn resample_vertical(src: &[u8], width: usize, row_offset: usize, c: &AxisCoeffs) -> Vec<u8> {
    let row_len = width * 3;
    let mut out = vec![0u8; row_len * c.bounds.len()];
    let mut acc = vec![0i32; row_len];
    for (yy, dst) in out.chunks_exact_mut(row_len).enumerate() {
        let (start, k) = c.of(yy);
        acc.fill(ROUND_HALF);
        for (i, &w) in k.iter().enumerate() {
            let y = start + i - row_offset;
            for (a, &p) in acc.iter_mut().zip(&src[y * row_len..(y + 1) * row_len]) {
                *a += p as i32 * w;
            }
        }
        for (d, &a) in dst.iter_mut().zip(&acc) {
            *d = clip8(a);
        }
    }
    out
}

/// Bit-exact `PIL.Image.resize((width, height), Image.LANCZOS)` for 8-bit RGB: horizontal pass
/// first (only over the rows the vertical pass reads, stored as u8), then vertical; a pass is
/// skipped when its dimension is unchanged, and an unchanged size returns a copy.
///
/// # Panics
/// If any source or target side is 0.
pub fn resize_lanczos(src: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (in_w, in_h) = src.dimensions();
    assert!(
        in_w > 0 && in_h > 0 && width > 0 && height > 0,
        "resize_lanczos {in_w}x{in_h} -> {width}x{height}: sides must be > 0"
    );
    if (in_w, in_h) == (width, height) {
        return src.clone();
    }
    let vert = (height != in_h).then(|| axis_coeffs(in_h, height));
    let buf = if width != in_w {
        let horiz = axis_coeffs(in_w, width);
        let rows = match &vert {
            Some(v) => {
                let (first, _) = v.bounds[0];
                let (last, n) = v.bounds[v.bounds.len() - 1];
                first..last + n
            }
            None => 0..in_h as usize,
        };
        let first = rows.start;
        let tmp = resample_horizontal(src.as_raw(), in_w as usize, rows, &horiz);
        match &vert {
            Some(v) => resample_vertical(&tmp, width as usize, first, v),
            None => tmp,
        }
    } else {
        let v = vert.expect("size differs in height");
        resample_vertical(src.as_raw(), in_w as usize, 0, &v)
    };
    RgbImage::from_raw(width, height, buf).expect("buffer matches target size")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(w: u32, h: u32, le: usize, tile: usize) -> (usize, usize, usize, usize, usize, usize) {
        let g = tile_grid(w, h, le, tile).unwrap();
        (
            g.resized_width,
            g.resized_height,
            g.refined_width,
            g.refined_height,
            g.rows,
            g.cols,
        )
    }

    #[test]
    fn tile_grid_matches_mtmd_arithmetic() {
        // canonical: longest_edge = tile = 512 gives 1x1 for any frame
        assert_eq!(grid(640, 480, 512, 512), (512, 384, 512, 512, 1, 1));
        assert_eq!(grid(480, 640, 512, 512), (384, 512, 512, 512, 1, 1));
        assert_eq!(grid(512, 512, 512, 512), (512, 512, 512, 512, 1, 1));
        // odd short side is bumped to even: 512 / (640/479) = 383.2 -> 383 -> 384
        assert_eq!(grid(640, 479, 512, 512), (512, 384, 512, 512, 1, 1));
        // HF worked sizes at longest_edge 2048 (research notes §2.1)
        assert_eq!(grid(640, 480, 2048, 512), (2048, 1536, 2048, 1536, 3, 4));
        assert_eq!(grid(1000, 300, 2048, 512), (2048, 614, 2048, 1024, 2, 4));
        assert_eq!(grid(100, 80, 2048, 512), (2048, 1638, 2048, 2048, 4, 4));
        assert_eq!(grid(1920, 1080, 2048, 512), (2048, 1152, 2048, 1536, 3, 4));
        assert_eq!(grid(2048, 512, 1024, 512), (1024, 256, 1024, 512, 1, 2));
        assert_eq!(tile_grid(640, 480, 2048, 512).unwrap().n_tiles(), 13);
    }

    #[test]
    fn tile_grid_rejects_degenerate_sizes() {
        for (w, h, le, t) in [
            (0, 5, 512, 512),
            (5, 5, 0, 512),
            (5, 5, 512, 0),
            (1, 2000, 512, 512),
        ] {
            let e = tile_grid(w, h, le, t).unwrap_err().to_string();
            assert!(e.contains(&format!("{w}x{h}")), "{e}");
        }
    }

    #[test]
    fn frame_at_tile_size_passes_through_unchanged() {
        let img = RgbImage::from_fn(16, 16, |x, y| {
            let i = (y * 16 + x) as u8;
            image::Rgb([i, 255 - i, i.wrapping_mul(7)])
        });
        assert_eq!(resize_lanczos(&img, 16, 16), img);
        let cfg = PreprocessorConfig::default();
        let pv = preprocess(&img, &cfg, 16, 16).unwrap();
        assert_eq!(pv.tensor.dims(), &[2, 3, 16, 16]);
        let v = pv.tensor.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (t, chunk) in v.chunks_exact(3 * 256).enumerate() {
            for (i, p) in img.pixels().enumerate() {
                for c in 0..3 {
                    let want = (p[c] as f64 / 255.0) as f32 * 2.0 - 1.0;
                    assert_eq!(chunk[c * 256 + i], want, "tile {t} ch {c} px {i}");
                }
            }
        }
    }

    #[test]
    fn composite_matches_pillow_at_alpha_extremes() {
        let mut src = image::RgbaImage::new(256, 2);
        for v in 0..256u32 {
            src.put_pixel(v, 0, image::Rgba([v as u8, 255 - v as u8, v as u8, 255]));
            src.put_pixel(v, 1, image::Rgba([v as u8, 0, 17, 0]));
        }
        let out = composite_over_white(&src);
        for v in 0..256u32 {
            let s = src.get_pixel(v, 0);
            assert_eq!(out.get_pixel(v, 0).0, [s[0], s[1], s[2]], "opaque {v}");
            assert_eq!(out.get_pixel(v, 1).0, [255; 3], "transparent {v}");
        }
    }

    #[test]
    fn config_accepts_scalar_mean_and_rejects_other_filters() {
        let cfg = PreprocessorConfig::from_json_str(
            r#"{"image_mean": 0.25, "image_std": [1, 2, 3]}"#,
            "p",
        )
        .unwrap();
        assert_eq!(cfg.image_mean, [0.25; 3]);
        assert_eq!(cfg.image_std, [1.0, 2.0, 3.0]);
        let e = PreprocessorConfig::from_json_str(r#"{"resample": 3}"#, "cfg/pre.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cfg/pre.json") && e.contains("LANCZOS"), "{e}");
        let e = PreprocessorConfig::from_json_str(r#"{"size": {"height": 5}}"#, "cfg/pre.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cfg/pre.json") && e.contains("longest_edge"),
            "{e}"
        );
    }

    #[test]
    fn config_from_file_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.json");
        let e = PreprocessorConfig::from_file(&missing).unwrap_err();
        assert!(matches!(e, Error::Io { .. }) && e.to_string().contains("nope.json"));
        let bad = dir.path().join("preprocessor_config.json");
        std::fs::write(&bad, "{\"do_resize\": 3").unwrap();
        let e = PreprocessorConfig::from_file(&bad).unwrap_err().to_string();
        assert!(e.contains("preprocessor_config.json"), "{e}");
    }

    #[test]
    fn load_frame_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.png");
        let e = load_frame(&missing).unwrap_err();
        assert!(matches!(e, Error::Io { .. }) && e.to_string().contains("missing.png"));

        let text = dir.path().join("notes.png");
        std::fs::write(&text, "this is not an image").unwrap();
        let e = load_frame(&text).unwrap_err();
        assert!(matches!(e, Error::Image { .. }) && e.to_string().contains("notes.png"));

        let deep = dir.path().join("deep.png");
        image::ImageBuffer::<image::Rgb<u16>, _>::new(4, 4)
            .save(&deep)
            .unwrap();
        let e = load_frame(&deep).unwrap_err().to_string();
        assert!(e.contains("deep.png") && e.contains("8-bit"), "{e}");
    }
}
