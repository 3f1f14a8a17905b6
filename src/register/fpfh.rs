//! Fast Point Feature Histograms (Rusu, Blodow, Beetz, ICRA 2009): for each point, the simplified point feature
//! histogram (SPFH) of the Darboux-frame angles (α, φ, θ) to its radius neighbours, 11 bins each (33 values, each
//! sub-histogram summing to 100), then `FPFH(p) = SPFH(p) + (1/k) Σ_i SPFH(p_i) / ω_i` with ω_i the distance to
//! neighbour i; the neighbour term is rescaled so each of its sub-histograms also sums to 100.
//!
//! Needs normals (see `cloud::normals`); a pure function of points and normals, no matching and no I/O.

use super::{Features, RegistrationError, check_points};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::Serialize;
use std::num::NonZeroUsize;

/// Bins per angle.
pub const BINS: usize = 11;
/// Feature dimension (3 angles × 11 bins).
pub const DIM: usize = 3 * BINS;

/// FPFH neighbourhood.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FpfhParams {
    /// Neighbour radius (metres); Open3D's examples use 5 × the voxel size.
    pub radius: f32,
    /// At most this many neighbours (nearest first).
    pub max_nn: usize,
}

impl FpfhParams {
    /// The usual choice for clouds downsampled with voxel `v`: radius 5 v, 100 neighbours.
    pub fn for_voxel(v: f32) -> Self {
        Self {
            radius: 5.0 * v,
            max_nn: 100,
        }
    }
}

/// Bin of a value in `[lo, hi]`.
#[inline]
fn bin(v: f64, lo: f64, hi: f64) -> usize {
    let b = ((v - lo) / (hi - lo) * BINS as f64).floor();
    if b.is_nan() {
        0
    } else {
        (b.max(0.0) as usize).min(BINS - 1)
    }
}

/// The (α, φ, θ) pair feature of (p1, n1) and (p2, n2), with Rusu's choice of source point.
fn pair_feature(
    p1: &Vector3<f64>,
    n1: &Vector3<f64>,
    p2: &Vector3<f64>,
    n2: &Vector3<f64>,
) -> Option<[f64; 3]> {
    let mut d = p2 - p1;
    let len = d.norm();
    if len <= 0.0 {
        return None;
    }
    d /= len;
    let (mut ns, mut nt) = (n1, n2);
    // Use as source the point whose normal makes the smaller angle with the connecting line.
    if n1.dot(&d).abs() < n2.dot(&d).abs() {
        ns = n2;
        nt = n1;
        d = -d;
    }
    let u = *ns;
    let v = u.cross(&d);
    let vn = v.norm();
    if vn <= 1e-12 {
        return None;
    }
    let v = v / vn;
    let w = u.cross(&v);
    let alpha = v.dot(nt);
    let phi = u.dot(&d);
    let theta = w.dot(nt).atan2(u.dot(nt));
    Some([alpha, phi, theta])
}

/// FPFH of every point. Points whose normal is zero get a zero histogram and are not used as neighbours.
///
/// Errors: fewer than 3 points, non-finite points, a normals count that differs, a non-positive radius.
pub fn compute_fpfh(
    points: &[Point3<f32>],
    normals: &[Vector3<f32>],
    params: &FpfhParams,
) -> Result<Features, RegistrationError> {
    check_points("FPFH input", points, 3)?;
    if normals.len() != points.len() {
        return Err(RegistrationError::InvalidParameter {
            name: "normals",
            reason: format!("{} normals for {} points", normals.len(), points.len()),
        });
    }
    if super::not_positive(params.radius as f64) {
        return Err(RegistrationError::InvalidParameter {
            name: "radius",
            reason: format!("{} is not positive", params.radius),
        });
    }
    let Some(k) = NonZeroUsize::new(params.max_nn.max(2)) else {
        return Err(RegistrationError::InvalidParameter {
            name: "max_nn",
            reason: "zero".into(),
        });
    };
    let coords: Vec<[f32; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
    let tree = ImmutableKdTree::<f32, 3>::new_from_slice(&coords).map_err(|e| {
        RegistrationError::InvalidParameter {
            name: "FPFH input",
            reason: format!("k-d tree: {e:?}"),
        }
    })?;
    let valid =
        |i: usize| normals[i].norm_squared() > 0.5 && normals[i].iter().all(|v| v.is_finite());
    let r2 = params.radius * params.radius;
    // Neighbours (index, distance), without the point itself and without points lacking a normal.
    let neigh: Vec<Vec<(u32, f32)>> = coords
        .par_iter()
        .enumerate()
        .map(|(i, q)| {
            if !valid(i) {
                return Vec::new();
            }
            tree.query(q)
                .nearest_n::<SquaredEuclidean<f32>>(k)
                .within(r2)
                .execute()
                .into_iter()
                .filter(|r| r.item as usize != i && r.distance > 0.0 && valid(r.item as usize))
                .map(|r| (r.item, r.distance.sqrt()))
                .collect()
        })
        .collect();
    let spfh: Vec<[f32; DIM]> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let mut h = [0.0f32; DIM];
            if neigh[i].is_empty() {
                return h;
            }
            let p1 = points[i].coords.cast::<f64>();
            let n1 = normals[i].cast::<f64>();
            let mut count = 0usize;
            for &(j, _) in &neigh[i] {
                let j = j as usize;
                let Some([a, f, t]) = pair_feature(
                    &p1,
                    &n1,
                    &points[j].coords.cast::<f64>(),
                    &normals[j].cast::<f64>(),
                ) else {
                    continue;
                };
                h[bin(a, -1.0, 1.0)] += 1.0;
                h[BINS + bin(f, -1.0, 1.0)] += 1.0;
                h[2 * BINS + bin(t, -std::f64::consts::PI, std::f64::consts::PI)] += 1.0;
                count += 1;
            }
            if count > 0 {
                let s = 100.0 / count as f32;
                h.iter_mut().for_each(|v| *v *= s);
            }
            h
        })
        .collect();
    let data: Vec<f32> = (0..points.len())
        .into_par_iter()
        .flat_map_iter(|i| {
            let mut acc = [0.0f64; DIM];
            for &(j, dist) in &neigh[i] {
                let w = 1.0 / dist as f64;
                for (a, v) in acc.iter_mut().zip(spfh[j as usize].iter()) {
                    *a += w * *v as f64;
                }
            }
            let mut out = spfh[i];
            for s in 0..3 {
                let sum: f64 = acc[s * BINS..(s + 1) * BINS].iter().sum();
                if sum > 0.0 {
                    for b in s * BINS..(s + 1) * BINS {
                        out[b] += (acc[b] * 100.0 / sum) as f32;
                    }
                }
            }
            out.into_iter()
        })
        .collect();
    Features::new("FPFH", points.to_vec(), data, DIM)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    /// A sphere and a plane, sampled on a grid, with exact normals.
    fn scene() -> (Vec<Point3<f32>>, Vec<Vector3<f32>>) {
        let (mut p, mut n) = (Vec::new(), Vec::new());
        for i in 0..40 {
            for j in 0..40 {
                let (a, b) = (
                    i as f32 * std::f32::consts::PI / 40.0,
                    j as f32 * std::f32::consts::TAU / 40.0,
                );
                let d = Vector3::new(a.sin() * b.cos(), a.sin() * b.sin(), a.cos());
                p.push(Point3::from(d * 2.0 + Vector3::new(0.0, 0.0, 3.0)));
                n.push(d);
                p.push(Point3::new(i as f32 * 0.2 - 4.0, j as f32 * 0.2 - 4.0, 0.0));
                n.push(Vector3::z());
            }
        }
        (p, n)
    }

    #[test]
    fn invariant_to_rigid_motion_and_discriminative() {
        let (p, n) = scene();
        let params = FpfhParams {
            radius: 0.8,
            max_nn: 60,
        };
        let f = compute_fpfh(&p, &n, &params).expect("fpfh");
        assert_eq!(f.dim(), 33);
        let t = Isometry3::new(Vector3::new(5.0, -2.0, 1.0), Vector3::new(0.3, 0.2, 3.0));
        let p2: Vec<_> = p
            .iter()
            .map(|q| (t * q.cast::<f64>()).cast::<f32>())
            .collect();
        let n2: Vec<_> = n
            .iter()
            .map(|v| (t.rotation * v.cast::<f64>()).cast::<f32>())
            .collect();
        let g = compute_fpfh(&p2, &n2, &params).expect("fpfh");
        let dist = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).powi(2))
                .sum::<f32>()
                .sqrt()
        };
        let same = (0..p.len())
            .map(|i| dist(f.row(i), g.row(i)))
            .fold(0.0f32, f32::max);
        assert!(same < 1.0, "max change under motion {same}");
        // A plane point (odd index, interior) and a sphere point differ a lot.
        let plane = 2 * (20 * 40 + 20) + 1;
        let sphere = 2 * (20 * 40 + 20);
        assert!(dist(f.row(plane), f.row(sphere)) > 30.0);
        // Each sub-histogram of SPFH + neighbour term sums to 200 for a point with neighbours.
        let s: f32 = f.row(plane)[..BINS].iter().sum();
        assert!((s - 200.0).abs() < 1e-2, "{s}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let (p, n) = scene();
        assert!(compute_fpfh(&p[..2], &n[..2], &FpfhParams::for_voxel(0.1)).is_err());
        assert!(compute_fpfh(&p, &n[..5], &FpfhParams::for_voxel(0.1)).is_err());
        assert!(
            compute_fpfh(
                &p,
                &n,
                &FpfhParams {
                    radius: 0.0,
                    max_nn: 10
                }
            )
            .is_err()
        );
    }
}
