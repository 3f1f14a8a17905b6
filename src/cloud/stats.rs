//! Summary statistics of a cloud (bounds, range distribution, attribute ranges) for `inspect` and reports.
//! Pure computation, no I/O.

use super::PointCloud;
use serde::Serialize;

/// Summary of one cloud. Ranges are distances from the frame origin (the sensor for a scan).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CloudStats {
    /// Number of points.
    pub points: usize,
    /// Axis-aligned minimum corner, metres.
    pub min: Option<[f32; 3]>,
    /// Axis-aligned maximum corner, metres.
    pub max: Option<[f32; 3]>,
    /// Smallest range, metres.
    pub range_min: Option<f32>,
    /// Median range, metres.
    pub range_median: Option<f32>,
    /// Largest range, metres.
    pub range_max: Option<f32>,
    /// Percentage of points closer than 50 m (the crop radius of the paper).
    pub percent_within_50m: Option<f64>,
    /// Smallest and largest intensity, when the cloud has intensity.
    pub intensity: Option<[f32; 2]>,
    /// Smallest and largest ring index, when the cloud has rings.
    pub ring: Option<[u16; 2]>,
}

impl CloudStats {
    /// Computes the statistics of `cloud`.
    pub fn of(cloud: &PointCloud) -> Self {
        let bounds = cloud.bounds();
        let mut ranges: Vec<f32> = cloud.points.iter().map(|p| p.coords.norm()).collect();
        ranges.sort_by(f32::total_cmp);
        let n = ranges.len();
        let within = ranges.partition_point(|&r| r < 50.0);
        let fold_minmax = |v: &[f32]| {
            v.iter().fold(None, |acc: Option<[f32; 2]>, &x| match acc {
                None => Some([x, x]),
                Some([lo, hi]) => Some([lo.min(x), hi.max(x)]),
            })
        };
        Self {
            points: n,
            min: bounds.map(|(lo, _)| [lo.x, lo.y, lo.z]),
            max: bounds.map(|(_, hi)| [hi.x, hi.y, hi.z]),
            range_min: ranges.first().copied(),
            range_median: (n > 0).then(|| ranges[n / 2]),
            range_max: ranges.last().copied(),
            percent_within_50m: (n > 0).then(|| 100.0 * within as f64 / n as f64),
            intensity: cloud.intensity.as_deref().and_then(fold_minmax),
            ring: cloud
                .ring
                .as_ref()
                .and_then(|r| Some([*r.iter().min()?, *r.iter().max()?])),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn stats_by_hand() {
        let c = PointCloud {
            points: vec![
                Point3::new(3.0, 4.0, 0.0),
                Point3::new(0.0, 0.0, 60.0),
                Point3::new(-1.0, 0.0, 0.0),
            ],
            intensity: Some(vec![5.0, 1.0, 3.0]),
            ring: Some(vec![4, 2, 9]),
        };
        let s = CloudStats::of(&c);
        assert_eq!(
            (s.range_min, s.range_median, s.range_max),
            (Some(1.0), Some(5.0), Some(60.0))
        );
        assert!((s.percent_within_50m.unwrap() - 200.0 / 3.0).abs() < 1e-9);
        assert_eq!(s.min, Some([-1.0, 0.0, 0.0]));
        assert_eq!((s.intensity, s.ring), (Some([1.0, 5.0]), Some([2, 9])));
        let e = CloudStats::of(&PointCloud::default());
        assert_eq!((e.points, e.range_median, e.intensity), (0, None, None));
    }
}
