//! The pose estimate of a particle set: the weighted mean of its dominant cluster (a plain mean of a multimodal
//! cloud lands between the modes), with a circular mean of the headings and a covariance over (x, y, yaw).

use super::Particle;
use std::collections::HashMap;

/// The filter's estimate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Estimate {
    /// Map-frame x, metres.
    pub x: f64,
    /// Map-frame y, metres.
    pub y: f64,
    /// Heading, radians (weighted circular mean of the cluster's particles).
    pub yaw: f64,
    /// Covariance of (x, y, yaw) over the cluster, row-major.
    pub covariance: [[f64; 3]; 3],
    /// Share of the total weight inside the dominant cluster.
    pub cluster_weight: f64,
    /// Position spread of the cluster, sqrt(σx² + σy²), metres.
    pub spread_m: f64,
    /// Spread of all particles, metres.
    pub global_spread_m: f64,
    /// Whether the spread and the cluster weight pass the convergence test.
    pub converged: bool,
}

fn weighted_stats(ps: &[&Particle]) -> (f64, f64, f64, [[f64; 3]; 3], f64) {
    let wsum: f64 = ps
        .iter()
        .map(|p| p.weight)
        .sum::<f64>()
        .max(f64::MIN_POSITIVE);
    let mx = ps.iter().map(|p| p.weight * p.x).sum::<f64>() / wsum;
    let my = ps.iter().map(|p| p.weight * p.y).sum::<f64>() / wsum;
    let (s, c) = ps.iter().fold((0.0, 0.0), |(s, c), p| {
        (s + p.weight * p.theta.sin(), c + p.weight * p.theta.cos())
    });
    let yaw = s.atan2(c);
    let mut cov = [[0.0; 3]; 3];
    for p in ps {
        let d = [
            p.x - mx,
            p.y - my,
            crate::geometry::wrap_angle(p.theta - yaw),
        ];
        for (r, row) in cov.iter_mut().enumerate() {
            for (k, v) in row.iter_mut().enumerate() {
                *v += p.weight * d[r] * d[k] / wsum;
            }
        }
    }
    (mx, my, yaw, cov, wsum)
}

/// Estimate from the densest cluster: grid cells of `radius` vote with their weight (3×3 neighbourhoods), the
/// winning neighbourhood seeds a mean, refined twice over the particles within `radius` of it.
pub fn estimate_dominant_cluster(
    particles: &[Particle],
    radius: f64,
    converged_spread: f64,
    converged_weight: f64,
) -> Estimate {
    let total: f64 = particles
        .iter()
        .map(|p| p.weight)
        .sum::<f64>()
        .max(f64::MIN_POSITIVE);
    let all: Vec<&Particle> = particles.iter().collect();
    let (_, _, _, gcov, _) = weighted_stats(&all);
    let global_spread_m = (gcov[0][0] + gcov[1][1]).max(0.0).sqrt();
    let cell = |p: &Particle| ((p.x / radius).floor() as i64, (p.y / radius).floor() as i64);
    let mut grid: HashMap<(i64, i64), f64> = HashMap::new();
    for p in particles {
        *grid.entry(cell(p)).or_default() += p.weight;
    }
    // Deterministic winner: highest neighbourhood weight, ties by cell coordinates.
    let mut best: Option<((i64, i64), f64)> = None;
    let mut keys: Vec<&(i64, i64)> = grid.keys().collect();
    keys.sort();
    for &(cx, cy) in keys {
        let mut w = 0.0;
        for dx in -1..=1 {
            for dy in -1..=1 {
                w += grid.get(&(cx + dx, cy + dy)).copied().unwrap_or(0.0);
            }
        }
        if best.is_none_or(|(_, bw)| w > bw) {
            best = Some(((cx, cy), w));
        }
    }
    let Some(((cx, cy), _)) = best else {
        return Estimate {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
            covariance: [[0.0; 3]; 3],
            cluster_weight: 0.0,
            spread_m: f64::INFINITY,
            global_spread_m,
            converged: false,
        };
    };
    let mut members: Vec<&Particle> = particles
        .iter()
        .filter(|p| (cell(p).0 - cx).abs() <= 1 && (cell(p).1 - cy).abs() <= 1)
        .collect();
    let (mut mx, mut my, _, _, _) = weighted_stats(&members);
    for _ in 0..2 {
        let near: Vec<&Particle> = particles
            .iter()
            .filter(|p| (p.x - mx).hypot(p.y - my) <= radius)
            .collect();
        if near.is_empty() {
            break;
        }
        members = near;
        let s = weighted_stats(&members);
        (mx, my) = (s.0, s.1);
    }
    let (x, y, yaw, covariance, wsum) = weighted_stats(&members);
    let spread_m = (covariance[0][0] + covariance[1][1]).max(0.0).sqrt();
    let cluster_weight = wsum / total;
    Estimate {
        x,
        y,
        yaw,
        covariance,
        cluster_weight,
        spread_m,
        global_spread_m,
        converged: spread_m < converged_spread && cluster_weight >= converged_weight,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64, theta: f64, weight: f64) -> Particle {
        Particle {
            x,
            y,
            theta,
            node: 0,
            weight,
        }
    }

    #[test]
    fn picks_the_heavier_mode_not_the_mean() {
        let mut ps = Vec::new();
        for i in 0..30 {
            ps.push(p(100.0 + (i % 3) as f64 * 0.5, 50.0, 3.1, 0.02));
        }
        for i in 0..20 {
            ps.push(p(-100.0 + (i % 2) as f64, 0.0, 0.0, 0.02));
        }
        let e = estimate_dominant_cluster(&ps, 5.0, 2.0, 0.5);
        assert!(
            (e.x - 100.5).abs() < 1e-9 && (e.y - 50.0).abs() < 1e-9,
            "{e:?}"
        );
        assert!((e.yaw - 3.1).abs() < 1e-9);
        assert!((e.cluster_weight - 0.6).abs() < 1e-9);
        assert!(e.converged);
        assert!(e.global_spread_m > 50.0);
        // Headings across ±π average to π, not 0.
        let wrap = [p(0.0, 0.0, 3.1, 0.5), p(0.0, 0.0, -3.1, 0.5)];
        let e = estimate_dominant_cluster(&wrap, 5.0, 2.0, 0.5);
        assert!(
            (e.yaw.abs() - std::f64::consts::PI).abs() < 1e-9,
            "{}",
            e.yaw
        );
    }
}
