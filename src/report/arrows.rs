//! A frame with actions drawn on it as arrows, the way the robot would move: seen from above
//! the camera, forward is up. Forward speed sets the arrow's length and turn rate bends it
//! (the unicycle path of that command); a turn in place is an arc around the robot.

use crate::action::Action;
use crate::{Error, Result};
use image::RgbImage;
use plotters::prelude::*;

/// What a full-length arrow and a quarter turn mean, shared by every frame of a page so that
/// arrows compare across frames.
#[derive(Debug, Clone, Copy)]
pub struct Scale {
    /// |linear_x| drawn at the full length (m/s).
    pub linear: f32,
    /// |angular_z| that turns the arrow by 90 degrees over its length (rad/s).
    pub angular: f32,
}

impl Scale {
    /// The largest magnitudes among `actions` (floored, so an all-zero page still draws).
    pub fn covering<'a>(actions: impl IntoIterator<Item = &'a Action>) -> Self {
        actions.into_iter().fold(
            Scale {
                linear: 1e-3,
                angular: 1e-3,
            },
            |s, a| Scale {
                linear: s.linear.max(a.linear_x.abs()),
                angular: s.angular.max(a.angular_z.abs()),
            },
        )
    }
}

/// One action to draw, in its colour.
pub struct Arrow {
    pub action: Action,
    pub color: RGBColor,
}

/// The colours of the demonstration, the reference and the candidate on every page.
pub const TRUTH: RGBColor = RGBColor(44, 160, 44);
pub const REFERENCE: RGBColor = RGBColor(31, 119, 180);
pub const CANDIDATE: RGBColor = RGBColor(214, 39, 40);

/// The page's three arrows in their colours: what should be done (the demonstration or the
/// expert), the reference's answer and the candidate's.
pub fn compared(truth: Action, reference: Action, candidate: Action) -> [Arrow; 3] {
    [
        (truth, TRUTH),
        (reference, REFERENCE),
        (candidate, CANDIDATE),
    ]
    .map(|(action, color)| Arrow { action, color })
}

/// An action as a card line shows it.
pub fn describe(a: &Action) -> String {
    format!("{:.3} m/s, {:.3} rad/s", a.linear_x, a.angular_z)
}

/// Pixels of the path of `a`: from `base`, heading up, `len` pixels at the scale's full speed.
fn path(a: &Action, s: Scale, base: (f64, f64), len: f64) -> Vec<(f64, f64)> {
    const STEPS: usize = 40;
    let v = (a.linear_x / s.linear).clamp(-1.0, 1.0) as f64;
    let turn = (a.angular_z / s.angular).clamp(-1.0, 1.0) as f64 * std::f64::consts::FRAC_PI_2;
    let length = v * len;
    if length.abs() < 0.12 * len {
        // Turning in place (or nearly): an arc around the robot, sweeping the turn.
        let r = 0.18 * len;
        return (0..=STEPS)
            .map(|i| {
                let phi = turn * i as f64 / STEPS as f64;
                (base.0 - r * phi.sin(), base.1 - r * phi.cos())
            })
            .collect();
    }
    let (mut x, mut y, mut heading) = (base.0, base.1, 0.0f64);
    let mut pts = vec![(x, y)];
    for _ in 0..STEPS {
        let ds = length / STEPS as f64;
        // Positive angular_z turns left: counter-clockwise seen from above.
        x -= ds * heading.sin();
        y -= ds * heading.cos();
        heading += turn / STEPS as f64;
        pts.push((x, y));
    }
    pts
}

/// A filled arrowhead at the end of `pts`, pointing along its last segment.
fn head(pts: &[(f64, f64)], size: f64) -> Vec<(i32, i32)> {
    let n = pts.len();
    let (tip, prev) = (pts[n - 1], pts[n.saturating_sub(4)]);
    let (dx, dy) = (tip.0 - prev.0, tip.1 - prev.1);
    let norm = (dx * dx + dy * dy).sqrt().max(1e-9);
    let (ux, uy) = (dx / norm, dy / norm);
    let back = (tip.0 - size * ux, tip.1 - size * uy);
    let (px, py) = (-uy * size * 0.55, ux * size * 0.55);
    [tip, (back.0 + px, back.1 + py), (back.0 - px, back.1 - py)]
        .iter()
        .map(|&(x, y)| (x.round() as i32, y.round() as i32))
        .collect()
}

/// `frame` enlarged to at least `min_width` pixels (whole multiples, so pixels stay square and
/// sharp) with each arrow drawn from the bottom centre; returns the PNG bytes.
pub fn draw_actions(
    frame: &RgbImage,
    arrows: &[Arrow],
    scale: Scale,
    min_width: u32,
) -> Result<Vec<u8>> {
    let k = min_width.div_ceil(frame.width().max(1)).max(1);
    let mut img = image::imageops::resize(
        frame,
        frame.width() * k,
        frame.height() * k,
        image::imageops::FilterType::Nearest,
    );
    let (w, h) = img.dimensions();
    {
        let buf: &mut [u8] = &mut img;
        let root = BitMapBackend::with_buffer(buf, (w, h)).into_drawing_area();
        let base = (w as f64 / 2.0, h as f64 * 0.94);
        let len = h as f64 * 0.6;
        let err =
            |e: &dyn std::fmt::Debug| Error::Invalid(format!("drawing actions on a frame: {e:?}"));
        let stroke = (h as f64 / 90.0).clamp(2.0, 6.0) as u32;
        let centre = (base.0 as i32, base.1 as i32);
        let mut stops = 0;
        for a in arrows {
            // A stop has no path: a ring around the robot, each stop's a size larger, so
            // stops that agree all show.
            if a.action.linear_x.abs() < 1e-6 && a.action.angular_z.abs() < 1e-6 {
                let r = (h / 60).max(3) as i32 + (2 + 2 * stops) * stroke as i32;
                stops += 1;
                root.draw(&Circle::new(centre, r, WHITE.stroke_width(stroke + 3)))
                    .map_err(|e| err(&e))?;
                root.draw(&Circle::new(centre, r, a.color.stroke_width(stroke)))
                    .map_err(|e| err(&e))?;
                continue;
            }
            let pts = path(&a.action, scale, base, len);
            let px: Vec<(i32, i32)> = pts
                .iter()
                .map(|&(x, y)| (x.round() as i32, y.round() as i32))
                .collect();
            // A white casing keeps each arrow visible on any background.
            root.draw(&PathElement::new(
                px.clone(),
                WHITE.stroke_width(stroke + 3),
            ))
            .map_err(|e| err(&e))?;
            root.draw(&PathElement::new(px, a.color.stroke_width(stroke)))
                .map_err(|e| err(&e))?;
            let size = stroke as f64 * 4.0;
            root.draw(&Polygon::new(head(&pts, size + 3.0), WHITE.filled()))
                .map_err(|e| err(&e))?;
            root.draw(&Polygon::new(head(&pts, size), a.color.filled()))
                .map_err(|e| err(&e))?;
        }
        root.draw(&Circle::new(centre, (h / 60).max(3) as i32, BLACK.filled()))
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| Error::Invalid(format!("encoding a frame as PNG: {e}")))?;
    Ok(png)
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: Scale = Scale {
        linear: 0.5,
        angular: 1.0,
    };

    #[test]
    fn forward_speed_is_length_and_turn_rate_bends_left_or_right() {
        let base = (100.0, 200.0);
        let straight = path(
            &Action {
                linear_x: 0.5,
                angular_z: 0.0,
            },
            S,
            base,
            100.0,
        );
        let end = straight.last().unwrap();
        assert!(
            (end.0 - 100.0).abs() < 1e-9 && (end.1 - 100.0).abs() < 1e-9,
            "{end:?}"
        );
        let half = path(
            &Action {
                linear_x: 0.25,
                angular_z: 0.0,
            },
            S,
            base,
            100.0,
        );
        assert!((half.last().unwrap().1 - 150.0).abs() < 1e-9);
        // Positive angular_z is a left turn: the path ends left of the start (smaller x).
        let left = path(
            &Action {
                linear_x: 0.5,
                angular_z: 1.0,
            },
            S,
            base,
            100.0,
        );
        assert!(left.last().unwrap().0 < 80.0);
        let right = path(
            &Action {
                linear_x: 0.5,
                angular_z: -1.0,
            },
            S,
            base,
            100.0,
        );
        assert!(right.last().unwrap().0 > 120.0);
        // Turning in place: an arc at a fixed radius around the robot.
        let spin = path(
            &Action {
                linear_x: 0.0,
                angular_z: 1.0,
            },
            S,
            base,
            100.0,
        );
        for p in &spin {
            let r = ((p.0 - base.0).powi(2) + (p.1 - base.1).powi(2)).sqrt();
            assert!((r - 18.0).abs() < 1e-9);
        }
        assert!(spin.last().unwrap().0 < base.0);
    }

    #[test]
    fn arrows_are_drawn_in_their_colours_on_the_enlarged_frame() {
        let frame = RgbImage::from_pixel(32, 24, image::Rgb([90, 90, 90]));
        let arrows = [
            Arrow {
                action: Action {
                    linear_x: 0.5,
                    angular_z: 0.0,
                },
                color: REFERENCE,
            },
            Arrow {
                action: Action {
                    linear_x: 0.5,
                    angular_z: -1.0,
                },
                color: CANDIDATE,
            },
        ];
        let png = draw_actions(&frame, &arrows, S, 256).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (256, 192));
        let count = |c: RGBColor| img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
        assert!(count(REFERENCE) > 100 && count(CANDIDATE) > 100);
        // The straight arrow runs up the centre column; the right turn ends right of it.
        assert_eq!(
            img.get_pixel(128, 100).0,
            [REFERENCE.0, REFERENCE.1, REFERENCE.2]
        );
        let right_of_centre = img
            .enumerate_pixels()
            .filter(|(x, _, p)| *x > 160 && p.0 == [CANDIDATE.0, CANDIDATE.1, CANDIDATE.2])
            .count();
        assert!(right_of_centre > 20);
        assert_eq!(Scale::covering(&[]).linear, 1e-3);
    }

    #[test]
    fn stops_that_agree_are_rings_that_all_show() {
        let frame = RgbImage::from_pixel(32, 24, image::Rgb([90, 90, 90]));
        let stop = Action {
            linear_x: 0.0,
            angular_z: 0.0,
        };
        let arrows = [TRUTH, REFERENCE].map(|color| Arrow {
            action: stop,
            color,
        });
        let png = draw_actions(&frame, &arrows, S, 256).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        let count = |c: RGBColor| img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
        assert!(count(TRUTH) > 50 && count(REFERENCE) > 50);
    }
}
