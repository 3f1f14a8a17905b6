//! One MCL update (motion + observation + resampling) on an NCLT-sized map: 36,000 nodes, 512-d descriptors,
//! `MclParams::default()` particles per node (the state right after global initialisation, the most expensive one), against a
//! straightforward port of the reference code's per-particle loop timed in the same run. Each variant is timed on a
//! fresh filter and on a long-lived one re-initialised globally (the daemon's case: its buffers already exist).
//!
//! Run: `cargo bench --bench mcl_update` (prints a table; timings are medians of repeated runs).

use mcl_dlf::mcl::search::{DescriptorMatrix, DotKernel};
use mcl_dlf::mcl::{MapNodes, MclParams, ObservationModel, OdometryDelta, ParticleFilter};
use rand::{Rng, SeedableRng};
use std::sync::Arc;
use std::time::Instant;

const NODES: usize = 36_000;
const DIM: usize = 512;
const B: usize = 10;

fn synthetic_map(rng: &mut impl Rng) -> (Vec<[f64; 2]>, Vec<f32>) {
    // Random-walk drives, one node per metre, over a ~1 km campus.
    let mut xy = Vec::with_capacity(NODES);
    let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
    for _ in 0..NODES {
        h += rng.random_range(-0.05..0.05);
        // Turn back at the campus border (clamping would stack nodes on one spot).
        if x.abs() > 500.0 || y.abs() > 500.0 {
            h = (-y).atan2(-x) + rng.random_range(-0.5..0.5);
        }
        x += h.cos();
        y += h.sin();
        xy.push([x, y]);
    }
    let desc: Vec<f32> = (0..NODES * DIM)
        .map(|_| rng.random_range(0.0..1.0))
        .collect();
    (xy, desc)
}

/// The reference code's update, particle by particle (docs/minkunext.md §4.5): B nearest by brute force, for
/// every particle the B descriptor distances to its node, normalised h, Gaussian sums, normalisation, N_eff,
/// multinomial resampling with one search per draw.
fn reference_update(
    xy: &[[f64; 2]],
    desc: &[f32],
    particles: &mut [(f64, f64, usize, f64)],
    query: &[f32],
    rng: &mut impl Rng,
) {
    let mut d: Vec<(f32, usize)> = (0..xy.len())
        .map(|j| {
            (
                desc[j * DIM..(j + 1) * DIM]
                    .iter()
                    .zip(query)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum(),
                j,
            )
        })
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0));
    let cand: Vec<usize> = d[..B].iter().map(|e| e.1).collect();
    let mut total = 0.0;
    for p in particles.iter_mut() {
        let n = p.2;
        let dj: Vec<f64> = cand
            .iter()
            .map(|&j| {
                desc[n * DIM..(n + 1) * DIM]
                    .iter()
                    .zip(&desc[j * DIM..(j + 1) * DIM])
                    .map(|(a, b)| ((a - b) * (a - b)) as f64)
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        let s: f64 = dj.iter().sum();
        let mut w = 0.0;
        for (k, &j) in cand.iter().enumerate() {
            let v2 = (xy[n][0] - xy[j][0]).powi(2) + (xy[n][1] - xy[j][1]).powi(2);
            let h = dj[k] / s;
            w += (-v2 / 10.0).exp() * (-h * h / 10.0).exp();
        }
        p.3 *= w;
        total += p.3;
    }
    particles.iter_mut().for_each(|p| p.3 /= total);
    let neff = 1.0 / particles.iter().map(|p| p.3 * p.3).sum::<f64>();
    if neff < 0.8 * particles.len() as f64 {
        let cum: Vec<f64> = particles
            .iter()
            .scan(0.0, |a, p| {
                *a += p.3;
                Some(*a)
            })
            .collect();
        let old = particles.to_vec();
        for p in particles.iter_mut() {
            let u: f64 = rng.random();
            *p = old[cum.partition_point(|&c| c < u).min(old.len() - 1)];
            p.3 = 1.0;
        }
    }
}

fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One motion step and one observation update, milliseconds each.
fn time_step(f: &mut ParticleFilter, delta: &OdometryDelta, query: &[f32]) -> (f64, f64) {
    let t = Instant::now();
    f.predict(delta).expect("finite");
    let motion = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    f.update(query).expect("update");
    (motion, t.elapsed().as_secs_f64() * 1e3)
}

fn print_row(name: &str, motion: Vec<f64>, observation: Vec<f64>, ref_total: f64) {
    let (m, o) = (median_ms(motion), median_ms(observation));
    println!(
        "| {name} | {m:.1} | {o:.1} | {:.1} | {:.2}× faster |",
        m + o,
        ref_total / (m + o)
    );
}

fn main() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (xy, desc) = synthetic_map(&mut rng);
    let nodes =
        Arc::new(MapNodes::new(xy.clone(), DescriptorMatrix::new(desc.clone(), DIM)).expect("map"));
    let query: Vec<f32> = desc[1234 * DIM..1235 * DIM]
        .iter()
        .map(|v| v + 0.01)
        .collect();
    let delta = OdometryDelta {
        dx: 1.0,
        dy: 0.0,
        dyaw: 0.01,
    };
    println!(
        "MCL update, {NODES} nodes × {DIM}-d descriptors, {} particles per node (the default; the reference port: 1), B = {B}",
        MclParams::default().particles_per_node
    );
    println!("| variant | motion ms | observation+resampling ms | total ms | vs reference port |");
    println!("|---|---|---|---|---|");
    let reps = 7;
    let mut ref_total = 0.0;
    {
        let mut times = Vec::new();
        for _ in 0..3 {
            let mut ps: Vec<(f64, f64, usize, f64)> =
                (0..NODES).map(|i| (xy[i][0], xy[i][1], i, 1.0)).collect();
            let t = Instant::now();
            reference_update(&xy, &desc, &mut ps, &query, &mut rng);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        ref_total = median_ms(times).max(ref_total);
        println!(
            "| reference per-particle port (observation only) | – | {ref_total:.1} | {ref_total:.1} | 1.00 |"
        );
    }
    for (name, model) in [
        ("ours, relative model", ObservationModel::Relative),
        ("ours, reference model", ObservationModel::Reference),
    ] {
        let params = MclParams {
            observation: model,
            ..MclParams::default()
        };
        let (mut tm, mut to) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            let mut f = ParticleFilter::new(nodes.clone(), params);
            let (m, o) = time_step(&mut f, &delta, &query);
            tm.push(m);
            to.push(o);
        }
        print_row(name, tm, to, ref_total);
        // The daemon's case: one long-lived filter, globally re-initialised (as the paper's protocol does every
        // 20 updates, and as a lost robot does), whose buffers already exist.
        let (mut tm, mut to) = (Vec::new(), Vec::new());
        let mut f = ParticleFilter::new(nodes.clone(), params);
        time_step(&mut f, &delta, &query);
        for _ in 0..reps {
            f.init_global();
            let (m, o) = time_step(&mut f, &delta, &query);
            tm.push(m);
            to.push(o);
        }
        print_row(
            &format!("{name}, long-lived filter re-initialised"),
            tm,
            to,
            ref_total,
        );
    }
    // The observation's B-nearest descriptor search alone (one pass over the 74 MB descriptor matrix), with the
    // portable kernel and with the one this CPU runs (AVX2 + FMA where present), alternating so both see the same
    // machine load.
    let dm = nodes.descriptors();
    let (mut t_portable, mut t_fastest) = (Vec::new(), Vec::new());
    for _ in 0..15 {
        for (kernel, times) in [
            (DotKernel::Portable, &mut t_portable),
            (DotKernel::Fastest, &mut t_fastest),
        ] {
            let t = Instant::now();
            std::hint::black_box(dm.nearest_with(&query, B, kernel));
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let (portable, fastest) = (median_ms(t_portable), median_ms(t_fastest));
    let gbs = |ms: f64| (NODES * DIM * 4) as f64 / (ms * 1e-3) / 1e9;
    let gflops = |ms: f64| (2 * NODES * DIM) as f64 / (ms * 1e-3) / 1e9;
    println!("\nof which the B-nearest search of {NODES} × {DIM} descriptors:");
    println!("| kernel | ms | GB/s | GFLOP/s |");
    println!("|---|---|---|---|");
    println!(
        "| portable (SSE2) | {portable:.2} | {:.1} | {:.1} |",
        gbs(portable),
        gflops(portable)
    );
    println!(
        "| this CPU's fastest (used) | {fastest:.2} | {:.1} | {:.1} |",
        gbs(fastest),
        gflops(fastest)
    );
    println!(
        "the fastest kernel: {:.2}× the portable one",
        portable / fastest
    );
    println!(
        "(machine: {} threads; medians)",
        rayon::current_num_threads()
    );
}
