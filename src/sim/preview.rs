//! Pictures: a bird's-eye view of one scan (points coloured by height) and a top-down map of the world with the
//! drives (title, axes in metres, legend; the font is [`crate::plot`]'s). Drawn with plotters' bitmap backend.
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

/// Lowest and highest heights of the scan colour ramp, metres in the sensor frame.
const RAMP_Z: (f32, f32) = (-1.5, 6.5);

/// Renders a scan (REP-103 sensor frame, z up) seen from above, `half_extent` metres each side, on a `size` ×
/// `size` pixel image: `title` at the top, forward (x) up, left (y) to the left, both axes in metres, points
/// coloured by height with a legend of the colour scale and the sensor's marker.
pub fn draw_scan(
    cloud: &PointCloud,
    half_extent: f32,
    size: u32,
    title: &str,
    path: &Path,
) -> Result<(), SimError> {
    use crate::plot::{axis_style, draw_legend, fonts, label_style, titled};
    fonts().map_err(|e| encode_err(path, e))?;
    let root = BitMapBackend::new(path, (size, size)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| encode_err(path, e))?;
    let area = titled(&root, title).map_err(|e| encode_err(path, e))?;
    let h = f64::from(half_extent);
    // Chart coordinates: (−y, x), so that forward is up and left is left; the horizontal tick labels undo the sign.
    let mut c = ChartBuilder::on(&area)
        .margin(crate::plot::MARGIN_PX)
        .x_label_area_size(crate::plot::X_LABEL_AREA_PX)
        .y_label_area_size(crate::plot::Y_LABEL_AREA_PX)
        .build_cartesian_2d(-h..h, -h..h)
        .map_err(|e| encode_err(path, e))?;
    c.plotting_area()
        .fill(&RGBColor(8, 8, 16))
        .map_err(|e| encode_err(path, e))?;
    let left = |v: &f64| format!("{:.0}", -v + 0.0);
    let fwd = |v: &f64| format!("{v:.0}");
    c.configure_mesh()
        .x_desc("y (m), positive to the sensor's left")
        .y_desc("x (m), forward")
        .x_label_formatter(&left)
        .y_label_formatter(&fwd)
        .axis_desc_style(axis_style())
        .label_style(label_style())
        .bold_line_style(RGBColor(45, 45, 60))
        .light_line_style(RGBColor(20, 20, 32))
        .draw()
        .map_err(|e| encode_err(path, e))?;
    // Low points first, so that tall structures stay visible.
    let mut order: Vec<usize> = (0..cloud.len())
        .filter(|&i| {
            let p = cloud.points[i];
            p.x.abs() < half_extent && p.y.abs() < half_extent
        })
        .collect();
    order.sort_by(|&a, &b| cloud.points[a].z.total_cmp(&cloud.points[b].z));
    let share = |z: f32| (z - RAMP_Z.0) / (RAMP_Z.1 - RAMP_Z.0);
    c.draw_series(order.iter().map(|&i| {
        let p = cloud.points[i];
        Pixel::new((-f64::from(p.y), f64::from(p.x)), ramp(share(p.z)))
    }))
    .map_err(|e| encode_err(path, e))?;
    // The colour scale, as legend entries from the lowest to the highest height.
    for k in 0..5 {
        let z = RAMP_Z.0 + (RAMP_Z.1 - RAMP_Z.0) * k as f32 / 4.0;
        let col = ramp(share(z));
        let label = if k == 0 {
            format!("height z ≤ {z:.1} m")
        } else if k == 4 {
            format!("height z ≥ {z:.1} m")
        } else {
            format!("height z = {z:.1} m")
        };
        c.draw_series(std::iter::empty::<Rectangle<(f64, f64)>>())
            .map_err(|e| encode_err(path, e))?
            .label(label)
            .legend(move |(x, y)| Rectangle::new([(x - 6, y - 5), (x + 6, y + 5)], col.filled()));
    }
    // The sensor: a white arrow pointing forward (image up).
    let (pw, _) = c.plotting_area().dim_in_pixel();
    let m = 2.0 * h / f64::from(pw.max(1)); // metres per pixel
    let arrow = |cx: f64, cy: f64, m: f64| {
        vec![
            (cx, cy + 9.0 * m),
            (cx - 5.0 * m, cy - 5.0 * m),
            (cx + 5.0 * m, cy - 5.0 * m),
        ]
    };
    c.draw_series(std::iter::once(Polygon::new(
        arrow(0.0, 0.0, m),
        WHITE.filled(),
    )))
    .map_err(|e| encode_err(path, e))?
    .label("the sensor, pointing forward")
    .legend(|(x, y)| {
        Polygon::new(
            vec![(x, y - 6), (x - 5, y + 5), (x + 5, y + 5)],
            RGBColor(60, 60, 60).filled(),
        )
    });
    draw_legend(&mut c, SeriesLabelPosition::UpperRight).map_err(|e| encode_err(path, e))?;
    root.present().map_err(|e| encode_err(path, e))
}

/// One drive's track for [`draw_world`]: its legend label and planar positions (x east, y north), metres.
pub type Track = (String, Vec<[f64; 2]>);

/// Renders the world from above (x east → right, y north → up, metres on both axes) with a title, axes, each
/// drive's track in its own colour (a dot at its start) and a legend of the drives and the object classes.
pub fn draw_world(world: &World, tracks: &[Track], path: &Path) -> Result<(), SimError> {
    crate::plot::fonts().map_err(|e| encode_err(path, e))?;
    let [x0, y0, x1, y1] = world.bounds;
    let pad = 10.0;
    let b = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    let root = BitMapBackend::new(path, (1100, 1100)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| encode_err(path, e))?;
    let (area, b) = crate::plot::titled_metric_area(
        &root,
        &format!("Simulated campus and its {} drives", tracks.len()),
        b,
    )
    .map_err(|e| encode_err(path, e))?;
    let mut c = crate::plot::metric_chart(&area, b).map_err(|e| encode_err(path, e))?;
    let (pw, _) = c.plotting_area().dim_in_pixel();
    let s = f64::from(pw) / (b.1 - b.0); // pixels per metre
    let ground = RGBColor(222, 232, 210);
    c.draw_series(std::iter::once(Rectangle::new(
        [(x0, y0), (x1, y1)],
        ground.filled(),
    )))
    .map_err(|e| encode_err(path, e))?;
    let path_col = RGBColor(150, 150, 150);
    let road_px = (3.2 * s).max(1.0) as u32;
    c.draw_series(world.edges.iter().map(|&(a, bb)| {
        let (pa, pb) = (world.nodes[a].xy, world.nodes[bb].xy);
        PathElement::new(
            vec![(pa[0], pa[1]), (pb[0], pb[1])],
            path_col.stroke_width(road_px),
        )
    }))
    .map_err(|e| encode_err(path, e))?
    .label("paths")
    .legend(move |(x, y)| PathElement::new(vec![(x - 8, y), (x + 8, y)], path_col.stroke_width(4)));
    let classes = [
        ("buildings", RGBColor(110, 110, 130)),
        ("look-alike district", RGBColor(170, 80, 60)),
        ("halls (driven through)", RGBColor(70, 70, 90)),
        ("deciduous trees", RGBColor(60, 150, 60)),
        ("evergreens", RGBColor(20, 90, 40)),
        ("construction", RGBColor(240, 150, 0)),
        ("small objects", RGBColor(60, 60, 60)),
    ];
    let colour_of = |i: usize, class: ObjectClass| -> Option<RGBColor> {
        Some(match class {
            ObjectClass::Building if world.district.contains(&i) => classes[1].1,
            ObjectClass::Building => classes[0].1,
            ObjectClass::Hall => classes[2].1,
            ObjectClass::Crown => classes[3].1,
            ObjectClass::Evergreen => classes[4].1,
            ObjectClass::Construction => classes[5].1,
            ObjectClass::SnowPile | ObjectClass::Trunk => return None,
            _ => classes[6].1,
        })
    };
    for (i, p) in world.primitives.iter().enumerate() {
        let Some(color) = colour_of(i, p.class) else {
            continue;
        };
        match p.solid {
            Solid::Box { center, half, yaw } => {
                let (sn, cs) = (yaw.sin() as f64, yaw.cos() as f64);
                let corners: Vec<(f64, f64)> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .iter()
                    .map(|(a, bb)| {
                        let (u, v) = (a * half[0] as f64, bb * half[1] as f64);
                        (
                            center[0] as f64 + cs * u - sn * v,
                            center[1] as f64 + sn * u + cs * v,
                        )
                    })
                    .collect();
                c.draw_series(std::iter::once(Polygon::new(corners, color.filled())))
                    .map_err(|e| encode_err(path, e))?;
            }
            Solid::Ellipsoid { center, radii } => {
                let r = (radii[0] as f64 * s).max(1.0) as i32;
                c.draw_series(std::iter::once(Circle::new(
                    (center[0] as f64, center[1] as f64),
                    r,
                    color.filled(),
                )))
                .map_err(|e| encode_err(path, e))?;
            }
            Solid::Cylinder { base, .. } => {
                c.draw_series(std::iter::once(Circle::new(
                    (base[0] as f64, base[1] as f64),
                    1,
                    color.filled(),
                )))
                .map_err(|e| encode_err(path, e))?;
            }
        }
    }
    for (label, col) in classes {
        c.draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
            .map_err(|e| encode_err(path, e))?
            .label(label)
            .legend(move |(x, y)| Rectangle::new([(x - 6, y - 6), (x + 6, y + 6)], col.filled()));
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
    for (k, (label, t)) in tracks.iter().enumerate() {
        let col = palette[k % palette.len()];
        // small offsets (in pixels) so that overlapping drives stay visible
        let off = ((k as i32 % 4) - 2) as f64 / s;
        let pts: Vec<(f64, f64)> = t.iter().map(|p| (p[0] + off, p[1] + off)).collect();
        c.draw_series(std::iter::once(PathElement::new(pts, col.stroke_width(2))))
            .map_err(|e| encode_err(path, e))?
            .label(format!("drive {label}"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x - 8, y), (x + 8, y)], col.stroke_width(3))
            });
        if let Some(p) = t.first() {
            c.draw_series(std::iter::once(Circle::new((p[0], p[1]), 5, col.filled())))
                .map_err(|e| encode_err(path, e))?;
        }
    }
    crate::plot::draw_legend(&mut c, SeriesLabelPosition::UpperRight)
        .map_err(|e| encode_err(path, e))?;
    root.present().map_err(|e| encode_err(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn a_scan_picture_has_its_title_axes_and_height_colours() {
        // A wall 20 m ahead, 0 to 6 m high, and a ground ring at 10 m.
        let mut pts = Vec::new();
        for i in 0..400 {
            let t = f32::from(i as u16) / 400.0;
            pts.push(Point3::new(20.0, -10.0 + 20.0 * t, 6.0 * t));
            let a = std::f32::consts::TAU * t;
            pts.push(Point3::new(10.0 * a.cos(), 10.0 * a.sin(), -1.5));
        }
        let cloud = PointCloud::from_points(pts);
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("scan.png");
        draw_scan(&cloud, 50.0, 800, "A test scan from above", &png).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        let count = |rows: std::ops::Range<u32>,
                     cols: std::ops::Range<u32>,
                     f: &dyn Fn([u8; 3]) -> bool| {
            rows.flat_map(|y| cols.clone().map(move |x| (x, y)))
                .filter(|&(x, y)| f(img.get_pixel(x, y).0))
                .count()
        };
        let dark = |p: [u8; 3]| p.iter().map(|&v| u32::from(v)).sum::<u32>() < 300;
        // The title, centred in the top 40 rows, on white.
        assert!(count(0..40, 200..600, &dark) > 300, "no title text");
        // The axis descriptions: the bottom 25 rows and the leftmost 30 columns.
        assert!(
            count(775..800, 150..750, &dark) > 200,
            "no x-axis description"
        );
        assert!(count(150..650, 0..30, &dark) > 100, "no y-axis description");
        // Inside the plotting area, away from the legend (upper right): the dark background, the ground ring in
        // the lowest colour and the top of the wall in warm colours.
        let (rows, cols) = (150..650, 250..550);
        let background = count(rows.clone(), cols.clone(), &|p| p == [8, 8, 16]);
        assert!(background > 50_000, "{background} background pixels");
        let low = ramp(0.0);
        let ring = count(rows.clone(), cols.clone(), &|p| p == [low.0, low.1, low.2]);
        assert!(ring > 200, "{ring} pixels of the ground ring");
        let warm = count(rows, cols, &|p| p[0] > 200 && p[2] < 100);
        assert!(warm > 30, "{warm} warm pixels of the wall's top");
    }
}
