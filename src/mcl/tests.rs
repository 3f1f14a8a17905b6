//! Behaviour tests of the particle filter on small synthetic maps with hand-checkable numbers.

use super::*;
use std::sync::Arc;

/// A smooth, globally distinctive descriptor field: dim sinusoids of random planar frequencies.
fn field(p: [f64; 2], dim: usize) -> Vec<f32> {
    (0..dim)
        .map(|k| {
            let a = (k as f64 * 2.399).sin() * 0.15;
            let b = (k as f64 * 1.731).cos() * 0.15;
            ((a * p[0] + b * p[1] + k as f64).sin()) as f32
        })
        .collect()
}

/// Nodes every metre along a 60 m × 40 m rectangular loop.
fn loop_nodes(dim: usize) -> Arc<MapNodes> {
    let mut xy = Vec::new();
    for i in 0..60 {
        xy.push([i as f64, 0.0]);
    }
    for i in 0..40 {
        xy.push([60.0, i as f64]);
    }
    for i in 0..60 {
        xy.push([60.0 - i as f64, 40.0]);
    }
    for i in 0..40 {
        xy.push([0.0, 40.0 - i as f64]);
    }
    let desc: Vec<f32> = xy.iter().flat_map(|&p| field(p, dim)).collect();
    Arc::new(MapNodes::new(xy, DescriptorMatrix::new(desc, dim)).unwrap())
}

#[test]
fn relative_weight_formula_by_hand() {
    // Two nodes, two candidates: w(node 0) = exp(−0/2σl²)·exp(0) + exp(−d²/2σl²)·exp(−(h−1)²/2σm²).
    let xy = vec![[0.0, 0.0], [3.0, 4.0]];
    let desc = vec![0.0f32, 0.0, 1.0, 0.0];
    let nodes = Arc::new(MapNodes::new(xy, DescriptorMatrix::new(desc, 2)).unwrap());
    let params = MclParams {
        b_closest: 2,
        sigma_position: 5.0,
        sigma_descriptor: 0.5,
        ..MclParams::default()
    };
    let f = ParticleFilter::new(nodes.clone(), params);
    let cand = nodes.descriptors().nearest(&[0.4, 0.0], 2);
    assert_eq!(cand.iter().map(|c| c.0).collect::<Vec<_>>(), vec![0, 1]);
    let h: f64 = 0.6 / 0.4 - 1.0;
    let expect0 = 1.0 + (-25.0f64 / 50.0).exp() * (-(h * h) / 0.5).exp();
    let expect1 = (-25.0f64 / 50.0).exp() + (-(h * h) / 0.5).exp();
    assert!((f.node_likelihood(0, &cand, &f.descriptor_terms(&cand), None) - expect0).abs() < 1e-6);
    assert!((f.node_likelihood(1, &cand, &f.descriptor_terms(&cand), None) - expect1).abs() < 1e-6);
}

#[test]
fn reference_weight_formula_by_hand() {
    let xy = vec![[0.0, 0.0], [1.0, 0.0]];
    let desc = vec![0.0f32, 0.0, 3.0, 4.0];
    let nodes = Arc::new(MapNodes::new(xy, DescriptorMatrix::new(desc, 2)).unwrap());
    let params = MclParams {
        b_closest: 2,
        ..MclParams::reference()
    };
    let f = ParticleFilter::new(nodes.clone(), params);
    let cand = vec![(0usize, 0.0f32), (1usize, 5.0f32)];
    // Node 0: d = (0, 5), h = (0, 1); w = exp(0)·exp(0) + exp(−1/10)·exp(−1/10).
    let w = f.node_likelihood(0, &cand, &[], Some(&[0.0, 5.0]));
    assert!((w - (1.0 + (-0.2f64).exp())).abs() < 1e-9, "{w}");
}

#[test]
fn motion_model_composes_in_the_body_frame() {
    let nodes = loop_nodes(8);
    let params = MclParams {
        motion_noise: MotionNoise::NONE,
        snap: SnapMode::Associate,
        ..MclParams::default()
    };
    let mut f = ParticleFilter::new(nodes, params);
    f.init_around(10.0, 0.0, std::f64::consts::FRAC_PI_2, 1e-12, 1e-12, 1);
    f.predict(&OdometryDelta {
        dx: 2.0,
        dy: 1.0,
        dyaw: 0.5,
    })
    .unwrap();
    let p = f.particles()[0];
    assert!(
        // init_around draws with σ ≥ 1e-9: a few 1e-9 of heading noise, rotated into the position.
        (p.x - 9.0).abs() < 1e-6 && (p.y - 2.0).abs() < 1e-6,
        "{p:?}"
    );
    assert!((p.theta - (std::f64::consts::FRAC_PI_2 + 0.5)).abs() < 1e-6);
    assert_eq!(p.node, 9);
    let d = OdometryDelta::between(
        (1.0, 1.0, std::f64::consts::FRAC_PI_2),
        (1.0, 3.0, std::f64::consts::PI),
    );
    assert!(
        (d.dx - 2.0).abs() < 1e-12
            && d.dy.abs() < 1e-12
            && (d.dyaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12
    );
    assert!(
        f.predict(&OdometryDelta {
            dx: f64::NAN,
            dy: 0.0,
            dyaw: 0.0
        })
        .is_err()
    );
}

#[test]
fn reference_snap_always_changes_node() {
    let nodes = loop_nodes(8);
    let mut f = ParticleFilter::new(nodes, MclParams::reference());
    f.init_around(10.0, 0.0, 0.0, 1e-12, 1e-12, 1);
    let before = f.particles()[0].node;
    f.predict(&OdometryDelta {
        dx: 0.1,
        dy: 0.0,
        dyaw: 0.0,
    })
    .unwrap();
    assert_ne!(f.particles()[0].node, before);
}

#[test]
fn converges_from_global_initialisation_on_a_loop() {
    let dim = 32;
    let nodes = loop_nodes(dim);
    let params = MclParams {
        particles_per_node: 4,
        seed: 11,
        ..MclParams::default()
    };
    let mut f = ParticleFilter::new(nodes, params);
    assert_eq!(f.particles().len(), 800);
    // Drive along the bottom edge from x = 5, one update per metre, with a slightly noisy descriptor.
    let mut converged_at = None;
    for step in 0..25 {
        let x = 5.0 + step as f64;
        if step > 0 {
            f.predict(&OdometryDelta {
                dx: 1.0,
                dy: 0.0,
                dyaw: 0.0,
            })
            .unwrap();
        }
        let mut q = field([x, 0.3], dim);
        q.iter_mut()
            .enumerate()
            .for_each(|(k, v)| *v += 0.02 * ((k * 31 + step) as f32).sin());
        let stats = f.update(&q).unwrap();
        assert!(stats.distinct_nodes <= 200);
        let e = f.estimate();
        if e.converged && (e.x - x).hypot(e.y) < 3.0 && converged_at.is_none() {
            converged_at = Some(step);
        }
    }
    let e = f.estimate();
    assert!(
        converged_at.is_some_and(|s| s <= 20),
        "never converged: {e:?}"
    );
    assert!((e.x - 29.0).hypot(e.y) < 3.0, "{e:?}");
    assert!(
        crate::geometry::wrap_angle(e.yaw).abs() < 0.5,
        "heading {}",
        e.yaw
    );
    assert_eq!(f.particles().len(), 800);
}

#[test]
fn bad_inputs_are_specific_errors() {
    let nodes = loop_nodes(8);
    let mut f = ParticleFilter::new(nodes, MclParams::default());
    assert_eq!(
        f.update(&[0.0; 3]),
        Err(MclError::DescriptorDim { got: 3, want: 8 })
    );
    assert_eq!(
        f.update(&[f32::NAN; 8]),
        Err(MclError::NonFinite("query descriptor"))
    );
    assert_eq!(
        MapNodes::new(vec![], DescriptorMatrix::new(vec![], 4)).unwrap_err(),
        MclError::EmptyMap
    );
    assert_eq!(
        MapNodes::new(vec![[0.0, 0.0]], DescriptorMatrix::new(vec![0.0; 8], 4)).unwrap_err(),
        MclError::NodeCountMismatch {
            positions: 1,
            descriptors: 2
        }
    );
}

#[test]
fn neighbour_snap_finds_the_same_distance_as_the_tree() {
    // Dense crossing drives (more than MAX_NEIGHBOURS nodes within the radius at the junction) and a sparse arm.
    let mut xy = Vec::new();
    for d in 0..12 {
        let a = d as f64 * 0.26;
        for i in -30..30 {
            xy.push([i as f64 * 0.5 * a.cos(), i as f64 * 0.5 * a.sin()]);
        }
    }
    for i in 0..40 {
        xy.push([20.0 + i as f64 * 3.0, 5.0]);
    }
    let n = xy.len();
    let nodes = MapNodes::new(xy, DescriptorMatrix::new(vec![0.0; n], 1)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..5000 {
        let hint = rng.random_range(0..n);
        let [hx, hy] = nodes.position(hint);
        let r = rng.random_range(0.0..6.0);
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let p = [hx + r * a.cos(), hy + r * a.sin()];
        let (_, want) = nodes.nearest_node(p);
        let (got_i, got) = nodes.nearest_node_from(p, hint);
        assert!(
            (got - want).abs() < 1e-9,
            "hint {hint} p {p:?}: {got} vs {want}"
        );
        let q = nodes.position(got_i);
        assert!(((p[0] - q[0]).hypot(p[1] - q[1]) - got).abs() < 1e-9);
    }
}
