//! NumPy parity: the Rust layers evaluate the agreed 4-stage slice (stem, strided conv + block, strided conv +
//! block with downsample, transposed conv + concat) on `tests/fixtures/parity_slice/`, and must agree to 1e-4
//! relative with the independent NumPy implementation `tests/python/minkunext_ref.py` (written from the spec).

use candle_core::{DType, Tensor, Var};
use mcl_dlf::net::layers::{BatchNorm, Block, LayerNorm, Linear, Mode, SparseConv, concat};
use mcl_dlf::net::minkunext::SparseInput;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicI64;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn fixture() -> PathBuf {
    Path::new(ROOT).join("tests/fixtures/parity_slice")
}

fn npy(name: &str) -> Tensor {
    let p = fixture().join(format!("{name}.npy"));
    Tensor::read_npy(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn var(name: &str) -> Var {
    Var::from_tensor(&npy(name).to_dtype(DType::F32).unwrap()).unwrap()
}

fn bn(prefix: &str) -> BatchNorm {
    BatchNorm {
        weight: var(&format!("{prefix}.bn.weight")),
        bias: var(&format!("{prefix}.bn.bias")),
        running_mean: var(&format!("{prefix}.bn.running_mean")),
        running_var: var(&format!("{prefix}.bn.running_var")),
        num_batches_tracked: AtomicI64::new(0),
    }
}

fn conv(name: &str) -> SparseConv {
    SparseConv {
        weight: var(&format!("{name}.kernel")),
    }
}

fn block(prefix: &str, downsample: bool) -> Block {
    let ln = |n: &str| LayerNorm {
        weight: var(&format!("{prefix}.{n}.weight")),
        bias: var(&format!("{prefix}.{n}.bias")),
    };
    Block {
        conv: Linear {
            weight: var(&format!("{prefix}.conv.kernel")),
            bias: None,
        },
        norm: ln("norm"),
        pwconv1: conv(&format!("{prefix}.pwconv1")),
        norm1: ln("norm1"),
        pwconv2: conv(&format!("{prefix}.pwconv2")),
        norm2: ln("norm2"),
        downsample: downsample.then(|| {
            (
                Linear {
                    weight: var(&format!("{prefix}.downsample.0.kernel")),
                    bias: None,
                },
                bn(&format!("{prefix}.downsample.1")),
            )
        }),
    }
}

/// Rows sorted lexicographically by (x, y, z), as the reference writes them.
fn sorted(coords: &[[i32; 4]], features: &Tensor) -> (Vec<[i32; 3]>, Vec<Vec<f32>>) {
    let f = features.to_vec2::<f32>().unwrap();
    let mut rows: Vec<([i32; 3], Vec<f32>)> = coords
        .iter()
        .zip(f)
        .map(|(c, r)| ([c[1], c[2], c[3]], r))
        .collect();
    rows.sort_by_key(|r| r.0);
    rows.into_iter().unzip()
}

#[test]
fn rust_layers_match_the_numpy_reference_on_the_parity_slice() {
    let dir = fixture();
    assert!(
        dir.join("coords.npy").exists(),
        "parity fixture missing: {} (made by tests/python/make_parity_fixture.py)",
        dir.display()
    );
    // Reference outputs from the NumPy implementation.
    let python = Command::new(Path::new(ROOT).join("scripts/pyenv.sh"))
        .output()
        .expect("scripts/pyenv.sh");
    assert!(
        python.status.success(),
        "pyenv.sh: {}",
        String::from_utf8_lossy(&python.stderr)
    );
    let python = String::from_utf8(python.stdout).unwrap().trim().to_string();
    let out = tempfile::tempdir().unwrap();
    let run = Command::new(&python)
        .arg(Path::new(ROOT).join("tests/python/minkunext_ref.py"))
        .arg(&dir)
        .arg(out.path())
        .output()
        .expect("running minkunext_ref.py");
    assert!(
        run.status.success(),
        "minkunext_ref.py: {}",
        String::from_utf8_lossy(&run.stderr)
    );

    // The same slice with the Rust layers.
    let c = npy("coords")
        .to_dtype(DType::I64)
        .unwrap()
        .to_vec2::<i64>()
        .unwrap();
    let coords: Vec<[i32; 4]> = c
        .iter()
        .map(|r| [0, r[0] as i32, r[1] as i32, r[2] as i32])
        .collect();
    let input = SparseInput::from_coords(coords, 1).unwrap();
    let py = &input.pyramid;
    let m = Mode::Eval;
    let x = conv("conv0p1s1")
        .forward(&input.features, &py.stem, m)
        .unwrap();
    let out_p1 = bn("bn0").forward(&x, m).unwrap().relu().unwrap();
    let x = conv("conv1p1s2").forward(&out_p1, &py.down[0], m).unwrap();
    let x = bn("bn1").forward(&x, m).unwrap().relu().unwrap();
    let out_b1p2 = block("block1.0", false).forward(&x, &py.k3[1], m).unwrap();
    let x = conv("conv2p2s2")
        .forward(&out_b1p2, &py.down[1], m)
        .unwrap();
    let x = bn("bn2").forward(&x, m).unwrap().relu().unwrap();
    let out_b2p4 = block("block2.0", true).forward(&x, &py.k3[2], m).unwrap();
    let x = conv("convtr6p4s2")
        .forward(&out_b2p4, &py.up[1], m)
        .unwrap();
    let x = bn("bntr6").forward(&x, m).unwrap().relu().unwrap();
    let cat_p2 = concat(&x, &out_b1p2).unwrap();

    for (name, level, t) in [
        ("out_p1", 0, &out_p1),
        ("out_b1p2", 1, &out_b1p2),
        ("out_b2p4", 2, &out_b2p4),
        ("cat_p2", 1, &cat_p2),
    ] {
        let want = Tensor::read_npy(out.path().join(format!("{name}.npy")))
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let want_c = Tensor::read_npy(out.path().join(format!("coords_{name}.npy")))
            .unwrap()
            .to_dtype(DType::I64)
            .unwrap()
            .to_vec2::<i64>()
            .unwrap();
        let (got_c, got) = sorted(&py.levels[level].coords, t);
        let want_c: Vec<[i32; 3]> = want_c
            .iter()
            .map(|r| [r[0] as i32, r[1] as i32, r[2] as i32])
            .collect();
        assert_eq!(got_c, want_c, "{name}: coordinates differ");
        let want = want.to_vec2::<f32>().unwrap();
        assert_eq!(want.len(), got.len(), "{name}: row count");
        let scale = want
            .iter()
            .flatten()
            .fold(0f32, |a, v| a.max(v.abs()))
            .max(1e-6);
        let mut worst = 0f32;
        for (a, b) in got.iter().flatten().zip(want.iter().flatten()) {
            worst = worst.max((a - b).abs() / scale);
        }
        assert!(worst <= 1e-4, "{name}: max relative difference {worst:e}");
        assert!(
            scale > 1e-3,
            "{name}: reference output is all ~0, the check would be vacuous"
        );
    }
}
