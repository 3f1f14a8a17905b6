//! MinkUNeXt descriptor behaviour on real KITTI scans with Kaiming weights: determinism, point-order
//! invariance, nearby scans closer than far ones, batching equals one-by-one, local features, bad input.

use mcl_dlf::cloud::PointCloud;
use mcl_dlf::net::descriptor::PlaceDescriptor;
use mcl_dlf::net::minkunext::{Output, SparseInput};
use mcl_dlf::net::{MinkConfig, MinkUNeXt, MinkUNeXtDescriptor, Mode, NetError, weights};
use nalgebra::Point3;
use std::path::Path;

const KITTI: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/data/samples/kitti/sequences/00/velodyne"
);

fn kitti(frame: u32) -> PointCloud {
    let path = Path::new(KITTI).join(format!("{frame:06}.bin"));
    let bytes = std::fs::read(&path).expect("KITTI sample");
    let points = bytes
        .chunks_exact(16)
        .map(|r| {
            let f = |i: usize| f32::from_le_bytes([r[i], r[i + 1], r[i + 2], r[i + 3]]);
            Point3::new(f(0), f(4), f(8))
        })
        .collect();
    PointCloud::from_points(points)
}

fn dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

fn tiny(seed: u64) -> MinkUNeXtDescriptor {
    MinkUNeXtDescriptor::new(MinkUNeXt::init(MinkConfig::Tiny, seed).unwrap())
}

#[test]
fn nearby_scans_are_closer_than_far_scans_and_descriptors_are_deterministic() {
    let d = tiny(7);
    let (a, b, c) = (kitti(94), kitti(95), kitti(198));
    let da = d.describe(&a).unwrap();
    let db = d.describe(&b).unwrap();
    let dc = d.describe(&c).unwrap();
    assert_eq!(da.len(), 128);
    assert!(da.iter().all(|v| v.is_finite() && *v > 0.0));
    let near = dist(&da, &db);
    let far = dist(&da, &dc);
    let far2 = dist(&db, &dc);
    assert!(near < far && near < far2, "near {near}, far {far}, {far2}");
    // Deterministic: same input, same weights, bit-identical output.
    assert_eq!(d.describe(&a).unwrap(), da);
    // A batch of three gives the same rows as one at a time.
    let batch = d.describe_batch(&[a, b, c]).unwrap();
    for (x, y) in batch.iter().zip([&da, &db, &dc]) {
        assert!(dist(x, y) <= 1e-5 * (1.0 + dist(y, &vec![0.0; y.len()])));
    }
}

#[test]
fn descriptor_is_invariant_to_point_order() {
    let d = tiny(3);
    let a = kitti(94);
    let mut rev = a.clone();
    rev.points.reverse();
    // A fixed interleaving permutation too.
    let n = a.len();
    let perm: Vec<usize> = (0..n).map(|i| (i * 7919) % n).collect();
    let mut uniq = perm.clone();
    uniq.sort_unstable();
    uniq.dedup();
    let shuffled = if uniq.len() == n {
        a.select(&perm)
    } else {
        rev.clone()
    };
    // Ground RANSAC samples by index, so order matters there; disable it for this test.
    let mut d = d;
    d.global.ground_threshold = 0.0;
    let x = d.describe(&a).unwrap();
    for other in [rev, shuffled] {
        let y = d.describe(&other).unwrap();
        let rel = dist(&x, &y) / dist(&x, &vec![0.0; x.len()]);
        assert!(rel < 1e-5, "relative change {rel}");
    }
}

#[test]
fn bad_input_gives_specific_errors() {
    let d = tiny(1);
    assert!(matches!(
        d.describe(&PointCloud::default()),
        Err(NetError::EmptyCloud)
    ));
    let one = PointCloud::from_points(vec![Point3::new(1.0, 2.0, 0.5)]);
    assert!(matches!(
        d.describe(&one),
        Err(NetError::TooFewPoints { got: 1, .. })
    ));
    let mut nan = kitti(94);
    nan.points[10].y = f32::NAN;
    assert!(matches!(
        d.describe(&nan),
        Err(NetError::NonFinite { count: 1 })
    ));
    let far = PointCloud::from_points(vec![Point3::new(80.0, 0.0, 0.0); 20]);
    assert!(matches!(
        d.describe(&far),
        Err(NetError::TooFewPoints { got: 0, .. })
    ));
    assert!(matches!(
        d.local_features(&kitti(94), "relu99"),
        Err(NetError::UnknownLayer { .. })
    ));

    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("tiny.safetensors");
    weights::save(&d.model, &p, "t", "test").unwrap();
    assert!(matches!(
        weights::load(&p, MinkConfig::Small),
        Err(NetError::WrongConfig { .. })
    ));
    let (_, entries) = weights::read(&p).unwrap();
    let err = MinkUNeXt::from_state_dict(MinkConfig::Small, entries).unwrap_err();
    assert!(matches!(err, NetError::ConfigMismatch(_)));
}

#[test]
fn local_features_stop_at_the_named_layer() {
    let d = tiny(5);
    let scan = kitti(94);
    let f = d.local_features(&scan, "convtr5p8s2").unwrap();
    assert_eq!(f.dim, 48);
    assert_eq!(f.features.len(), f.coords_m.len() * 48);
    // Coordinates sit on the ts-4 grid: multiples of 4 cm.
    for p in f.coords_m.iter().take(100) {
        let k = p.x / 0.04;
        assert!((k - k.round()).abs() < 1e-3, "{p:?}");
    }
    // bntr5 = BN(convtr5p8s2) with running stats: per channel an affine map of the raw features.
    let g = d.local_features(&scan, "bntr5").unwrap();
    let (scale, shift) = d.model.up_bn[1].eval_affine().unwrap();
    let (scale, shift) = (
        scale.to_vec1::<f32>().unwrap(),
        shift.to_vec1::<f32>().unwrap(),
    );
    for i in 0..200 {
        let c = i % 48;
        let want = f.features[i] * scale[c] + shift[c];
        assert!((g.features[i] - want).abs() < 1e-5);
    }
    let r = d.local_features(&scan, "relu7").unwrap();
    assert!(r.features.iter().all(|v| *v >= 0.0));
    let c4 = d.local_features(&scan, "convtr4p16s2").unwrap();
    assert_eq!(c4.dim, 48);
    assert!(c4.coords_m.len() < f.coords_m.len());
}

#[test]
fn training_forward_builds_gradients_for_every_used_parameter() {
    let m = MinkUNeXt::init(MinkConfig::Tiny, 2).unwrap();
    let d = MinkUNeXtDescriptor::new(MinkUNeXt::init(MinkConfig::Tiny, 2).unwrap());
    let coords: Vec<_> = [94, 198]
        .iter()
        .map(|&f| d.global.voxelize(&kitti(f)).unwrap())
        .collect();
    let input = SparseInput::from_clouds(&coords).unwrap();
    let before = m.bn0.running_mean.to_vec1::<f32>().unwrap();
    let out = m.forward(&input, Mode::Train).unwrap();
    assert_eq!(out.dims(), &[2, 128]);
    let grads = out.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let vars = m.varmap().data().lock().unwrap().clone();
    let missing: Vec<_> = vars
        .iter()
        .filter(|(_, v)| grads.get(v).is_none())
        .map(|(k, _)| k.clone())
        .collect();
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    assert_ne!(m.bn0.running_mean.to_vec1::<f32>().unwrap(), before);
    // Eval after training-mode stats change still runs, and forward_until refuses unknown layers.
    assert!(matches!(
        m.forward_until(&input, "nope", Mode::Eval),
        Err(NetError::UnknownLayer { .. })
    ));
    assert!(matches!(
        m.forward_until(&input, "block7", Mode::Eval),
        Ok(Output::Layer { level: 1, .. })
    ));
}

#[test]
fn fast_inference_path_matches_the_candle_forward() {
    for config in [MinkConfig::Tiny, MinkConfig::Small] {
        let d = MinkUNeXtDescriptor::new(MinkUNeXt::init(config, 11).unwrap());
        let coords: Vec<_> = [94, 95]
            .iter()
            .map(|&f| d.global.voxelize(&kitti(f)).unwrap())
            .collect();
        let input = SparseInput::from_clouds(&coords).unwrap();
        let slow = d
            .model
            .forward(&input, Mode::Eval)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let fast = d.fast_net().unwrap().descriptors(&input).unwrap();
        for (a, b) in slow.iter().zip(&fast) {
            let scale = dist(a, &vec![0.0; a.len()]);
            assert!(
                dist(a, b) <= 1e-4 * scale,
                "{config}: {} vs scale {scale}",
                dist(a, b)
            );
        }
    }
}

#[test]
fn adamw_steps_through_the_training_forward_reduce_a_loss() {
    use candle_nn::Optimizer;
    let m = MinkUNeXt::init(MinkConfig::Tiny, 9).unwrap();
    // Two small synthetic clouds (a floor and a wall each, offset), batch of 2.
    let cloud = |shift: i32| -> Vec<[i32; 3]> {
        let mut v = Vec::new();
        for x in -12..12 {
            for y in -12..12 {
                v.push([x + shift, y, -5]);
            }
            for z in -4..6 {
                v.push([x + shift, 10, z]);
            }
        }
        v
    };
    let input = SparseInput::from_clouds(&[cloud(0), cloud(7)]).unwrap();
    let target =
        candle_core::Tensor::zeros((2, 128), candle_core::DType::F32, &candle_core::Device::Cpu)
            .unwrap();
    let mut opt = candle_nn::AdamW::new(
        m.varmap().all_vars(),
        candle_nn::ParamsAdamW {
            lr: 1e-3,
            ..Default::default()
        },
    )
    .unwrap();
    let loss = |m: &MinkUNeXt| {
        let out = m.forward(&input, Mode::Train).unwrap();
        (out - &target).unwrap().sqr().unwrap().mean_all().unwrap()
    };
    let first = loss(&m).to_scalar::<f32>().unwrap();
    for _ in 0..5 {
        let l = loss(&m);
        opt.backward_step(&l).unwrap();
    }
    let last = loss(&m).to_scalar::<f32>().unwrap();
    assert!(last < first, "loss {first} → {last}");
}

#[test]
fn fast_local_features_match_the_candle_forward() {
    use mcl_dlf::net::preprocess::local_features_of;
    let d = tiny(13);
    let scan = kitti(95);
    let coords = d.local.voxelize(&scan).unwrap();
    for layer in ["convtr5p8s2", "bntr5", "relu7", "convtr4p16s2", "block1"] {
        let fast = d.local_features(&scan, layer).unwrap();
        let slow = local_features_of(&d.model, &coords, layer, d.local.quantization).unwrap();
        assert_eq!(fast.dim, slow.dim, "{layer}");
        assert_eq!(fast.coords_m, slow.coords_m, "{layer}");
        let scale = slow.features.iter().fold(0f32, |a, v| a.max(v.abs()));
        let worst = fast
            .features
            .iter()
            .zip(&slow.features)
            .fold(0f32, |a, (x, y)| a.max((x - y).abs()));
        assert!(
            worst <= 1e-4 * scale.max(1e-6),
            "{layer}: {worst} vs scale {scale}"
        );
    }
}

/// The whole network's backward pass, tensor by tensor: for each parameter tensor T with gradient g_T of
/// L = Σ r ⊙ forward(x) (training mode), the central difference of L along u = g_T / ‖g_T‖ must equal ‖g_T‖.
/// The per-op checks (sparse conv, GeM, norms, losses) cannot see a wrong wiring between layers, a detached
/// branch or a skip connection that drops its gradient; this can.
#[test]
fn whole_network_gradient_matches_directional_finite_differences() {
    use candle_core::{DType, Device, Tensor};
    let m = MinkUNeXt::init(MinkConfig::Tiny, 5).unwrap();
    // Two small clouds (a floor, a wall and a pole, different per cloud), so every level of the U-Net has voxels.
    let cloud = |shift: i32| -> Vec<[i32; 3]> {
        let mut v = Vec::new();
        for x in -20..20 {
            for y in -20..20 {
                v.push([x, y, -6 + (x + shift).abs() / 8]);
            }
            for z in 0..12 {
                v.push([x, 14 - shift, z]);
            }
        }
        for z in 0..20 {
            v.push([shift - 6, -shift, z]);
        }
        v
    };
    let input = SparseInput::from_clouds(&[cloud(0), cloud(5)]).unwrap();
    let r: Vec<f32> = (0..2 * 128)
        .map(|i| ((i * 7919 % 257) as f32 / 128.0) - 1.0)
        .collect();
    let r = Tensor::from_vec(r, (2, 128), &Device::Cpu).unwrap();
    let loss = |m: &MinkUNeXt| -> Tensor {
        (m.forward(&input, Mode::Train).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let grads = loss(&m).backward().unwrap();
    let mut vars: Vec<_> = m
        .varmap()
        .data()
        .lock()
        .unwrap()
        .clone()
        .into_iter()
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut checked = 0;
    for (name, var) in vars.iter() {
        let g = grads
            .get(var)
            .expect("gradient")
            .to_dtype(DType::F64)
            .unwrap();
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
            .sqrt();
        if norm < 1e-6 {
            continue;
        }
        let theta = var.as_tensor().to_dtype(DType::F64).unwrap();
        let u = (&g / norm).unwrap();
        // Training-mode BatchNorm over two small clouds curves L strongly (the stem's central difference reads
        // half its gradient at a step of 1e-2, 88 % at 1e-3 and 95 % at 3e-4), so the step is small.
        let rms = theta
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
            .sqrt();
        let h = 3e-4 * (1.0 + rms);
        let at = |s: f64| -> f64 {
            let t = (&theta + (&u * s).unwrap()).unwrap();
            var.set(&t.to_dtype(DType::F32).unwrap()).unwrap();
            loss(&m)
                .to_dtype(DType::F64)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let fd = (at(h) - at(-h)) / (2.0 * h);
        var.set(&theta.to_dtype(DType::F32).unwrap()).unwrap();
        assert!(
            (fd - norm).abs() <= 0.08 * norm + 1e-2,
            "{name}: directional difference {fd} vs gradient norm {norm}"
        );
        checked += 1;
    }
    assert!(checked >= 100, "only {checked} tensors checked");
}
