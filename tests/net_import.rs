//! The torch-saved `tiny` checkpoint with the official key names (made once with PyTorch, committed) imports through
//! the `.pth` reader, matches our expected state_dict key for key, survives the safetensors round trip, and gives
//! the same descriptor either way.

use mcl_dlf::cloud::read_cloud;
use mcl_dlf::net::descriptor::PlaceDescriptor;
use mcl_dlf::net::pth::read_pth_state_dict;
use mcl_dlf::net::{MinkConfig, MinkUNeXt, MinkUNeXtDescriptor, expected_state_dict, weights};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

#[test]
fn expected_state_dict_matches_the_torch_module_list() {
    let text = std::fs::read_to_string(fixture("minkunext_tiny_keys.txt")).unwrap();
    let torch: Vec<(String, Vec<usize>)> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (k, s) = l.split_once(' ').unwrap();
            let dims = s.trim_matches(|c| c == '[' || c == ']');
            let shape = if dims.is_empty() {
                vec![]
            } else {
                dims.split(',').map(|d| d.parse().unwrap()).collect()
            };
            (k.to_string(), shape)
        })
        .collect();
    let ours = expected_state_dict(MinkConfig::Tiny);
    assert_eq!(torch.len(), 171);
    let mut a = torch.clone();
    let mut b = ours.clone();
    a.sort();
    b.sort();
    assert_eq!(a, b);
}

#[test]
fn pth_import_equals_safetensors_round_trip() {
    let entries = read_pth_state_dict(&fixture("minkunext_tiny_official.pth")).unwrap();
    assert_eq!(entries.len(), 171);
    let model = MinkUNeXt::from_state_dict(MinkConfig::Tiny, entries).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let st = dir.path().join("tiny.safetensors");
    weights::save(&model, &st, "tiny-fixture", "imported for a test").unwrap();
    let (reloaded, info) = weights::load(&st, MinkConfig::Tiny).unwrap();
    assert_eq!(info.config, "tiny");
    let scan = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("data/samples/kitti/sequences/00/velodyne/000094.bin");
    let cloud = read_cloud(&scan, None).unwrap().cloud;
    let a = MinkUNeXtDescriptor::new(model).describe(&cloud).unwrap();
    let b = MinkUNeXtDescriptor::new(reloaded).describe(&cloud).unwrap();
    assert_eq!(a.len(), 128);
    assert_eq!(a, b, "same weights must give bit-identical descriptors");
    assert!(a.iter().any(|v| *v != a[0]), "descriptor is constant");
    // The same checkpoint does not fit the paper widths: every mismatch is listed.
    let entries = read_pth_state_dict(&fixture("minkunext_tiny_official.pth")).unwrap();
    let err = MinkUNeXt::from_state_dict(MinkConfig::Paper, entries)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("block4.0.pwconv1.kernel") && err.contains("final.kernel"),
        "{err}"
    );
}
