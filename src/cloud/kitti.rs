//! Raw float32 point files: KITTI `velodyne/<frame>.bin` (x, y, z, reflectance as little-endian f32, 16 bytes a
//! point, docs/formats.md §2) and plain `xyz32` (x, y, z only, 12 bytes a point, e.g. the KITTI 07 keyframes).
//!
//! Only byte layout lives here: no frame changes, no filtering of non-finite values (that is `format.rs`' job).

use super::{CloudError, PointCloud};
use nalgebra::Point3;
use std::path::Path;

/// Bytes per KITTI point (x, y, z, reflectance).
pub const KITTI_RECORD_BYTES: usize = 16;
/// Bytes per `xyz32` point.
pub const XYZ32_RECORD_BYTES: usize = 12;

fn f32_at(rec: &[u8], i: usize) -> f32 {
    f32::from_le_bytes([rec[i], rec[i + 1], rec[i + 2], rec[i + 3]])
}

fn check_size(bytes: &[u8], record: usize, what: &str, path: &Path) -> Result<(), CloudError> {
    if !bytes.len().is_multiple_of(record) {
        return Err(CloudError::malformed(
            path,
            format!(
                "file of {} bytes is not a multiple of {record} ({what}): truncated, or another format \
                 (pass --format)",
                bytes.len()
            ),
        ));
    }
    Ok(())
}

/// Decodes KITTI `.bin` bytes; reflectance becomes `intensity` (`path` is only used in errors).
pub fn decode_kitti_bin(bytes: &[u8], path: &Path) -> Result<PointCloud, CloudError> {
    check_size(bytes, KITTI_RECORD_BYTES, "KITTI .bin", path)?;
    let n = bytes.len() / KITTI_RECORD_BYTES;
    let mut points = Vec::with_capacity(n);
    let mut intensity = Vec::with_capacity(n);
    for rec in bytes.chunks_exact(KITTI_RECORD_BYTES) {
        points.push(Point3::new(f32_at(rec, 0), f32_at(rec, 4), f32_at(rec, 8)));
        intensity.push(f32_at(rec, 12));
    }
    Ok(PointCloud {
        points,
        intensity: Some(intensity),
        ring: None,
    })
}

/// Encodes a cloud as KITTI `.bin` bytes (reflectance 0 where the cloud has no intensity; ring is not stored).
pub fn encode_kitti_bin(cloud: &PointCloud) -> Vec<u8> {
    let mut out = Vec::with_capacity(cloud.len() * KITTI_RECORD_BYTES);
    for (i, p) in cloud.points.iter().enumerate() {
        let r = cloud
            .intensity
            .as_ref()
            .and_then(|v| v.get(i).copied())
            .unwrap_or(0.0);
        for v in [p.x, p.y, p.z, r] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Decodes `xyz32` bytes (`path` is only used in errors).
pub fn decode_xyz32(bytes: &[u8], path: &Path) -> Result<PointCloud, CloudError> {
    check_size(bytes, XYZ32_RECORD_BYTES, "xyz32", path)?;
    Ok(PointCloud::from_points(
        bytes
            .chunks_exact(XYZ32_RECORD_BYTES)
            .map(|rec| Point3::new(f32_at(rec, 0), f32_at(rec, 4), f32_at(rec, 8)))
            .collect(),
    ))
}

/// Encodes positions as `xyz32` bytes (attributes are not stored).
pub fn encode_xyz32(cloud: &PointCloud) -> Vec<u8> {
    let mut out = Vec::with_capacity(cloud.len() * XYZ32_RECORD_BYTES);
    for p in &cloud.points {
        for v in [p.x, p.y, p.z] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Reads a KITTI `.bin` scan.
pub fn read_kitti_bin(path: &Path) -> Result<PointCloud, CloudError> {
    let bytes = std::fs::read(path).map_err(|e| CloudError::io(path, e))?;
    decode_kitti_bin(&bytes, path)
}

/// Writes a KITTI `.bin` scan.
pub fn write_kitti_bin(path: &Path, cloud: &PointCloud) -> Result<(), CloudError> {
    std::fs::write(path, encode_kitti_bin(cloud)).map_err(|e| CloudError::io(path, e))
}

/// Reads an `xyz32` file.
pub fn read_xyz32(path: &Path) -> Result<PointCloud, CloudError> {
    let bytes = std::fs::read(path).map_err(|e| CloudError::io(path, e))?;
    decode_xyz32(&bytes, path)
}

/// Writes an `xyz32` file.
pub fn write_xyz32(path: &Path, cloud: &PointCloud) -> Result<(), CloudError> {
    std::fs::write(path, encode_xyz32(cloud)).map_err(|e| CloudError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_and_xyz32_round_trip_bit_exactly() {
        let c = PointCloud {
            points: vec![
                Point3::new(1.5, -2.25, 0.125),
                Point3::new(-80.0, 3.3, -1.7),
            ],
            intensity: Some(vec![0.25, 0.99]),
            ring: None,
        };
        let p = Path::new("m.bin");
        let b = encode_kitti_bin(&c);
        assert_eq!(b.len(), 32);
        assert_eq!(decode_kitti_bin(&b, p).unwrap(), c);
        let x = encode_xyz32(&c);
        assert_eq!(x.len(), 24);
        assert_eq!(decode_xyz32(&x, p).unwrap().points, c.points);
    }

    #[test]
    fn truncated_files_are_rejected_with_the_name() {
        let e = decode_kitti_bin(&[0u8; 20], Path::new("/d/000001.bin")).unwrap_err();
        assert!(e.to_string().contains("/d/000001.bin") && e.to_string().contains("16"));
        assert!(decode_xyz32(&[0u8; 13], Path::new("k.bin")).is_err());
        assert!(
            decode_kitti_bin(&[], Path::new("e.bin"))
                .unwrap()
                .is_empty()
        );
    }
}
