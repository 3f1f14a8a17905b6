//! Pure point-cloud filters: range crop, voxel-grid downsampling, RANSAC ground-plane removal and the two
//! normalisations of docs/minkunext.md §4.2. Each takes a cloud and returns a new one; none does I/O.

use super::PointCloud;
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// Keeps points whose distance from the origin lies in `[min_range, max_range)` (the reference crops with a strict
/// `< 50 m`).
pub fn crop_range(cloud: &PointCloud, min_range: f32, max_range: f32) -> PointCloud {
    let (lo2, hi2) = (min_range * min_range, max_range * max_range);
    cloud.filter(|_, p| {
        let r2 = p.coords.norm_squared();
        r2 >= lo2 && r2 < hi2
    })
}

/// Voxel-grid downsampling with Open3D's semantics: grid origin = min bound − voxel/2, one output point per
/// occupied voxel at the centroid of its points (intensity averaged, ring of the first point). Output order is
/// the order in which voxels are first met, so the result is deterministic.
pub fn voxel_downsample(cloud: &PointCloud, voxel: f32) -> PointCloud {
    assert!(voxel > 0.0, "voxel size must be positive");
    let Some((lo, _)) = cloud.bounds() else {
        return PointCloud::default();
    };
    let inv = 1.0 / voxel as f64;
    let origin = lo.coords.cast::<f64>() - Vector3::repeat(voxel as f64 * 0.5);
    let mut slot: HashMap<(i64, i64, i64), usize> = HashMap::with_capacity(cloud.len() / 2);
    let mut sums: Vec<(Vector3<f64>, f64, u32, usize)> = Vec::new();
    for (i, p) in cloud.points.iter().enumerate() {
        let q = (p.coords.cast::<f64>() - origin) * inv;
        let key = (q.x.floor() as i64, q.y.floor() as i64, q.z.floor() as i64);
        let s = *slot.entry(key).or_insert_with(|| {
            sums.push((Vector3::zeros(), 0.0, 0, i));
            sums.len() - 1
        });
        let e = &mut sums[s];
        e.0 += p.coords.cast::<f64>();
        e.1 += cloud.intensity.as_ref().map_or(0.0, |v| v[i] as f64);
        e.2 += 1;
    }
    PointCloud {
        points: sums
            .iter()
            .map(|(s, _, n, _)| Point3::from((s / *n as f64).cast::<f32>()))
            .collect(),
        intensity: cloud.intensity.as_ref().map(|_| {
            sums.iter()
                .map(|(_, s, n, _)| (s / *n as f64) as f32)
                .collect()
        }),
        ring: cloud
            .ring
            .as_ref()
            .map(|r| sums.iter().map(|e| r[e.3]).collect()),
    }
}

/// Parameters of RANSAC plane fitting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneRansacParams {
    /// A point is an inlier when its distance to the plane is below this, metres.
    pub distance_threshold: f32,
    /// Number of 3-point hypotheses.
    pub iterations: usize,
    /// Seed of the hypothesis sampler: same seed, same plane.
    pub seed: u64,
}

impl Default for PlaneRansacParams {
    fn default() -> Self {
        Self {
            distance_threshold: 0.1,
            iterations: 1000,
            seed: 0,
        }
    }
}

/// A fitted plane `n·p + d = 0` (|n| = 1) and the indices of its inliers.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneFit {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Offset d.
    pub d: f64,
    /// Indices of the inlier points, increasing.
    pub inliers: Vec<usize>,
}

/// RANSAC plane segmentation as Open3D's `segment_plane` (best hypothesis by inlier count, ties by smaller mean
/// distance), seeded. Returns `None` for clouds with fewer than 3 points or no non-degenerate sample.
pub fn fit_plane_ransac(cloud: &PointCloud, params: &PlaneRansacParams) -> Option<PlaneFit> {
    let n = cloud.len();
    if n < 3 {
        return None;
    }
    let pts: Vec<Vector3<f64>> = cloud
        .points
        .iter()
        .map(|p| p.coords.cast::<f64>())
        .collect();
    let thr = params.distance_threshold as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut best: Option<(usize, f64, Vector3<f64>, f64)> = None;
    for _ in 0..params.iterations {
        let (a, b, c) = (
            rng.random_range(0..n),
            rng.random_range(0..n),
            rng.random_range(0..n),
        );
        let normal = (pts[b] - pts[a]).cross(&(pts[c] - pts[a]));
        let len = normal.norm();
        if len < 1e-9 {
            continue;
        }
        let normal = normal / len;
        let d = -normal.dot(&pts[a]);
        let (mut count, mut err) = (0usize, 0.0f64);
        for p in &pts {
            let dist = (normal.dot(p) + d).abs();
            if dist < thr {
                count += 1;
                err += dist;
            }
        }
        let mean_err = if count > 0 {
            err / count as f64
        } else {
            f64::INFINITY
        };
        let better = match best {
            None => true,
            Some((bc, be, _, _)) => count > bc || (count == bc && mean_err < be),
        };
        if better {
            best = Some((count, mean_err, normal, d));
        }
    }
    let (_, _, normal, d) = best?;
    let inliers = (0..n)
        .filter(|&i| (normal.dot(&pts[i]) + d).abs() < thr)
        .collect();
    Some(PlaneFit { normal, d, inliers })
}

/// Removes the dominant plane (the ground) found by [`fit_plane_ransac`]; returns the remaining cloud and the fit.
/// A cloud where no plane can be fitted is returned unchanged.
pub fn remove_ground(
    cloud: &PointCloud,
    params: &PlaneRansacParams,
) -> (PointCloud, Option<PlaneFit>) {
    let Some(fit) = fit_plane_ransac(cloud, params) else {
        return (cloud.clone(), None);
    };
    let mut is_ground = vec![false; cloud.len()];
    for &i in &fit.inliers {
        is_ground[i] = true;
    }
    (cloud.filter(|i, _| !is_ground[i]), Some(fit))
}

/// The reference code's normalisation: subtract the centroid, divide by the largest distance from it, so the cloud
/// fits the unit ball. Returns the cloud, the centroid and the scale used (1 for a single point or an empty cloud).
pub fn normalize_unit_ball(cloud: &PointCloud) -> (PointCloud, Point3<f64>, f64) {
    if cloud.is_empty() {
        return (cloud.clone(), Point3::origin(), 1.0);
    }
    let centroid = cloud
        .points
        .iter()
        .fold(Vector3::zeros(), |s, p| s + p.coords.cast::<f64>())
        / cloud.len() as f64;
    let max_r = cloud
        .points
        .iter()
        .map(|p| (p.coords.cast::<f64>() - centroid).norm())
        .fold(0.0f64, f64::max);
    let scale = if max_r > 0.0 { max_r } else { 1.0 };
    let mut out = cloud.clone();
    for p in &mut out.points {
        *p = Point3::from(((p.coords.cast::<f64>() - centroid) / scale).cast::<f32>());
    }
    (out, Point3::from(centroid), scale)
}

/// The paper text's normalisation: divide by a fixed scale (e.g. the 50 m crop radius), no centring.
pub fn normalize_fixed_scale(cloud: &PointCloud, scale: f32) -> PointCloud {
    let mut out = cloud.clone();
    for p in &mut out.points {
        p.coords /= scale;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_plane_with_box() -> PointCloud {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                pts.push(Point3::new(
                    i as f32 * 0.25 - 5.0,
                    j as f32 * 0.25 - 5.0,
                    -1.5,
                ));
            }
        }
        for k in 0..200 {
            let t = k as f32 * 0.01;
            pts.push(Point3::new(2.0 + t, 1.0, -1.0 + t));
        }
        PointCloud::from_points(pts)
    }

    #[test]
    fn crop_is_half_open() {
        let c = PointCloud::from_points(vec![
            Point3::new(0.5, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(50.0, 0.0, 0.0),
            Point3::new(0.0, 49.9, 0.0),
        ]);
        let out = crop_range(&c, 1.0, 50.0);
        assert_eq!(
            out.points,
            vec![Point3::new(1.0, 0.0, 0.0), Point3::new(0.0, 49.9, 0.0)]
        );
    }

    #[test]
    fn voxel_centroids_by_hand() {
        let c = PointCloud {
            points: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(0.2, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
                Point3::new(0.1, 0.2, 0.0),
            ],
            intensity: Some(vec![1.0, 3.0, 5.0, 2.0]),
            ring: None,
        };
        // origin = (-0.25, -0.25, -0.25) with voxel 0.5: points 0, 1, 3 share voxel (0,0,0), point 2 is alone.
        let out = voxel_downsample(&c, 0.5);
        assert_eq!(out.len(), 2);
        assert!((out.points[0] - Point3::new(0.1, 0.2 / 3.0, 0.0)).norm() < 1e-6);
        assert_eq!(out.points[1], Point3::new(1.0, 0.0, 0.0));
        assert_eq!(out.intensity, Some(vec![2.0, 5.0]));
        assert!(voxel_downsample(&PointCloud::default(), 0.1).is_empty());
    }

    #[test]
    fn ground_plane_found_and_removed_deterministically() {
        let c = grid_plane_with_box();
        let params = PlaneRansacParams {
            distance_threshold: 0.05,
            iterations: 200,
            seed: 7,
        };
        let fit = fit_plane_ransac(&c, &params).unwrap();
        assert!(fit.normal.z.abs() > 0.999);
        assert!((fit.d.abs() - 1.5).abs() < 1e-6);
        assert_eq!(fit.inliers.len(), 1600); // the diagonal starts 0.5 m above the plane
        let (rest, fit2) = remove_ground(&c, &params);
        assert_eq!(fit2.unwrap().inliers, fit.inliers);
        assert_eq!(rest.len(), c.len() - fit.inliers.len());
        assert!(fit_plane_ransac(&PointCloud::default(), &params).is_none());
    }

    #[test]
    fn normalisations() {
        let c =
            PointCloud::from_points(vec![Point3::new(1.0, 0.0, 0.0), Point3::new(3.0, 0.0, 0.0)]);
        let (n, centroid, scale) = normalize_unit_ball(&c);
        assert_eq!(centroid, Point3::new(2.0, 0.0, 0.0));
        assert_eq!(scale, 1.0);
        assert_eq!(
            n.points,
            vec![Point3::new(-1.0, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0)]
        );
        let f = normalize_fixed_scale(&c, 50.0);
        assert!((f.points[1].x - 0.06).abs() < 1e-7);
    }
}
