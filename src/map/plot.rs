//! A bird's-eye PNG of a map in two panels: the nodes coloured by mapping drive (legend: the drives), and the node
//! density (nodes per 10 m × 10 m cell, with a colour scale). Titles, axes in metres. Drawing only; it reads
//! nothing but the [`Map`] it is given.

use super::{Map, MapError};
pub use crate::plot::{PALETTE, grid_lines, square_bounds};
use crate::plot::{draw_legend, fonts, metric_chart, titled_metric_area};
use plotters::prelude::*;
use std::path::Path;

/// Side of a density cell, metres.
pub const DENSITY_CELL_M: f64 = 10.0;

/// Node counts per [`DENSITY_CELL_M`] cell: `(cell x0, cell y0, count)` for every non-empty cell.
pub fn node_density(map: &Map) -> Vec<(f64, f64, usize)> {
    let mut cells = std::collections::BTreeMap::<(i64, i64), usize>::new();
    for n in map.nodes() {
        if n.x.is_finite() && n.y.is_finite() {
            let k = (
                (n.x / DENSITY_CELL_M).floor() as i64,
                (n.y / DENSITY_CELL_M).floor() as i64,
            );
            *cells.entry(k).or_default() += 1;
        }
    }
    cells
        .into_iter()
        .map(|((i, j), c)| (i as f64 * DENSITY_CELL_M, j as f64 * DENSITY_CELL_M, c))
        .collect()
}

/// White → dark blue for a share in [0, 1].
fn density_colour(v: f64) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * v) as u8;
    RGBColor(lerp(225.0, 8.0), lerp(235.0, 48.0), lerp(250.0, 107.0))
}

/// Draws the map to a PNG of `size` × `size` pixels per panel (two panels side by side).
pub fn plot_map(map: &Map, out: &Path, size: u32) -> Result<(), MapError> {
    let err = |e: String| MapError::Io {
        path: out.to_path_buf(),
        source: std::io::Error::other(e),
    };
    fonts().map_err(|e| err(e.to_string()))?;
    let b = square_bounds(map.nodes().iter().map(|n| (n.x, n.y)), 5.0);
    let root = BitMapBackend::new(out, (2 * size, size)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let panels = root.split_evenly((1, 2));
    let drives = &map.meta().drives;
    let (area, b1) = titled_metric_area(
        &panels[0],
        &format!(
            "Map: {} nodes from {} mapping drive{}",
            map.nodes().len(),
            drives.len(),
            if drives.len() == 1 { "" } else { "s" }
        ),
        b,
    )
    .map_err(|e| err(e.to_string()))?;
    let mut chart = metric_chart(&area, b1).map_err(|e| err(e.to_string()))?;
    let count = drives.len().max(
        1 + map
            .nodes()
            .iter()
            .map(|n| n.drive as usize)
            .max()
            .unwrap_or(0),
    );
    for d in 0..count {
        let col = PALETTE[d % PALETTE.len()];
        let name = drives
            .get(d)
            .cloned()
            .unwrap_or_else(|| format!("drive {d}"));
        chart
            .draw_series(
                map.nodes()
                    .iter()
                    .filter(|n| n.drive as usize == d)
                    .map(|n| Circle::new((n.x, n.y), 2, col.filled())),
            )
            .map_err(|e| err(e.to_string()))?
            .label(name)
            .legend(move |(x, y)| Circle::new((x, y), 4, col.filled()));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperRight).map_err(|e| err(e.to_string()))?;

    let cells = node_density(map);
    let max = cells.iter().map(|c| c.2).max().unwrap_or(1).max(1);
    let (area, b2) = titled_metric_area(
        &panels[1],
        &format!("Node density (nodes per {DENSITY_CELL_M:.0} m × {DENSITY_CELL_M:.0} m cell)"),
        b,
    )
    .map_err(|e| err(e.to_string()))?;
    let mut chart = metric_chart(&area, b2).map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(cells.iter().map(|&(x, y, c)| {
            Rectangle::new(
                [(x, y), (x + DENSITY_CELL_M, y + DENSITY_CELL_M)],
                density_colour(c as f64 / max as f64).filled(),
            )
        }))
        .map_err(|e| err(e.to_string()))?;
    // The colour scale: four legend entries from one node to the densest cell.
    let steps = [1, max.div_ceil(3).max(1), (2 * max).div_ceil(3).max(1), max];
    let mut shown = Vec::new();
    for s in steps {
        if shown.contains(&s) {
            continue;
        }
        shown.push(s);
        let col = density_colour(s as f64 / max as f64);
        chart
            .draw_series(std::iter::empty::<Rectangle<(f64, f64)>>())
            .map_err(|e| err(e.to_string()))?
            .label(format!("{s} node{}", if s == 1 { "" } else { "s" }))
            .legend(move |(x, y)| Rectangle::new([(x - 6, y - 6), (x + 6, y + 6)], col.filled()));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperRight).map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::format::write_map;
    use crate::map::{MapData, MapMeta, MapNode, Preprocess};
    use crate::net::descriptor::DescriptorKind;

    fn node(x: f64, y: f64, drive: u32) -> MapNode {
        MapNode {
            x,
            y,
            z: 0.0,
            yaw: 0.0,
            roll: 0.0,
            pitch: 0.0,
            drive,
            stamp_ns: 0,
        }
    }

    /// A map of 20 nodes of drive "a" in the cell [0, 10) × [0, 10) and 2 of drive "b" in [-10, 0) × [-10, 0).
    fn two_cell_map(dir: &Path) -> Map {
        let mut nodes: Vec<MapNode> = (0..20)
            .map(|i| node(0.5 + 0.4 * f64::from(i), 5.0, 0))
            .collect();
        nodes.extend([node(-5.0, -5.0, 1), node(-4.0, -6.0, 1)]);
        let n = nodes.len();
        let data = MapData {
            meta: MapMeta {
                weights_id: "test".into(),
                descriptor_kind: DescriptorKind::Scancontext,
                spacing: 1.0,
                preprocess: Preprocess::default(),
                drives: vec!["a".into(), "b".into()],
                fine_calibration: None,
            },
            nodes,
            descriptor_dim: 1,
            descriptors: vec![0.0; n],
            cloud_offsets: vec![0; n + 1],
            cloud_points: Vec::new(),
        };
        let path = dir.join("m.safetensors");
        write_map(&path, &data).unwrap();
        Map::open(&path).unwrap()
    }

    /// Pixels of `img` in `cols` × `rows` for which `f` holds.
    fn count(
        img: &image::RgbImage,
        cols: std::ops::Range<u32>,
        rows: std::ops::Range<u32>,
        f: impl Fn([u8; 3]) -> bool,
    ) -> usize {
        rows.flat_map(|y| cols.clone().map(move |x| (x, y)))
            .filter(|&(x, y)| f(img.get_pixel(x, y).0))
            .count()
    }

    #[test]
    fn the_density_counts_nodes_per_cell() {
        let dir = tempfile::tempdir().unwrap();
        let map = two_cell_map(dir.path());
        assert_eq!(node_density(&map), vec![(-10.0, -10.0, 2), (0.0, 0.0, 20)]);
    }

    #[test]
    fn the_map_plot_has_titles_drives_and_a_density_panel() {
        let dir = tempfile::tempdir().unwrap();
        let map = two_cell_map(dir.path());
        let png = dir.path().join("map.png");
        plot_map(&map, &png, 500).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1000, 500));
        let dark = |p: [u8; 3]| p.iter().map(|&v| u32::from(v)).sum::<u32>() < 3 * 100;
        // Each panel's title lies in its top 40 rows: a blank band there means the text was not drawn.
        for cols in [50..450, 550..950] {
            let ink = count(&img, cols.clone(), 0..40, dark);
            assert!(ink > 300, "{ink} dark pixels in the title band {cols:?}");
        }
        // Left panel: the nodes of both drives in their legend colours.
        for col in [PALETTE[0], PALETTE[1]] {
            let want = [col.0, col.1, col.2];
            let n = count(&img, 0..500, 40..500, |p| p == want);
            assert!(n > 20, "{n} pixels of drive colour {want:?}");
        }
        // Right panel: the 20-node cell (10 m × 10 m, a block of thousands of pixels) in the densest colour;
        // the colour scale's legend swatch alone is 13 × 13 pixels.
        let d = density_colour(1.0);
        let densest = count(&img, 500..1000, 40..500, |p| p == [d.0, d.1, d.2]);
        assert!(densest > 5000, "{densest} pixels in the densest colour");
        let l = density_colour(2.0 / 20.0);
        let light = count(&img, 500..1000, 40..500, |p| p == [l.0, l.1, l.2]);
        assert!(light > 5000, "{light} pixels in the 2-node cell's colour");
    }
}
