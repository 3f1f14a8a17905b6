//! Pictures: a bird's-eye view of one scan (points coloured by height) and a top-down map of the world with the
//! drives. Drawn with plotters' bitmap backend without any text (no fonts on these machines).
//!
//! Pure drawing: no ray casting, no simulation state beyond what is passed in.

use super::SimError;
use super::world::{ObjectClass, Solid, World};
use crate::cloud::PointCloud;
use plotters::prelude::*;
use std::path::Path;

fn encode_err(path: &Path, e: impl std::fmt::Display) -> SimError {
    SimError::Encode {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Height colour ramp: blue (low) → cyan → yellow → red (high).
fn ramp(v: f32) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let (r, g, b) = if v < 0.33 {
        let f = v / 0.33;
        (0.1, 0.3 + 0.6 * f, 1.0)
    } else if v < 0.66 {
        let f = (v - 0.33) / 0.33;
        (f, 0.9, 1.0 - f)
    } else {
        let f = (v - 0.66) / 0.34;
        (1.0, 0.9 - 0.8 * f, 0.0)
    };
    RGBColor((r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8)
}

/// Renders a scan (REP-103 sensor frame, z up) seen from above: `half_extent` metres each side, `size` pixels.
pub fn draw_scan(
    cloud: &PointCloud,
    half_extent: f32,
    size: u32,
    path: &Path,
) -> Result<(), SimError> {
    let root = BitMapBackend::new(path, (size, size)).into_drawing_area();
    root.fill(&RGBColor(8, 8, 16))
        .map_err(|e| encode_err(path, e))?;
    let scale = size as f32 / (2.0 * half_extent);
    // draw low points first so that tall structures stay visible
    let mut order: Vec<usize> = (0..cloud.len()).collect();
    order.sort_by(|&a, &b| cloud.points[a].z.total_cmp(&cloud.points[b].z));
    for i in order {
        let p = cloud.points[i];
        let px = ((half_extent - p.y) * scale) as i32; // y left → image left
        let py = ((half_extent - p.x) * scale) as i32; // x forward → image up
        if px < 0 || py < 0 || px >= size as i32 || py >= size as i32 {
            continue;
        }
        let c = ramp((p.z + 1.5) / 8.0);
        root.draw_pixel((px, py), &c)
            .map_err(|e| encode_err(path, e))?;
    }
    // the sensor: a white arrow pointing forward (image up)
    let c = (size / 2) as i32;
    root.draw(&Polygon::new(
        vec![(c, c - 9), (c - 5, c + 5), (c + 5, c + 5)],
        WHITE.filled(),
    ))
    .map_err(|e| encode_err(path, e))?;
    root.present().map_err(|e| encode_err(path, e))
}

/// Renders the world from above (x east → right, y north → up) with each drive's track in its own colour.
pub fn draw_world(world: &World, tracks: &[Vec<[f64; 2]>], path: &Path) -> Result<(), SimError> {
    let [x0, y0, x1, y1] = world.bounds;
    let pad = 10.0;
    let span = (x1 - x0).max(y1 - y0) + 2.0 * pad;
    let size = 1000u32;
    let s = size as f64 / span;
    let px = |x: f64, y: f64| (((x - x0 + pad) * s) as i32, ((y1 + pad - y) * s) as i32);
    let root = BitMapBackend::new(path, (size, size)).into_drawing_area();
    root.fill(&RGBColor(222, 232, 210))
        .map_err(|e| encode_err(path, e))?;
    let path_col = RGBColor(150, 150, 150);
    for &(a, b) in &world.edges {
        let (pa, pb) = (world.nodes[a].xy, world.nodes[b].xy);
        root.draw(&PathElement::new(
            vec![px(pa[0], pa[1]), px(pb[0], pb[1])],
            path_col.stroke_width((3.2 * s).max(1.0) as u32),
        ))
        .map_err(|e| encode_err(path, e))?;
    }
    for (i, p) in world.primitives.iter().enumerate() {
        let color = match p.class {
            ObjectClass::Building if world.district.contains(&i) => RGBColor(170, 80, 60),
            ObjectClass::Building => RGBColor(110, 110, 130),
            ObjectClass::Hall => RGBColor(70, 70, 90),
            ObjectClass::Crown => RGBColor(60, 150, 60),
            ObjectClass::Evergreen => RGBColor(20, 90, 40),
            ObjectClass::Construction => RGBColor(240, 150, 0),
            ObjectClass::SnowPile | ObjectClass::Trunk => continue,
            _ => RGBColor(60, 60, 60),
        };
        match p.solid {
            Solid::Box { center, half, yaw } => {
                let (sn, cs) = (yaw.sin() as f64, yaw.cos() as f64);
                let corners: Vec<(i32, i32)> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .iter()
                    .map(|(a, b)| {
                        let (u, v) = (a * half[0] as f64, b * half[1] as f64);
                        px(
                            center[0] as f64 + cs * u - sn * v,
                            center[1] as f64 + sn * u + cs * v,
                        )
                    })
                    .collect();
                root.draw(&Polygon::new(corners, color.filled()))
                    .map_err(|e| encode_err(path, e))?;
            }
            Solid::Ellipsoid { center, radii } => {
                let r = (radii[0] as f64 * s).max(1.0) as i32;
                root.draw(&Circle::new(
                    px(center[0] as f64, center[1] as f64),
                    r,
                    color.filled(),
                ))
                .map_err(|e| encode_err(path, e))?;
            }
            Solid::Cylinder { base, .. } => {
                root.draw(&Circle::new(
                    px(base[0] as f64, base[1] as f64),
                    1,
                    color.filled(),
                ))
                .map_err(|e| encode_err(path, e))?;
            }
        }
    }
    let palette = [
        RGBColor(30, 60, 220),
        RGBColor(0, 160, 220),
        RGBColor(120, 0, 200),
        RGBColor(220, 30, 30),
        RGBColor(230, 120, 0),
        RGBColor(200, 0, 120),
        RGBColor(0, 140, 80),
        RGBColor(90, 50, 20),
    ];
    for (k, t) in tracks.iter().enumerate() {
        let c = palette[k % palette.len()];
        let off = (k as i32 % 4) - 2; // small offsets so overlapping drives stay visible
        let pts: Vec<(i32, i32)> = t
            .iter()
            .map(|p| {
                let (a, b) = px(p[0], p[1]);
                (a + off, b + off)
            })
            .collect();
        root.draw(&PathElement::new(pts, c.stroke_width(2)))
            .map_err(|e| encode_err(path, e))?;
        if let Some(p) = t.first() {
            root.draw(&Circle::new(px(p[0], p[1]), 5, c.filled()))
                .map_err(|e| encode_err(path, e))?;
        }
    }
    root.present().map_err(|e| encode_err(path, e))
}
