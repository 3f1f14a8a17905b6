//! Resampling of weighted particles: systematic (low variance, the default) and multinomial (the reference).

use super::Particle;
use rand::Rng;

/// Resampling scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Resampling {
    /// One uniform offset, N evenly spaced pointers into the cumulative weights.
    Systematic,
    /// N independent draws from the weight distribution.
    Multinomial,
}

/// Draws `particles.len()` particles in proportion to their (normalised) weights; the result has equal weights.
pub fn resample(particles: &[Particle], scheme: Resampling, rng: &mut impl Rng) -> Vec<Particle> {
    let mut out = Vec::new();
    resample_into(particles, scheme, rng, &mut out);
    out
}

/// [`resample`] into `out` (cleared first), so that a filter can keep two particle buffers and swap them instead
/// of allocating (and page-faulting in) a fresh multi-megabyte vector at every resampling. Same draws, same
/// result.
pub fn resample_into(
    particles: &[Particle],
    scheme: Resampling,
    rng: &mut impl Rng,
    out: &mut Vec<Particle>,
) {
    out.clear();
    let n = particles.len();
    if n == 0 {
        return;
    }
    let total: f64 = particles.iter().map(|p| p.weight).sum();
    let w = 1.0 / n as f64;
    out.reserve(n);
    match scheme {
        Resampling::Systematic => {
            // The cumulative weights are walked once in step with the sorted draws, so they need no array.
            let start: f64 = rng.random::<f64>() / n as f64;
            let mut i = 0usize;
            let mut c = particles[0].weight / total;
            for k in 0..n {
                let u = start + k as f64 / n as f64;
                while i < n - 1 && c < u {
                    i += 1;
                    c += particles[i].weight / total;
                }
                out.push(Particle {
                    weight: w,
                    ..particles[i]
                });
            }
        }
        Resampling::Multinomial => {
            let mut cumulative = Vec::with_capacity(n);
            let mut acc = 0.0;
            for p in particles {
                acc += p.weight / total;
                cumulative.push(acc);
            }
            cumulative[n - 1] = 1.0;
            let pick = |u: f64| cumulative.partition_point(|&c| c < u).min(n - 1);
            for _ in 0..n {
                out.push(Particle {
                    weight: w,
                    ..particles[pick(rng.random::<f64>())]
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn particles(weights: &[f64]) -> Vec<Particle> {
        weights
            .iter()
            .enumerate()
            .map(|(i, &w)| Particle {
                x: i as f64,
                y: 0.0,
                theta: 0.0,
                node: i as u32,
                weight: w,
            })
            .collect()
    }

    #[test]
    fn systematic_picks_match_the_cumulative_array_formula_and_reuse_the_buffer() {
        // Unnormalised weights, a zero weight, and a tail that rounding could push past 1.
        let ps = particles(&[0.3, 0.0, 1.2, 0.1, 0.4, 2.0, 0.0]);
        let total: f64 = ps.iter().map(|p| p.weight).sum();
        let mut out = particles(&[9.0; 11]);
        for seed in 0..20u64 {
            // Expected: pointers (u0 + k) / n into the array of cumulative weights, last entry forced to 1.
            let u0: f64 = ChaCha8Rng::seed_from_u64(seed).random::<f64>();
            let n = ps.len();
            let mut cum: Vec<f64> = ps
                .iter()
                .scan(0.0, |a, p| {
                    *a += p.weight / total;
                    Some(*a)
                })
                .collect();
            cum[n - 1] = 1.0;
            let expected: Vec<u32> = (0..n)
                .map(|k| {
                    let u = u0 / n as f64 + k as f64 / n as f64;
                    cum.iter().position(|&c| c >= u).unwrap_or(n - 1) as u32
                })
                .collect();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            resample_into(&ps, Resampling::Systematic, &mut rng, &mut out);
            let got: Vec<u32> = out.iter().map(|p| p.node).collect();
            assert_eq!(got, expected, "seed {seed}");
            assert!(out.iter().all(|p| p.weight == 1.0 / n as f64));
        }
    }

    #[test]
    fn keeps_count_and_distribution() {
        let weights = [0.5, 0.25, 0.125, 0.125, 0.0];
        // 200 particles per node in contiguous blocks (a periodic interleaving would alias with systematic pointers).
        let ps: Vec<Particle> = particles(&weights)
            .into_iter()
            .flat_map(|p| std::iter::repeat_n(p, 200))
            .collect();
        let total: f64 = ps.iter().map(|p| p.weight).sum();
        let ps: Vec<Particle> = ps
            .into_iter()
            .map(|p| Particle {
                weight: p.weight / total,
                ..p
            })
            .collect();
        for scheme in [Resampling::Systematic, Resampling::Multinomial] {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let out = resample(&ps, scheme, &mut rng);
            assert_eq!(out.len(), 1000);
            let mut counts = [0usize; 5];
            for p in &out {
                counts[p.node as usize] += 1;
                assert!((p.weight - 1e-3).abs() < 1e-15);
            }
            assert_eq!(counts[4], 0, "zero-weight particles must never be drawn");
            for (c, w) in counts.iter().zip(weights) {
                let tol = if scheme == Resampling::Systematic {
                    2.0
                } else {
                    60.0
                };
                assert!(
                    (*c as f64 - w * 1000.0).abs() <= tol,
                    "{scheme:?} {counts:?}"
                );
            }
        }
        assert!(
            resample(
                &[],
                Resampling::Systematic,
                &mut rand_chacha::ChaCha8Rng::seed_from_u64(0)
            )
            .is_empty()
        );
    }
}
