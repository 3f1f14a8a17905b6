//! Training-time augmentation of metric point clouds (REP-103, before descriptor preprocessing): jitter, random
//! point dropout, translation, block removal, small roll/pitch and random yaw over the full circle (robots drive
//! places in both directions, so yaw invariance must be learned).

use crate::cloud::PointCloud;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// Augmentation parameters; every field has the default the shipped model was trained with.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AugmentParams {
    /// Gaussian jitter σ per coordinate, metres.
    pub jitter_sigma: f32,
    /// Jitter clip, metres.
    pub jitter_clip: f32,
    /// Upper bound of the fraction of points dropped (the fraction is drawn from U(0, max)).
    pub max_dropout: f64,
    /// Translation σ per horizontal axis, metres.
    pub translation_sigma: f64,
    /// Probability of removing one random block.
    pub block_probability: f64,
    /// Block area as a fraction of the cloud's x–y extent: (min, max).
    pub block_area: (f64, f64),
    /// Maximum absolute roll and pitch, degrees.
    pub max_tilt_deg: f64,
    /// Rotate by a uniform random yaw in (−180°, 180°].
    pub random_yaw: bool,
    /// Without `random_yaw`: rotate by a uniform yaw in ±this many degrees (north-up training covers the
    /// heading error that its query yaws leave, 180° / rotations).
    #[serde(default)]
    pub max_yaw_deg: f64,
}

impl Default for AugmentParams {
    fn default() -> Self {
        Self {
            jitter_sigma: 0.02,
            jitter_clip: 0.05,
            max_dropout: 0.1,
            translation_sigma: 0.5,
            block_probability: 0.4,
            block_area: (0.02, 0.15),
            max_tilt_deg: 2.0,
            random_yaw: true,
            max_yaw_deg: 0.0,
        }
    }
}

/// Applies the augmentations in a fixed order with `rng`; the same rng state gives the same output.
pub fn augment(cloud: &PointCloud, params: &AugmentParams, rng: &mut impl Rng) -> PointCloud {
    let mut out = cloud.clone();
    // Rigid part: tilt, yaw, translation.
    let tilt = params.max_tilt_deg.to_radians();
    let roll = if tilt > 0.0 {
        rng.random_range(-tilt..=tilt)
    } else {
        0.0
    };
    let pitch = if tilt > 0.0 {
        rng.random_range(-tilt..=tilt)
    } else {
        0.0
    };
    let yaw = if params.random_yaw {
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI)
    } else if params.max_yaw_deg > 0.0 {
        let m = params.max_yaw_deg.to_radians();
        rng.random_range(-m..=m)
    } else {
        0.0
    };
    let (tx, ty) = match Normal::new(0.0, params.translation_sigma) {
        Ok(n) if params.translation_sigma > 0.0 => (n.sample(rng), n.sample(rng)),
        _ => (0.0, 0.0),
    };
    let pose = Isometry3::from_parts(
        Translation3::new(tx, ty, 0.0),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    );
    out = out.transformed(&pose);
    // Jitter.
    if let Ok(n) = Normal::new(0.0f32, params.jitter_sigma)
        && params.jitter_sigma > 0.0
    {
        for p in &mut out.points {
            for c in p.coords.iter_mut() {
                *c += n.sample(rng).clamp(-params.jitter_clip, params.jitter_clip);
            }
        }
    }
    // Dropout.
    if params.max_dropout > 0.0 {
        let ratio = rng.random_range(0.0..params.max_dropout);
        let keep: Vec<bool> = (0..out.len())
            .map(|_| rng.random::<f64>() >= ratio)
            .collect();
        out = out.filter(|i, _| keep[i]);
    }
    // Block removal in the x–y plane.
    if rng.random::<f64>() < params.block_probability
        && let Some((lo, hi)) = out.bounds()
    {
        let (w, h) = ((hi.x - lo.x) as f64, (hi.y - lo.y) as f64);
        let area = rng.random_range(params.block_area.0..=params.block_area.1) * w * h;
        let aspect: f64 = rng.random_range(0.3..3.3);
        let (bw, bh) = ((area * aspect).sqrt(), (area / aspect).sqrt());
        let x0 = lo.x as f64 + rng.random::<f64>() * (w - bw).max(0.0);
        let y0 = lo.y as f64 + rng.random::<f64>() * (h - bh).max(0.0);
        out = out.filter(|_, p| {
            let (x, y) = (p.x as f64, p.y as f64);
            !(x >= x0 && x < x0 + bw && y >= y0 && y < y0 + bh)
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;
    use rand::SeedableRng;

    fn ring_cloud() -> PointCloud {
        PointCloud::from_points(
            (0..2000)
                .map(|i| {
                    let a = i as f32 * 0.01;
                    Point3::new(20.0 * a.cos(), 20.0 * a.sin(), (i % 7) as f32 * 0.3)
                })
                .collect(),
        )
    }

    #[test]
    fn deterministic_and_bounded() {
        let c = ring_cloud();
        let p = AugmentParams::default();
        let a = augment(&c, &p, &mut rand_chacha::ChaCha8Rng::seed_from_u64(5));
        let b = augment(&c, &p, &mut rand_chacha::ChaCha8Rng::seed_from_u64(5));
        assert_eq!(a, b);
        assert!(a.len() <= c.len() && a.len() > c.len() / 2);
        // Radii about the (translated) origin stay near 20 m: the transform is rigid plus small jitter.
        let mean_r: f32 = a.points.iter().map(|p| p.x.hypot(p.y)).sum::<f32>() / a.len() as f32;
        assert!((mean_r - 20.0).abs() < 3.0, "{mean_r}");
    }

    #[test]
    fn identity_when_everything_is_off() {
        let c = ring_cloud();
        let p = AugmentParams {
            jitter_sigma: 0.0,
            max_dropout: 0.0,
            translation_sigma: 0.0,
            block_probability: 0.0,
            max_tilt_deg: 0.0,
            random_yaw: false,
            ..AugmentParams::default()
        };
        let a = augment(&c, &p, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        assert_eq!(a.len(), c.len());
        for (x, y) in a.points.iter().zip(&c.points) {
            assert!((x - y).norm() < 1e-5);
        }
    }
}
