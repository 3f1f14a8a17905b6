//! Reads the real `torch.save` fixtures made by `tests/python/make_pth_fixture.py`: the full `tiny` MinkUNeXt
//! state_dict (171 entries, official key names), a nested `model_state_dict` checkpoint, a legacy non-zip file and a
//! file exercising the `module.` prefix and dtype conversions.

use candle_core::DType;
use mcl_dlf::net::NetError;
use mcl_dlf::net::pth::{read_pth_checkpoint, read_pth_state_dict};
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures")).join(name)
}

/// `key [d0,d1,...]` lines of minkunext_tiny_keys.txt.
fn expected_shapes() -> Vec<(String, Vec<usize>)> {
    std::fs::read_to_string(fixture("minkunext_tiny_keys.txt"))
        .unwrap()
        .lines()
        .map(|line| {
            let (key, shape) = line.split_once(' ').unwrap();
            let dims = shape.trim_start_matches('[').trim_end_matches(']');
            let dims = dims
                .split(',')
                .filter(|d| !d.is_empty())
                .map(|d| d.parse().unwrap())
                .collect();
            (key.to_string(), dims)
        })
        .collect()
}

#[test]
fn official_tiny_state_dict_reads_all_171_entries_with_their_shapes_and_values() {
    let path = fixture("minkunext_tiny_official.pth");
    let ck = read_pth_checkpoint(&path).unwrap();
    assert_eq!(ck.nested_key, None);
    assert!(!ck.stripped_prefix);
    let got = ck.tensors;
    assert_eq!(got.len(), 171);
    assert!(got.windows(2).all(|w| w[0].0 < w[1].0), "not sorted by key");

    let mut want = expected_shapes();
    assert_eq!(want.len(), 171);
    want.sort();
    for ((key, tensor), (want_key, want_dims)) in got.iter().zip(&want) {
        assert_eq!(key, want_key);
        assert_eq!(tensor.dims(), want_dims.as_slice(), "{key}");
        let want_dtype = if key.ends_with("num_batches_tracked") {
            DType::I64
        } else {
            DType::F32
        };
        assert_eq!(tensor.dtype(), want_dtype, "{key}");
    }

    // Values: sum, sum of |x| and first element, as torch computed them in float64.
    let sums = std::fs::read_to_string(fixture("minkunext_tiny_checksums.txt")).unwrap();
    let by_key: std::collections::HashMap<_, _> =
        got.iter().map(|(k, t)| (k.as_str(), t)).collect();
    for line in sums.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        let t = by_key[f[0]]
            .to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap();
        let v: Vec<f64> = t.to_vec1().unwrap();
        let (sum, abs_sum, first): (f64, f64, f64) = (
            f[1].parse().unwrap(),
            f[2].parse().unwrap(),
            f[3].parse().unwrap(),
        );
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs().max(1.0);
        assert!(close(v.iter().sum(), sum), "{}: sum", f[0]);
        assert!(
            close(v.iter().map(|x| x.abs()).sum(), abs_sum),
            "{}: abs sum",
            f[0]
        );
        assert!(close(v[0], first), "{}: first element", f[0]);
    }
    let p: Vec<f32> = by_key["GeM_pool.p"].to_vec1().unwrap();
    assert_eq!(p, vec![3.0]);
}

/// Also the regression test for 21-character archive names (see make_pth_fixture.py): candle's own reader fails on
/// this file with "Invalid Central Directory header".
#[test]
fn nested_model_state_dict_is_found_by_its_key() {
    let ck = read_pth_checkpoint(&fixture("minkunext_tiny_nested.pth")).unwrap();
    assert_eq!(ck.nested_key.as_deref(), Some("model_state_dict"));
    let keys: Vec<&str> = ck.tensors.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "GeM_pool.p",
            "bn0.bn.num_batches_tracked",
            "bn0.bn.running_var",
            "bn0.bn.weight",
            "conv0p1s1.kernel",
            "final.bias"
        ]
    );
    // The same tensors as in the full file.
    let full = read_pth_state_dict(&fixture("minkunext_tiny_official.pth")).unwrap();
    for (k, t) in &ck.tensors {
        let (_, f) = full.iter().find(|(fk, _)| fk == k).unwrap();
        let diff = (t.to_dtype(DType::F64).unwrap() - f.to_dtype(DType::F64).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert_eq!(diff, 0.0, "{k}");
    }
}

#[test]
fn legacy_non_zip_checkpoint_is_rejected_with_a_resave_hint() {
    let path = fixture("minkunext_tiny_legacy.pth");
    match read_pth_state_dict(&path) {
        Err(NetError::BadWeights { path: p, reason }) => {
            assert_eq!(p, path);
            assert!(reason.contains("legacy"), "{reason}");
            assert!(reason.contains("torch.save"), "{reason}");
        }
        other => panic!("expected BadWeights, got {other:?}"),
    }
}

#[test]
fn module_prefix_is_stripped_and_float_dtypes_become_f32() {
    let ck = read_pth_checkpoint(&fixture("pth_misc.pth")).unwrap();
    assert_eq!(ck.nested_key.as_deref(), Some("state_dict"));
    assert!(ck.stripped_prefix);
    let keys: Vec<&str> = ck.tensors.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(keys, ["a_f64", "b_f16", "c_transposed", "d_count"]);
    let t = |i: usize| &ck.tensors[i].1;
    assert_eq!(t(0).dtype(), DType::F32);
    assert_eq!(
        t(0).to_vec2::<f32>().unwrap(),
        vec![vec![0.0, 0.25, 0.5], vec![0.75, 1.0, 1.25]]
    );
    assert_eq!(t(1).dtype(), DType::F32);
    assert_eq!(t(1).to_vec1::<f32>().unwrap(), vec![0.5, -1.25, 2.0]);
    assert_eq!(
        t(2).to_vec2::<f32>().unwrap(),
        vec![vec![0.0, 3.0], vec![1.0, 4.0], vec![2.0, 5.0]]
    );
    assert_eq!(t(3).dtype(), DType::I64);
    assert_eq!(t(3).to_scalar::<i64>().unwrap(), 7);
}

#[test]
fn a_file_that_is_not_a_checkpoint_is_named_in_the_error() {
    let keys = fixture("minkunext_tiny_keys.txt");
    let err = read_pth_state_dict(&keys).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("minkunext_tiny_keys.txt") && msg.contains("not a PyTorch checkpoint"),
        "{msg}"
    );
    assert!(matches!(
        read_pth_state_dict(&fixture("no_such_file.pth")),
        Err(NetError::Io { .. })
    ));
}

#[test]
fn checkpoints_without_a_state_dict_say_what_they_hold() {
    let msg = read_pth_state_dict(&fixture("pth_no_tensors.pth"))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("no tensors found") && msg.contains("epoch") && msg.contains("optimizer"),
        "{msg}"
    );
    let msg = read_pth_state_dict(&fixture("pth_list.pth"))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("not a dict"), "{msg}");
}
