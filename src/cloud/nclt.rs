//! NCLT `velodyne_sync/<utime>.bin` scans: 8-byte records of u16 x, y, z (raw · 0.005 − 100 m), u8 intensity and
//! u8 laser id, little-endian, no header (docs/formats.md §1.3). Coordinates are decoded as **unsigned** words
//! (kiss-icp's signed reading is wrong above +63.8 m) and kept in the file's own frame; and the raw
//! `velodyne_hits.bin` packet stream (§1.4), read with resynchronisation on the packet magic.
//!
//! The files are in an NED-style body frame (x forward, y right, z down). [`nclt_to_rep103_points`] and
//! [`nclt_to_rep103_pose`] are the one place where that is converted to REP-103 (x forward, y left, z up); the map
//! F = diag(1, −1, −1) is its own inverse, so the same functions convert back. Nothing here reads CSVs or sessions.

use super::{CloudError, PointCloud};
use crate::geometry::Pose;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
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
    let mut points = Vec::with_capacity(n);
    let mut intensity = Vec::with_capacity(n);
    let mut ring = Vec::with_capacity(n);
    for rec in bytes.chunks_exact(NCLT_RECORD_BYTES) {
        let w = |i: usize| decode_coord(u16::from_le_bytes([rec[i], rec[i + 1]])) as f32;
        points.push(Point3::new(w(0), w(2), w(4)));
        intensity.push(rec[6] as f32);
        ring.push(rec[7] as u16);
    }
    Ok(PointCloud {
        points,
        intensity: Some(intensity),
        ring: Some(ring),
    })
}

/// Encodes a cloud as `velodyne_sync` bytes. Intensity is clamped to 0–255 (0 when absent), ring to 0–255.
pub fn encode_velodyne_sync(cloud: &PointCloud, path: &Path) -> Result<Vec<u8>, CloudError> {
    if !cloud.is_consistent() {
        return Err(CloudError::Unrepresentable {
            path: path.to_path_buf(),
            reason: "attribute lengths differ from the point count".into(),
        });
    }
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

/// The packet magic of `velodyne_hits.bin`: four u16 LE words 44444.
pub const HITS_MAGIC: [u8; 8] = [0x9C, 0xAD, 0x9C, 0xAD, 0x9C, 0xAD, 0x9C, 0xAD];
/// Bytes of a `velodyne_hits.bin` packet header (magic, num_hits, utime, padding).
pub const HITS_HEADER_BYTES: usize = 24;
/// Packets claiming more hits than this are treated as corrupt (a real HDL-32E packet holds 384).
pub const HITS_MAX_PER_PACKET: u32 = 100_000;

/// One packet of `velodyne_hits.bin`: its timestamp and hits.
#[derive(Debug, Clone, PartialEq)]
pub struct HitsPacket {
    /// Packet time, microseconds since the Unix epoch.
    pub utime: u64,
    /// Byte offset of the packet in the file.
    pub offset: usize,
    /// The hits (same layout and scaling as `velodyne_sync`), with intensity and laser id.
    pub cloud: PointCloud,
}

/// Result of decoding a `velodyne_hits.bin` stream: the good packets and what had to be skipped.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HitsRead {
    /// Packets in file order.
    pub packets: Vec<HitsPacket>,
    /// Bytes skipped while resynchronising on the magic (corrupt packets, trailing garbage).
    pub skipped_bytes: usize,
    /// One line per bad packet: byte offset and what was wrong.
    pub bad_packets: Vec<String>,
}

impl HitsRead {
    /// Total number of hits over all packets.
    pub fn total_hits(&self) -> usize {
        self.packets.iter().map(|p| p.cloud.len()).sum()
    }
}

fn find_magic(bytes: &[u8], from: usize) -> Option<usize> {
    bytes
        .get(from..)?
        .windows(HITS_MAGIC.len())
        .position(|w| w == HITS_MAGIC)
        .map(|p| p + from)
}

/// Decodes a `velodyne_hits.bin` stream. A bad packet (wrong magic, absurd hit count, truncated body) is reported
/// in [`HitsRead::bad_packets`] and reading resumes at the next magic; only a non-empty stream with no good packet
/// at all is an error.
pub fn decode_velodyne_hits(bytes: &[u8], path: &Path) -> Result<HitsRead, CloudError> {
    let mut out = HitsRead::default();
    let mut pos = 0usize;
    while pos < bytes.len() {
        let header = bytes.get(pos..pos + HITS_HEADER_BYTES);
        let problem = match header {
            None => Some(format!(
                "{} trailing bytes, shorter than a packet header",
                bytes.len() - pos
            )),
            Some(h) if h[0..8] != HITS_MAGIC => Some("bad magic".to_string()),
            Some(h) => {
                let n = u32::from_le_bytes([h[8], h[9], h[10], h[11]]);
                let body = n as usize * NCLT_RECORD_BYTES;
                if n > HITS_MAX_PER_PACKET {
                    Some(format!("num_hits {n} exceeds {HITS_MAX_PER_PACKET}"))
                } else if pos + HITS_HEADER_BYTES + body > bytes.len() {
                    Some(format!("truncated: num_hits {n} needs {body} bytes"))
                } else {
                    let mut t = [0u8; 8];
                    t.copy_from_slice(&h[12..20]);
                    let start = pos + HITS_HEADER_BYTES;
                    let cloud = decode_velodyne_sync(&bytes[start..start + body], path)?;
                    out.packets.push(HitsPacket {
                        utime: u64::from_le_bytes(t),
                        offset: pos,
                        cloud,
                    });
                    pos = start + body;
                    None
                }
            }
        };
        if let Some(reason) = problem {
            out.bad_packets.push(format!("byte {pos}: {reason}"));
            let next = find_magic(bytes, pos + 1).unwrap_or(bytes.len());
            out.skipped_bytes += next - pos;
            pos = next;
        }
    }
    if out.packets.is_empty() && !bytes.is_empty() {
        return Err(CloudError::malformed(
            path,
            format!(
                "no valid velodyne_hits packet in {} bytes (first problem: {})",
                bytes.len(),
                out.bad_packets.first().map_or("none", String::as_str)
            ),
        ));
    }
    Ok(out)
}

/// Encodes packets as a `velodyne_hits.bin` stream (the inverse of [`decode_velodyne_hits`]).
pub fn encode_velodyne_hits(
    packets: &[(u64, PointCloud)],
    path: &Path,
) -> Result<Vec<u8>, CloudError> {
    let mut out = Vec::new();
    for (utime, cloud) in packets {
        out.extend_from_slice(&HITS_MAGIC);
        out.extend_from_slice(&(cloud.len() as u32).to_le_bytes());
        out.extend_from_slice(&utime.to_le_bytes());
        out.extend_from_slice(&[0u8; 4]);
        out.extend(encode_velodyne_sync(cloud, path)?);
    }
    Ok(out)
}

/// Reads a `velodyne_hits.bin` file (memory-mapped: the real files are gigabytes).
pub fn read_velodyne_hits(path: &Path) -> Result<HitsRead, CloudError> {
    let file = std::fs::File::open(path).map_err(|e| CloudError::io(path, e))?;
    let len = file.metadata().map_err(|e| CloudError::io(path, e))?.len();
    if len == 0 {
        return Ok(HitsRead::default());
    }
    // SAFETY: the map is read-only and dropped before returning; a file truncated by another process while we read
    // it is outside what this reader promises.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| CloudError::io(path, e))?;
    decode_velodyne_hits(&map, path)
}

/// NCLT (NED-style: y right, z down) → REP-103 (y left, z up) for points: (x, y, z) → (x, −y, −z). Its own inverse.
pub fn nclt_to_rep103_points(cloud: &PointCloud) -> PointCloud {
    let mut out = cloud.clone();
    for p in &mut out.points {
        p.y = -p.y;
        p.z = -p.z;
    }
    out
}

/// REP-103 → NCLT for points; the same map as [`nclt_to_rep103_points`].
pub fn rep103_to_nclt_points(cloud: &PointCloud) -> PointCloud {
    nclt_to_rep103_points(cloud)
}

/// NCLT → REP-103 for a pose (world and body frames both flipped): T → F·T·F with F = diag(1, −1, −1).
/// Its own inverse.
pub fn nclt_to_rep103_pose(pose: &Pose) -> Pose {
    let t = pose.translation.vector;
    // F·R·F for a rotation by angle θ about axis a is the rotation by θ about F·a (F has det +1).
    let q = pose.rotation.quaternion();
    let rot = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(q.w, q.i, -q.j, -q.k));
    Isometry3::from_parts(Translation3::new(t.x, -t.y, -t.z), rot)
}

/// REP-103 → NCLT for a pose; the same map as [`nclt_to_rep103_pose`].
pub fn rep103_to_nclt_pose(pose: &Pose) -> Pose {
    nclt_to_rep103_pose(pose)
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
        let bad = PointCloud {
            intensity: Some(vec![]),
            ..PointCloud::from_points(vec![Point3::origin()])
        };
        assert!(encode_velodyne_sync(&bad, Path::new("o.bin")).is_err());
    }

    #[test]
    fn hits_stream_resyncs_after_a_bad_packet() {
        let p = Path::new("/s/velodyne_hits.bin");
        let a = PointCloud {
            points: vec![Point3::new(1.0, 2.0, 3.0), Point3::new(-4.0, 5.5, 0.0)],
            intensity: Some(vec![7.0, 8.0]),
            ring: Some(vec![3, 30]),
        };
        let b = PointCloud {
            points: vec![Point3::new(10.0, -20.0, 1.5)],
            intensity: Some(vec![9.0]),
            ring: Some(vec![31]),
        };
        let good = encode_velodyne_hits(&[(100, a.clone()), (200, b.clone())], p).unwrap();
        let read = decode_velodyne_hits(&good, p).unwrap();
        assert_eq!(read.packets.len(), 2);
        assert_eq!((read.skipped_bytes, read.total_hits()), (0, 3));
        assert_eq!(read.packets[1].utime, 200);
        assert_eq!(read.packets[1].cloud, b);
        // Garbage between packets, a corrupt hit count, and a truncated last packet.
        let mut bad = vec![1u8, 2, 3, 4, 5];
        bad.extend_from_slice(&good[..40]);
        let mut corrupt = good[..24].to_vec();
        corrupt[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        bad.extend(corrupt);
        bad.extend_from_slice(&good[40..]);
        bad.extend_from_slice(&good[..30]);
        let read = decode_velodyne_hits(&bad, p).unwrap();
        assert_eq!(read.packets.len(), 2, "{:?}", read.bad_packets);
        assert_eq!(read.bad_packets.len(), 3, "{:?}", read.bad_packets);
        assert_eq!(read.skipped_bytes, 5 + 24 + 30);
        assert_eq!(read.packets[0].cloud.ring, a.ring);
        let e = decode_velodyne_hits(&[0u8; 50], p).unwrap_err();
        assert!(e.to_string().contains("velodyne_hits.bin") && e.to_string().contains("no valid"));
    }

    #[test]
    fn rep103_conversion_is_an_involution_and_consistent() {
        use crate::geometry::pose_from_xyz_rpy;
        let t = pose_from_xyz_rpy(1.0, 2.0, 3.0, 0.1, -0.2, 0.7);
        let c = PointCloud::from_points(vec![Point3::new(1.0, 2.0, -3.0)]);
        let f = nclt_to_rep103_pose(&t);
        assert!(
            (rep103_to_nclt_pose(&f).to_homogeneous() - t.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        // Transforming then converting equals converting then transforming.
        let a = nclt_to_rep103_points(&c.transformed(&t));
        let b = nclt_to_rep103_points(&c).transformed(&f);
        assert!((a.points[0] - b.points[0]).norm() < 1e-5);
        let fm = nalgebra::Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
        assert!(
            (fm * t.to_homogeneous() * fm - f.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        assert_eq!(rep103_to_nclt_points(&nclt_to_rep103_points(&c)), c);
    }
}
