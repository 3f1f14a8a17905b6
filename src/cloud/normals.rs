//! Surface normals by principal-component analysis of each point's k nearest neighbours (optionally limited to a
//! radius), found with a `kiddo` k-d tree and computed in parallel with rayon. Each normal is the eigenvector of the
//! smallest eigenvalue of the neighbourhood covariance, oriented toward a viewpoint (the sensor origin).
//!
//! A pure function of the cloud: no I/O, no frame conventions.

use super::PointCloud;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use std::num::NonZeroUsize;

/// Neighbourhood used for each normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalParams {
    /// Number of nearest neighbours (the point itself included).
    pub k: usize,
    /// When set, neighbours farther than this (metres) are not used (a hybrid k / radius search as Open3D's).
    pub radius: Option<f32>,
    /// Normals are flipped to point toward this position (the sensor origin for a scan in its own frame).
    pub viewpoint: Point3<f32>,
}

impl Default for NormalParams {
    fn default() -> Self {
        Self {
            k: 20,
            radius: None,
            viewpoint: Point3::origin(),
        }
    }
}

/// Estimated normals, one per input point.
#[derive(Debug, Clone, PartialEq)]
pub struct Normals {
    /// Unit normal of each point; the zero vector where fewer than 3 neighbours were found.
    pub normals: Vec<Vector3<f32>>,
    /// Surface variation λ₀ / (λ₀ + λ₁ + λ₂) of each neighbourhood (0 = flat), 0 where undefined.
    pub curvature: Vec<f32>,
}

impl Normals {
    /// Number of points that got no normal (too few neighbours).
    pub fn undefined(&self) -> usize {
        self.normals
            .iter()
            .filter(|n| n.norm_squared() == 0.0)
            .count()
    }
}

/// Smallest eigenvalue and its unit eigenvector of a symmetric 3×3 matrix, in closed form (trigonometric solution
/// of the characteristic cubic, eigenvector from the best-conditioned cross product of rows of A − λI). `None` when
/// the smallest eigenvalue is repeated (the eigenvector is not unique) or the input is not finite.
pub fn smallest_eigen_sym3(a: &Matrix3<f64>) -> Option<(f64, Vector3<f64>)> {
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let q = a.trace() / 3.0;
    let p2 = (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if !(p.is_finite() && p > 1e-300) {
        return None;
    }
    let b = (a - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    // Eigenvalues q + 2p·cos(φ + 2πk/3); k = 1 gives the smallest.
    let lambda = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let m = a - Matrix3::identity() * lambda;
    let (r0, r1, r2) = (
        m.row(0).transpose(),
        m.row(1).transpose(),
        m.row(2).transpose(),
    );
    let cands = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = cands
        .iter()
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))?;
    let len2 = best.norm_squared();
    let scale = m.norm_squared();
    if !(len2 > 1e-12 * scale * scale && len2.is_finite()) {
        return None;
    }
    Some((lambda, best / len2.sqrt()))
}

/// PCA normal and surface variation of a neighbourhood, or `None` for fewer than 3 points or a degenerate set.
pub fn pca_normal(points: &[Point3<f32>]) -> Option<(Vector3<f64>, f64)> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let mean = points
        .iter()
        .fold(Vector3::zeros(), |s, p| s + p.coords.cast::<f64>())
        / n;
    let cov = points.iter().fold(Matrix3::zeros(), |s, p| {
        let d = p.coords.cast::<f64>() - mean;
        s + d * d.transpose()
    }) / n;
    let trace = cov.trace();
    if let Some((lambda, normal)) = smallest_eigen_sym3(&cov)
        && trace > 0.0
    {
        return Some((normal, lambda.max(0.0) / trace));
    }
    let eig = SymmetricEigen::new(cov);
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let sum: f64 = eig.eigenvalues.iter().map(|v| v.max(0.0)).sum();
    if sum <= 0.0 || !sum.is_finite() {
        return None;
    }
    let normal = eig.eigenvectors.column(imin).into_owned();
    Some((normal.normalize(), eig.eigenvalues[imin].max(0.0) / sum))
}

/// Estimates normals of every point (see the module documentation). Non-finite points get no normal.
pub fn estimate_normals(cloud: &PointCloud, params: &NormalParams) -> Normals {
    let n = cloud.len();
    let undefined = || Normals {
        normals: vec![Vector3::zeros(); n],
        curvature: vec![0.0; n],
    };
    let Some(k) = NonZeroUsize::new(params.k.max(3)) else {
        return undefined();
    };
    let coords: Vec<[f32; 3]> = cloud.points.iter().map(|p| [p.x, p.y, p.z]).collect();
    if n < 3 || coords.iter().flatten().any(|v| !v.is_finite()) {
        if n >= 3 {
            // Recurse on the finite points and scatter back.
            let idx: Vec<usize> = (0..n)
                .filter(|&i| coords[i].iter().all(|v| v.is_finite()))
                .collect();
            let sub = estimate_normals(&cloud.select(&idx), params);
            let mut out = undefined();
            for (j, &i) in idx.iter().enumerate() {
                out.normals[i] = sub.normals[j];
                out.curvature[i] = sub.curvature[j];
            }
            return out;
        }
        return undefined();
    }
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&coords) else {
        return undefined();
    };
    let r2 = params.radius.map(|r| r * r);
    let view = params.viewpoint.coords.cast::<f64>();
    let (normals, curvature) = cloud
        .points
        .par_iter()
        .map(|p| {
            let q = [p.x, p.y, p.z];
            let items: Vec<u32> = match r2 {
                Some(r2) => tree
                    .query(&q)
                    .nearest_n::<SquaredEuclidean<f32>>(k)
                    .within(r2)
                    .execute()
                    .into_iter()
                    .map(|r| r.item)
                    .collect(),
                None => tree
                    .query(&q)
                    .nearest_n::<SquaredEuclidean<f32>>(k)
                    .execute()
                    .into_iter()
                    .map(|r| r.item)
                    .collect(),
            };
            let neigh: Vec<Point3<f32>> = items.iter().map(|&i| cloud.points[i as usize]).collect();
            match pca_normal(&neigh) {
                Some((mut nrm, curv)) => {
                    if nrm.dot(&(view - p.coords.cast::<f64>())) < 0.0 {
                        nrm = -nrm;
                    }
                    (nrm.cast::<f32>(), curv as f32)
                }
                None => (Vector3::zeros(), 0.0),
            }
        })
        .unzip();
    Normals { normals, curvature }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normals_point_to_the_sensor() {
        // A floor 1.5 m below the sensor and a wall at x = 4.
        let mut pts = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                pts.push(Point3::new(i as f32 * 0.1, j as f32 * 0.1 - 1.5, -1.5));
                pts.push(Point3::new(4.0, j as f32 * 0.1 - 1.5, i as f32 * 0.1 - 1.0));
            }
        }
        let c = PointCloud::from_points(pts);
        let nr = estimate_normals(&c, &NormalParams::default());
        assert_eq!(nr.normals.len(), c.len());
        assert_eq!(nr.undefined(), 0);
        for (k, (p, n)) in c.points.iter().zip(&nr.normals).enumerate() {
            let want = if k % 2 == 0 {
                Vector3::z()
            } else {
                -Vector3::x()
            };
            // Skip points near the floor/wall junction (none: the wall starts 0.5 m above the floor end).
            assert!((n - want).norm() < 1e-3, "point {p} normal {n}");
            assert!(nr.curvature[k] < 1e-6);
        }
        // With a tiny radius every neighbourhood is the point alone.
        let tiny = NormalParams {
            radius: Some(0.01),
            ..Default::default()
        };
        assert_eq!(estimate_normals(&c, &tiny).undefined(), c.len());
    }

    #[test]
    fn closed_form_eigen_matches_nalgebra() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..500 {
            let m = Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let a = m * m.transpose()
                + Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, rng.random_range(0.0..1e-3)));
            let (lambda, v) = smallest_eigen_sym3(&a).unwrap();
            let e = SymmetricEigen::new(a);
            let (imin, lmin) = e
                .eigenvalues
                .iter()
                .enumerate()
                .min_by(|x, y| x.1.total_cmp(y.1))
                .unwrap();
            assert!(
                (lambda - lmin).abs() < 1e-9 * a.norm().max(1.0),
                "{lambda} vs {lmin}"
            );
            let w = e.eigenvectors.column(imin);
            assert!(v.dot(&w).abs() > 1.0 - 1e-6, "{v} vs {w}");
        }
        // Repeated smallest eigenvalue: no unique vector.
        assert!(
            smallest_eigen_sym3(&Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 2.0))).is_none()
        );
        assert!(smallest_eigen_sym3(&Matrix3::identity()).is_none());
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        assert!(
            estimate_normals(&PointCloud::default(), &NormalParams::default())
                .normals
                .is_empty()
        );
        let line = PointCloud::from_points(
            (0..10)
                .map(|i| Point3::new(i as f32, 0.0, 0.0))
                .chain([Point3::new(f32::NAN, 0.0, 0.0)])
                .collect(),
        );
        let nr = estimate_normals(&line, &NormalParams::default());
        assert_eq!(nr.normals.len(), 11);
        assert_eq!(nr.normals[10], Vector3::zeros());
        assert!(pca_normal(&[Point3::origin(); 2]).is_none());
    }
}
