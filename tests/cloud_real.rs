//! Readers and writers on the real samples in `data/samples` (NCLT, KITTI 00, small_gicp PLY, KITTI 07 xyz
//! keyframes), and bad input: each gives a specific error or a counted skip, never a panic.

use mcl_dlf::cloud::nclt::{decode_velodyne_sync, encode_velodyne_sync};
use mcl_dlf::cloud::pcd::{PcdEncoding, encode_pcd};
use mcl_dlf::cloud::{CloudError, CloudFormat, read_cloud, write_cloud};
use std::path::{Path, PathBuf};

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/data/samples");

fn real(rel: &str) -> PathBuf {
    Path::new(REAL).join(rel)
}

#[test]
fn nclt_scan_reads_and_round_trips_bit_exactly() {
    let path = real("nclt/2012-01-15/velodyne_sync/1326652795280148.bin");
    let r = read_cloud(&path, None).unwrap();
    assert_eq!(r.format, CloudFormat::Nclt);
    assert_eq!(r.non_finite_dropped, 0);
    let c = &r.cloud;
    assert!((23_000..24_000).contains(&c.len()), "{} points", c.len());
    assert_eq!(c.len(), 23_546);
    let ranges: Vec<f32> = c.points.iter().map(|p| p.coords.norm()).collect();
    assert!(ranges.iter().all(|&r| (0.0..120.0).contains(&r)));
    let rings = c.ring.as_ref().unwrap();
    assert!(rings.iter().all(|&l| l <= 31));
    let mut seen = [false; 32];
    rings.iter().for_each(|&l| seen[l as usize] = true);
    assert!(seen.iter().all(|&s| s), "all 32 laser ids present");
    // File → cloud → file is bit-exact; cloud → file → cloud stays within the 5 mm quantisation.
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(encode_velodyne_sync(c, &path).unwrap(), bytes);
    let dir = tempfile::tempdir().unwrap();
    let out = dir
        .path()
        .join("velodyne_sync")
        .join("1326652795280148.bin");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    write_cloud(&out, c, None).unwrap();
    assert_eq!(std::fs::read(&out).unwrap(), bytes);
    let moved = c.transformed(&nalgebra::Isometry3::translation(0.0012, -0.0031, 0.0007));
    let back = decode_velodyne_sync(&encode_velodyne_sync(&moved, &out).unwrap(), &out).unwrap();
    for (a, b) in back.points.iter().zip(&moved.points) {
        assert!((a - b).abs().max() <= 0.0025 + 2e-5, "{a} vs {b}");
    }
}

#[test]
fn kitti_scans_read_and_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    for frame in ["000094", "000095", "000198", "000199"] {
        let path = real(&format!("kitti/sequences/00/velodyne/{frame}.bin"));
        let bytes = std::fs::read(&path).unwrap();
        let r = read_cloud(&path, None).unwrap();
        assert_eq!(r.format, CloudFormat::Kitti);
        assert_eq!(r.cloud.len() + r.non_finite_dropped, bytes.len() / 16);
        assert!(r.cloud.len() > 100_000);
        let out = dir.path().join(format!("{frame}.bin"));
        write_cloud(&out, &r.cloud, Some(CloudFormat::Kitti)).unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), bytes, "{frame}");
        // Through PCD and PLY as well, losslessly.
        for ext in ["pcd", "ply"] {
            let p = dir.path().join(format!("{frame}.{ext}"));
            write_cloud(&p, &r.cloud, None).unwrap();
            assert_eq!(
                read_cloud(&p, None).unwrap().cloud,
                r.cloud,
                "{frame}.{ext}"
            );
        }
    }
}

#[test]
fn small_gicp_ply_pair_reads() {
    for (name, n) in [("source.ply", 69_792), ("target.ply", 69_088)] {
        let path = real(&format!("small_gicp/{name}"));
        let r = read_cloud(&path, None).unwrap();
        assert_eq!(r.format, CloudFormat::Ply);
        assert_eq!(r.cloud.len() + r.non_finite_dropped, n, "{name}");
        assert!(r.cloud.intensity.is_some(), "scalar_intensity kept");
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join(name);
        write_cloud(&out, &r.cloud, None).unwrap();
        assert_eq!(read_cloud(&out, None).unwrap().cloud, r.cloud);
    }
}

#[test]
fn kitti07_xyz_keyframes_read() {
    let counts = [21_562, 24_703, 24_573, 16_911, 19_872];
    for (i, n) in counts.into_iter().enumerate() {
        let path = real(&format!("kitti07_keyframes/{i:06}/points.bin"));
        let bytes = std::fs::read(&path).unwrap();
        let r = read_cloud(&path, Some(CloudFormat::Xyz32)).unwrap();
        assert_eq!(r.cloud.len() + r.non_finite_dropped, n);
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("points.xyz32");
        write_cloud(&out, &r.cloud, None).unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), bytes);
    }
}

#[test]
fn bad_input_gives_specific_errors_or_counted_skips() {
    let dir = tempfile::tempdir().unwrap();
    let src = std::fs::read(real("kitti/sequences/00/velodyne/000094.bin")).unwrap();
    // Truncated KITTI and NCLT files.
    let trunc = dir.path().join("000094.bin");
    std::fs::write(&trunc, &src[..src.len() - 7]).unwrap();
    let e = read_cloud(&trunc, None).unwrap_err();
    assert!(matches!(e, CloudError::Malformed { .. }));
    assert!(e.to_string().contains("000094.bin") && e.to_string().contains("truncated"));
    let nclt = dir.path().join("1326652795280148.bin");
    std::fs::write(&nclt, [0u8; 13]).unwrap();
    assert!(
        read_cloud(&nclt, None)
            .unwrap_err()
            .to_string()
            .contains("multiple of 8")
    );
    // NaN / Inf coordinates are dropped and counted.
    let mut poisoned = src[..16 * 100].to_vec();
    poisoned[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    poisoned[16 * 7 + 8..16 * 7 + 12].copy_from_slice(&f32::INFINITY.to_le_bytes());
    let p = dir.path().join("000001.bin");
    std::fs::write(&p, &poisoned).unwrap();
    let r = read_cloud(&p, None).unwrap();
    assert_eq!((r.cloud.len(), r.non_finite_dropped), (98, 2));
    // Empty files, of every format.
    for name in ["000002.bin", "e.pcd", "e.ply", "e.xyz32"] {
        let p = dir.path().join(name);
        std::fs::write(&p, b"").unwrap();
        let e = read_cloud(&p, None).unwrap_err();
        assert!(matches!(e, CloudError::Empty { .. }), "{name}: {e}");
    }
    // Unknown extension, unguessable .bin.
    let p = dir.path().join("scan.las");
    std::fs::write(&p, b"LASF").unwrap();
    assert!(matches!(
        read_cloud(&p, None),
        Err(CloudError::UnknownFormat { .. })
    ));
    let p = dir.path().join("odd.bin");
    std::fs::write(&p, [0u8; 7]).unwrap();
    let e = read_cloud(&p, None).unwrap_err();
    assert!(matches!(e, CloudError::BinSize { len: 7, .. }), "{e}");
    assert!(
        e.to_string().ends_with(
            "odd.bin: file of 7 bytes is not a multiple of 16 (kitti) or 12 (xyz32); pass --format"
        ),
        "{e}"
    );
    // A PCD without z, and one truncated in the middle of its payload.
    let p = dir.path().join("noz.pcd");
    std::fs::write(
        &p,
        "VERSION 0.7\nFIELDS x y intensity\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n\
         POINTS 1\nDATA ascii\n1 2 3\n",
    )
    .unwrap();
    let e = read_cloud(&p, None).unwrap_err().to_string();
    assert!(e.contains("noz.pcd") && e.contains("no 'z' field"), "{e}");
    let c = read_cloud(
        &real("kitti07_keyframes/000000/points.bin"),
        Some(CloudFormat::Xyz32),
    )
    .unwrap()
    .cloud;
    let p = dir.path().join("cut.pcd");
    let bytes = encode_pcd(&c, PcdEncoding::BinaryCompressed, &p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    assert!(
        read_cloud(&p, None)
            .unwrap_err()
            .to_string()
            .contains("cut.pcd")
    );
    // A truncated PLY.
    let ply = std::fs::read(real("small_gicp/source.ply")).unwrap();
    let p = dir.path().join("cut.ply");
    std::fs::write(&p, &ply[..ply.len() - 100]).unwrap();
    assert!(
        read_cloud(&p, None)
            .unwrap_err()
            .to_string()
            .contains("cut.ply")
    );
    // Missing file.
    let e = read_cloud(&dir.path().join("missing.pcd"), None).unwrap_err();
    assert!(matches!(e, CloudError::Io { .. }) && e.to_string().contains("missing.pcd"));
}
