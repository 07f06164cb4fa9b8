//! Top-down picture of an episode, drawn with plotters (SVG, with a PNG twin): room, objects,
//! goal region, path, start and end poses, collisions.

use super::config::SimConfig;
use super::episode::EpisodeSpec;
use super::runner::RunResult;
use super::world::{Object, Pose, Shape};
use crate::{Error, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;

const PX_PER_M: f64 = 100.0;
const MARGIN: u32 = 20;
const HEADER: u32 = 44;
const PATH: RGBColor = RGBColor(27, 79, 156);

type Room<'a, 'b> = DrawingArea<SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The SVG document for `result` run on `spec`.
pub fn trajectory_svg(spec: &EpisodeSpec, cfg: &SimConfig, result: &RunResult) -> Result<String> {
    let w = &spec.world;
    let (rw, rd) = (w.width as f64, w.depth as f64);
    let width = (rw * PX_PER_M) as u32 + 2 * MARGIN;
    let height = (rd * PX_PER_M) as u32 + 2 * MARGIN + HEADER;
    let err =
        |e: &dyn std::fmt::Debug| Error::Invalid(format!("drawing episode {}: {e:?}", spec.seed));
    let outcome = match (result.success, result.time_to_goal_s) {
        (true, Some(t)) => format!("success in {t:.2} s"),
        _ => format!("failure after {:.2} s", result.duration_s),
    };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let text = |s: String, y: i32, size: u32| {
            root.draw(&Text::new(s, (MARGIN as i32, y), ("sans-serif", size)))
                .map_err(|e| err(&e))
        };
        text(format!("\u{201c}{}\u{201d}", spec.instruction), 4, 15)?;
        text(
            format!(
                "seed {}: {outcome}, {} collision(s), path {:.2} m, {} decisions",
                spec.seed,
                result.collisions.len(),
                result.path_length_m(),
                result.decisions.len()
            ),
            24,
            12,
        )?;
        // Metres, y up: the room's corner at the origin.
        let room: Room = root
            .margin(HEADER + MARGIN, MARGIN, MARGIN, MARGIN)
            .apply_coord_spec(Cartesian2d::<RangedCoordf64, RangedCoordf64>::new(
                0.0..rw,
                0.0..rd,
                (0..(rw * PX_PER_M) as i32, 0..(rd * PX_PER_M) as i32),
            ));
        let d = |r: std::result::Result<(), DrawingAreaErrorKind<_>>| r.map_err(|e| err(&e));
        d(room.draw(&Rectangle::new(
            [(0.0, 0.0), (rw, rd)],
            RGBColor(244, 242, 238).filled(),
        )))?;
        d(room.draw(&Rectangle::new(
            [(0.0, 0.0), (rw, rd)],
            RGBColor(51, 51, 51).stroke_width(4),
        )))?;
        if let Some(target) = spec.target() {
            let reach = (cfg.robot.radius_m + cfg.task.goal_radius_m) as f64;
            let mut ring = outline(target, reach);
            ring.push(ring[0]);
            d(room.draw(&DashedPathElement::new(
                ring,
                6,
                4,
                RGBColor(85, 85, 85).stroke_width(2),
            )))?;
        }
        for o in &w.objects {
            let [r, g, b] = o.color.plot_rgb();
            let fill = RGBColor(r, g, b).filled();
            d(room.draw(&Polygon::new(outline(o, 0.0), fill)))?;
            let mut edge = outline(o, 0.0);
            edge.push(edge[0]);
            d(room.draw(&PathElement::new(
                edge,
                RGBColor(34, 34, 34).stroke_width(2),
            )))?;
        }
        let points: Vec<(f64, f64)> = result
            .path
            .iter()
            .step_by(5)
            .chain(result.path.last())
            .map(|p| (p.pose.x as f64, p.pose.y as f64))
            .collect();
        d(room.draw(&PathElement::new(points, PATH.stroke_width(2))))?;
        let radius = cfg.robot.radius_m as f64;
        d(robot(&room, spec.start, radius, false))?;
        if let Some(end) = result.path.last() {
            d(robot(&room, end.pose, radius, true))?;
        }
        for c in &result.collisions {
            d(room.draw(&Cross::new(
                (c.pose.x as f64, c.pose.y as f64),
                6,
                RGBColor(221, 0, 0).stroke_width(3),
            )))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    Ok(svg)
}

/// Writes [`trajectory_svg`] to `path` and its PNG twin beside it (same stem), atomically.
pub fn write_trajectory_svg(
    path: &Path,
    spec: &EpisodeSpec,
    cfg: &SimConfig,
    result: &RunResult,
) -> Result<()> {
    crate::report::write_chart(path, &trajectory_svg(spec, cfg, result)?)
}

/// The object's footprint grown by `grow` metres, as a polygon in room metres: a circle for a
/// ball, the rotated square (with rounded corners when grown) for a cube.
fn outline(o: &Object, grow: f64) -> Vec<(f64, f64)> {
    let (cx, cy, size, yaw) = (o.x as f64, o.y as f64, o.size as f64, o.yaw as f64);
    let arc = |ox: f64, oy: f64, r: f64, from: f64, n: usize| {
        (0..=n).map(move |i| {
            let a = from + std::f64::consts::FRAC_PI_2 * i as f64 / n as f64;
            (ox + r * a.cos(), oy + r * a.sin())
        })
    };
    let local: Vec<(f64, f64)> = match o.shape {
        Shape::Ball => (0..64)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / 64.0;
                ((size + grow) * a.cos(), (size + grow) * a.sin())
            })
            .collect(),
        Shape::Cube => [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
            .iter()
            .enumerate()
            .flat_map(|(k, &(sx, sy))| {
                arc(
                    sx * size,
                    sy * size,
                    grow,
                    k as f64 * std::f64::consts::FRAC_PI_2,
                    8,
                )
            })
            .collect(),
    };
    let (s, c) = yaw.sin_cos();
    local
        .into_iter()
        .map(|(x, y)| (cx + c * x - s * y, cy + s * x + c * y))
        .collect()
}

/// The robot's disc at `pose` (filled at the end of the path) and its heading.
fn robot(
    room: &Room,
    pose: Pose,
    radius: f64,
    filled: bool,
) -> std::result::Result<(), DrawingAreaErrorKind<std::io::Error>> {
    let (x, y, t) = (pose.x as f64, pose.y as f64, pose.theta as f64);
    let px = (radius * PX_PER_M).round() as i32;
    if filled {
        room.draw(&Circle::new((x, y), px, PATH.mix(0.35).filled()))?;
    }
    room.draw(&Circle::new((x, y), px, PATH.stroke_width(2)))?;
    room.draw(&PathElement::new(
        vec![(x, y), (x + radius * t.cos(), y + radius * t.sin())],
        PATH.stroke_width(2),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{episode_seed, sample_episode, ExpertDemo, Task};

    #[test]
    fn the_picture_shows_room_objects_goal_and_path() {
        let cfg = SimConfig::default();
        let spec = (0..)
            .map(|i| sample_episode(episode_seed(8, i), &cfg).unwrap())
            .find(|s| matches!(s.task, Task::GoTo(_)))
            .unwrap();
        let demo = ExpertDemo::new(spec, &cfg).unwrap();
        let svg = trajectory_svg(&demo.spec, &cfg, &demo.result).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        // Every object filled in its colour, as one polygon each.
        assert_eq!(
            svg.matches("<polygon").count(),
            demo.spec.world.objects.len()
        );
        for o in &demo.spec.world.objects {
            let [r, g, b] = o.color.plot_rgb();
            assert!(
                svg.to_uppercase()
                    .contains(&format!("#{r:02X}{g:02X}{b:02X}")),
                "{}",
                o.name()
            );
        }
        // Start and end robots (the end one filled too).
        assert_eq!(svg.matches("<circle").count(), 3);
        // The path: every fifth pose and the last.
        let want = demo.result.path.len().div_ceil(5) + 1;
        let longest = svg
            .split("<polyline")
            .skip(1)
            .filter_map(|p| p.split("points=\"").nth(1)?.split('"').next())
            .map(|pts| pts.split_whitespace().count())
            .max()
            .unwrap();
        assert_eq!(longest, want);
        assert!(svg.contains(&demo.spec.instruction));
        assert!(svg.contains("success in"));

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.svg");
        write_trajectory_svg(&path, &demo.spec, &cfg, &demo.result).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), svg);
        let png = image::open(dir.path().join("t.png")).unwrap();
        assert_eq!(
            png.width(),
            svg.split('"').nth(1).unwrap().parse::<u32>().unwrap()
        );
    }
}
