//! NCLT `velodyne_sync/<utime>.bin` scans: 8-byte records of u16 x, y, z (raw · 0.005 − 100 m), u8 intensity and
//! u8 laser id, little-endian, no header (docs/formats.md §1.3). Coordinates are decoded as **unsigned** words
//! (kiss-icp's signed reading is wrong above +63.8 m) and kept in the file's own frame.

use super::{CloudError, PointCloud};
use nalgebra::Point3;
use std::path::Path;

/// Metres per raw unit.
pub const NCLT_SCALE: f64 = 0.005;
/// Offset subtracted after scaling, metres.
pub const NCLT_OFFSET: f64 = 100.0;
/// Bytes per point record.
pub const NCLT_RECORD_BYTES: usize = 8;

/// Decodes one raw coordinate word.
pub fn decode_coord(raw: u16) -> f64 {
    raw as f64 * NCLT_SCALE - NCLT_OFFSET
}

/// Encodes a coordinate to the nearest raw word, or `None` if it lies outside −100 … +227.675 m (or is not finite).
pub fn encode_coord(metres: f64) -> Option<u16> {
    let raw = ((metres + NCLT_OFFSET) / NCLT_SCALE).round();
    (raw.is_finite() && (0.0..=65535.0).contains(&raw)).then_some(raw as u16)
}

/// Decodes the bytes of a `velodyne_sync` file (`path` is only used in errors).
pub fn decode_velodyne_sync(bytes: &[u8], path: &Path) -> Result<PointCloud, CloudError> {
    if !bytes.len().is_multiple_of(NCLT_RECORD_BYTES) {
        return Err(CloudError::malformed(
            path,
            format!(
                "NCLT velodyne_sync size {} is not a multiple of {NCLT_RECORD_BYTES} bytes (truncated?)",
                bytes.len()
            ),
        ));
    }
    let n = bytes.len() / NCLT_RECORD_BYTES;
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n),
        intensity: Some(Vec::with_capacity(n)),
        ring: Some(Vec::with_capacity(n)),
    };
    let (intensity, ring) = (
        cloud.intensity.as_mut().unwrap(),
        cloud.ring.as_mut().unwrap(),
    );
    for rec in bytes.chunks_exact(NCLT_RECORD_BYTES) {
        let w = |i: usize| decode_coord(u16::from_le_bytes([rec[i], rec[i + 1]])) as f32;
        cloud.points.push(Point3::new(w(0), w(2), w(4)));
        intensity.push(rec[6] as f32);
        ring.push(rec[7] as u16);
    }
    Ok(cloud)
}

/// Encodes a cloud as `velodyne_sync` bytes. Intensity is clamped to 0–255 (0 when absent), ring to 0–255.
pub fn encode_velodyne_sync(cloud: &PointCloud, path: &Path) -> Result<Vec<u8>, CloudError> {
    let mut out = Vec::with_capacity(cloud.len() * NCLT_RECORD_BYTES);
    for (i, p) in cloud.points.iter().enumerate() {
        for v in [p.x, p.y, p.z] {
            let raw = encode_coord(v as f64).ok_or_else(|| CloudError::Unrepresentable {
                path: path.to_path_buf(),
                reason: format!("point {i} coordinate {v} outside NCLT range -100..227.675 m"),
            })?;
            out.extend_from_slice(&raw.to_le_bytes());
        }
        let inten = cloud.intensity.as_ref().map_or(0.0, |v| v[i]);
        out.push(inten.round().clamp(0.0, 255.0) as u8);
        out.push(cloud.ring.as_ref().map_or(0, |v| v[i].min(255)) as u8);
    }
    Ok(out)
}

/// Reads a `velodyne_sync/<utime>.bin` scan.
pub fn read_velodyne_sync(path: &Path) -> Result<PointCloud, CloudError> {
    let bytes = std::fs::read(path).map_err(|e| CloudError::io(path, e))?;
    decode_velodyne_sync(&bytes, path)
}

/// Writes a `velodyne_sync/<utime>.bin` scan.
pub fn write_velodyne_sync(path: &Path, cloud: &PointCloud) -> Result<(), CloudError> {
    let bytes = encode_velodyne_sync(cloud, path)?;
    std::fs::write(path, bytes).map_err(|e| CloudError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unsigned_decoding_and_round_trip() {
        assert_eq!(decode_coord(0), -100.0);
        assert!((decode_coord(65535) - 227.675).abs() < 1e-9);
        // A coordinate above 63.84 m must survive (the signed-int16 bug).
        let c = PointCloud {
            points: vec![
                Point3::new(70.123, -99.9, 0.0026),
                Point3::new(-3.0, 5.0, 200.0),
            ],
            intensity: Some(vec![12.0, 255.0]),
            ring: Some(vec![0, 31]),
        };
        let p = Path::new("mem.bin");
        let bytes = encode_velodyne_sync(&c, p).unwrap();
        assert_eq!(bytes.len(), 16);
        let back = decode_velodyne_sync(&bytes, p).unwrap();
        for (a, b) in back.points.iter().zip(&c.points) {
            assert!((a - b).abs().max() <= 0.0025 + 1e-5, "{a} vs {b}");
        }
        assert_eq!(back.ring, c.ring);
        assert_eq!(back.intensity, c.intensity);
        // Bit-exact on a second round trip.
        assert_eq!(encode_velodyne_sync(&back, p).unwrap(), bytes);
    }

    #[test]
    fn errors_name_the_file() {
        let e = decode_velodyne_sync(&[0u8; 12], Path::new("/x/123.bin")).unwrap_err();
        assert!(e.to_string().contains("/x/123.bin") && e.to_string().contains("multiple of 8"));
        let far = PointCloud::from_points(vec![Point3::new(300.0, 0.0, 0.0)]);
        assert!(matches!(
            encode_velodyne_sync(&far, Path::new("o.bin")),
            Err(CloudError::Unrepresentable { .. })
        ));
    }
}
