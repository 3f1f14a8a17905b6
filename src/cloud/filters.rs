//! Pure point-cloud filters: range crop, voxel-grid downsampling, RANSAC ground-plane removal and the two
//! normalisations of docs/minkunext.md §4.2. Each takes a cloud and returns a new one; none does I/O.
//! Rayon is used where it pays (the crop mask, voxel keys, RANSAC hypothesis scoring); results do not depend on the
//! thread count.

use super::PointCloud;
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// Below this many points the filters run sequentially (thread start-up would cost more than it saves).
const PAR_MIN_POINTS: usize = 16_384;

/// A fast multiplicative hasher for integer voxel keys (SipHash dominated the voxel filter's time).
#[derive(Default, Clone, Copy)]
struct VoxelKeyHasher(u64);

impl Hasher for VoxelKeyHasher {
    fn finish(&self) -> u64 {
        // Final avalanche so that nearby voxels spread over the table.
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }

    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(5) ^ x).wrapping_mul(0x517c_c1b7_2722_0a95);
    }

    fn write_i64(&mut self, x: i64) {
        self.write_u64(x as u64);
    }
}

/// A scored plane hypothesis: inlier count, mean inlier distance, unit normal, offset.
type Hypothesis = (usize, f64, Vector3<f64>, f64);

type VoxelMap = HashMap<(i64, i64, i64), usize, BuildHasherDefault<VoxelKeyHasher>>;

/// Keeps points whose distance from the origin lies in `[min_range, max_range)` (the reference crops with a strict
/// `< 50 m`).
pub fn crop_range(cloud: &PointCloud, min_range: f32, max_range: f32) -> PointCloud {
    let (lo2, hi2) = (min_range * min_range, max_range * max_range);
    let keep = |p: &Point3<f32>| {
        let r2 = p.coords.norm_squared();
        r2 >= lo2 && r2 < hi2
    };
    if cloud.len() < PAR_MIN_POINTS {
        return cloud.filter(|_, p| keep(p));
    }
    let idx: Vec<usize> = cloud
        .points
        .par_iter()
        .enumerate()
        .filter(|(_, p)| keep(p))
        .map(|(i, _)| i)
        .collect();
    cloud.select(&idx)
}

/// Voxel-grid downsampling with Open3D's semantics: grid origin = min bound − voxel/2, one output point per
/// occupied voxel at the centroid of its points (intensity averaged, ring of the first point). Output order is
/// the order in which voxels are first met, so the result is deterministic.
///
/// A voxel size that is not positive and finite leaves the cloud as it is (logged); [`try_voxel_downsample`] is
/// the checked form for sizes that come from configuration or input.
pub fn voxel_downsample(cloud: &PointCloud, voxel: f32) -> PointCloud {
    match try_voxel_downsample(cloud, voxel) {
        Ok(c) => c,
        Err(e) => {
            tracing::warn!("voxel_downsample: {e}; the cloud is left as it is");
            cloud.clone()
        }
    }
}

/// Why a filter refused its parameters.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FilterError {
    /// The voxel size is zero, negative or not finite.
    #[error("voxel size {0} is not a positive, finite size")]
    BadVoxel(f32),
}

/// [`voxel_downsample`] with the voxel size checked.
pub fn try_voxel_downsample(cloud: &PointCloud, voxel: f32) -> Result<PointCloud, FilterError> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(FilterError::BadVoxel(voxel));
    }
    let Some((lo, _)) = cloud.bounds() else {
        return Ok(PointCloud::default());
    };
    let inv = 1.0 / voxel as f64;
    let origin = lo.coords.cast::<f64>() - Vector3::repeat(voxel as f64 * 0.5);
    let key_of = |p: &Point3<f32>| {
        let q = (p.coords.cast::<f64>() - origin) * inv;
        // q ≥ 0.5 from the min bound, so the cast's truncation is the floor (without a libm call).
        (q.x as i64, q.y as i64, q.z as i64)
    };
    let keys: Vec<(i64, i64, i64)> = if cloud.len() < PAR_MIN_POINTS {
        cloud.points.iter().map(key_of).collect()
    } else {
        cloud.points.par_iter().map(key_of).collect()
    };
    let mut slot = VoxelMap::with_capacity_and_hasher(cloud.len() / 4, Default::default());
    let mut sums: Vec<(Vector3<f64>, f64, u32, usize)> = Vec::new();
    for (i, (p, &key)) in cloud.points.iter().zip(&keys).enumerate() {
        let s = *slot.entry(key).or_insert_with(|| {
            sums.push((Vector3::zeros(), 0.0, 0, i));
            sums.len() - 1
        });
        let e = &mut sums[s];
        e.0 += p.coords.cast::<f64>();
        e.1 += cloud.intensity.as_ref().map_or(0.0, |v| v[i] as f64);
        e.2 += 1;
    }
    Ok(PointCloud {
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
    })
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
    // Hypotheses are drawn sequentially from the seeded generator, then scored in parallel and reduced in a fixed
    // order, so the result is the same as a sequential loop whatever the thread count.
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let samples: Vec<(usize, usize, usize)> = (0..params.iterations)
        .map(|_| {
            (
                rng.random_range(0..n),
                rng.random_range(0..n),
                rng.random_range(0..n),
            )
        })
        .collect();
    let score = |&(a, b, c): &(usize, usize, usize)| -> Option<Hypothesis> {
        let normal = (pts[b] - pts[a]).cross(&(pts[c] - pts[a]));
        let len = normal.norm();
        if len < 1e-9 {
            return None;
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
        Some((count, mean_err, normal, d))
    };
    let scored: Vec<Option<Hypothesis>> = if n * params.iterations < PAR_MIN_POINTS * 4 {
        samples.iter().map(score).collect()
    } else {
        samples.par_iter().map(score).collect()
    };
    let mut best: Option<Hypothesis> = None;
    for cand in scored.into_iter().flatten() {
        let better = match best {
            None => true,
            Some((bc, be, _, _)) => cand.0 > bc || (cand.0 == bc && cand.1 < be),
        };
        if better {
            best = Some(cand);
        }
    }
    let (_, _, normal, d) = best?;
    let inliers = (0..n)
        .into_par_iter()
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
        // A size from configuration that is not positive is an error, not a panic.
        let one = PointCloud::from_points(vec![Point3::new(1.0, 2.0, 3.0)]);
        for bad in [0.0, -0.3, f32::NAN, f32::INFINITY] {
            assert!(matches!(
                try_voxel_downsample(&one, bad),
                Err(FilterError::BadVoxel(_))
            ));
            assert_eq!(voxel_downsample(&one, bad).len(), 1);
        }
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

    fn random_cloud(n: usize, seed: u64) -> PointCloud {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pts: Vec<Point3<f32>> = (0..n / 2)
            .map(|_| {
                Point3::new(
                    rng.random_range(-40.0..40.0),
                    rng.random_range(-40.0..40.0),
                    rng.random_range(-1.75..-1.65),
                )
            })
            .collect();
        pts.extend((0..n - n / 2).map(|_| {
            Point3::new(
                rng.random_range(-60.0..60.0),
                rng.random_range(-60.0..60.0),
                rng.random_range(-1.0..8.0),
            )
        }));
        PointCloud::from_points(pts)
    }

    #[test]
    fn parallel_paths_match_sequential_references() {
        let c = random_cloud(60_000, 3);
        // Crop against a plain sequential filter.
        let want = c.filter(|_, p| {
            let r = p.coords.norm_squared();
            (4.0..2500.0).contains(&r)
        });
        assert_eq!(crop_range(&c, 2.0, 50.0), want);
        // Voxel against a std-HashMap reference.
        let v = voxel_downsample(&c, 0.5);
        let (lo, _) = c.bounds().unwrap();
        let mut groups: HashMap<(i64, i64, i64), (Vector3<f64>, u32)> = HashMap::new();
        for p in &c.points {
            let q =
                (p.coords.cast::<f64>() - lo.coords.cast::<f64>() + Vector3::repeat(0.25)) * 2.0;
            let e = groups
                .entry((q.x.floor() as i64, q.y.floor() as i64, q.z.floor() as i64))
                .or_insert((Vector3::zeros(), 0));
            e.0 += p.coords.cast::<f64>();
            e.1 += 1;
        }
        assert_eq!(v.len(), groups.len());
        let mut a: Vec<[i64; 3]> = v
            .points
            .iter()
            .map(|p| [(p.x * 1e4) as i64, (p.y * 1e4) as i64, (p.z * 1e4) as i64])
            .collect();
        let mut b: Vec<[i64; 3]> = groups
            .values()
            .map(|(s, n)| {
                let m = (s / *n as f64).cast::<f32>();
                [(m.x * 1e4) as i64, (m.y * 1e4) as i64, (m.z * 1e4) as i64]
            })
            .collect();
        a.sort();
        b.sort();
        assert_eq!(a, b);
        // RANSAC: the same plane with one thread and with many.
        let params = PlaneRansacParams {
            distance_threshold: 0.1,
            iterations: 300,
            seed: 11,
        };
        let many = fit_plane_ransac(&c, &params).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let one = pool.install(|| fit_plane_ransac(&c, &params)).unwrap();
        assert_eq!(many, one);
        assert!(many.normal.z.abs() > 0.99 && many.inliers.len() >= 30_000);
    }
}
