//! The map file: one safetensors file with tensors `node_pose` (f64, N×4: x, y, z, yaw), from version 4 on
//! `node_tilt` (f64, N×2: roll, pitch of each node's sensor; older files load with 0), `node_stamp` (i64, N),
//! `node_drive` (u32, N), `descriptors` (f32, N×D), `cloud_offsets` (u64, N+1) and `cloud_points` (i16, P×3,
//! centimetres in each node's sensor frame), and string metadata `format_version`, `weights_id`,
//! `descriptor_kind`, `descriptor_dim`, `spacing`, `preprocess` (JSON), `drives` (JSON list) and, from version 2
//! on, optionally `fine_calibration` (JSON, [`super::acceptance::FineCalibration`]), and from version 3 on
//! `checksum`: `crc32:` and eight hex digits, the CRC-32 of the file's tensor data (everything after the header),
//! and `checksum_meta`, the CRC-32 of the other metadata (every key and value but the two checksums, in key
//! order), so a damaged threshold or node spacing in the header is refused too (files written before it existed
//! have no `checksum_meta` and are checked on their data only). Version 1 files (no calibration) and version 2
//! files (no checksum, loaded with a warning) still load.
//!
//! Reading validates everything before a [`Map`] exists: version, checksum, shapes, dtypes, offsets; it never
//! panics on a damaged file. Writing goes to a temporary file, synced, renamed into place, and the folder synced:
//! a crash leaves the old map or the new one, never a torn one.

use super::{Backing, Map, MapData, MapError, MapMeta, MapNode, Preprocess};
use crate::net::descriptor::DescriptorKind;
use safetensors::tensor::{Dtype, SafeTensorError, TensorView};
use std::collections::HashMap;
use std::path::Path;

/// Version of the map file layout this build writes (it reads 1 up to this one).
pub const FORMAT_VERSION: u32 = 4;

/// The `checksum` value of a safetensors file's bytes: the CRC-32 of its data section (after the 8-byte header
/// length and the header). `None` when the bytes are too short to hold the header they announce.
fn data_checksum(bytes: &[u8]) -> Option<String> {
    let header: [u8; 8] = bytes.get(..8)?.try_into().ok()?;
    let start = usize::try_from(u64::from_le_bytes(header))
        .ok()?
        .checked_add(8)?;
    Some(format!(
        "crc32:{:08x}",
        crc32fast::hash(bytes.get(start..)?)
    ))
}

/// The `checksum_meta` value of a map's metadata: the CRC-32 of every key and value but the checksums, in key
/// order, each key and value followed by a NUL byte.
fn meta_checksum(md: &HashMap<String, String>) -> String {
    let mut keys: Vec<&String> = md
        .keys()
        .filter(|k| !matches!(k.as_str(), "checksum" | "checksum_meta"))
        .collect();
    keys.sort();
    let mut h = crc32fast::Hasher::new();
    for k in keys {
        for part in [k.as_bytes(), b"\0", md[k].as_bytes(), b"\0"] {
            h.update(part);
        }
    }
    format!("crc32:{:08x}", h.finalize())
}

fn bytes_of<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    v.iter().flat_map(|&x| f(x)).collect()
}

/// Writes a map (atomically: a temporary file next to `path`, then renamed).
pub fn write_map(path: &Path, map: &MapData) -> Result<(), MapError> {
    let bytes = map_bytes(path, map)?;
    let io = |e: std::io::Error| MapError::Io {
        path: path.to_path_buf(),
        source: e,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension("safetensors.partial");
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        std::io::Write::write_all(&mut f, &bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)?;
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
        std::fs::File::open(dir.unwrap_or(Path::new(".")))?.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// The bytes of a map file (`path` names it in errors): what [`write_map`] writes, or what
/// [`Map::from_bytes`] reads in memory.
pub fn map_bytes(path: &Path, map: &MapData) -> Result<Vec<u8>, MapError> {
    let n = map.nodes.len();
    let st = |e: SafeTensorError| MapError::NotAMap {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    if map.descriptors.len() != n * map.descriptor_dim
        || map.cloud_offsets.len() != n + 1
        || map.cloud_points.len() as u64 != 3 * map.cloud_offsets.last().copied().unwrap_or(0)
    {
        return Err(MapError::Shape {
            path: path.to_path_buf(),
            name: "descriptors/cloud_offsets",
            expected: format!("{n} nodes × {} and {} offsets", map.descriptor_dim, n + 1),
            got: format!(
                "{} descriptor values, {} offsets, {} point values",
                map.descriptors.len(),
                map.cloud_offsets.len(),
                map.cloud_points.len()
            ),
        });
    }
    let pose: Vec<f64> = map
        .nodes
        .iter()
        .flat_map(|p| [p.x, p.y, p.z, p.yaw])
        .collect();
    let tilt: Vec<f64> = map.nodes.iter().flat_map(|p| [p.roll, p.pitch]).collect();
    let stamps: Vec<i64> = map.nodes.iter().map(|p| p.stamp_ns).collect();
    let drives: Vec<u32> = map.nodes.iter().map(|p| p.drive).collect();
    let buffers = [
        (
            "node_pose",
            Dtype::F64,
            vec![n, 4],
            bytes_of(&pose, f64::to_le_bytes),
        ),
        (
            "node_tilt",
            Dtype::F64,
            vec![n, 2],
            bytes_of(&tilt, f64::to_le_bytes),
        ),
        (
            "node_stamp",
            Dtype::I64,
            vec![n],
            bytes_of(&stamps, i64::to_le_bytes),
        ),
        (
            "node_drive",
            Dtype::U32,
            vec![n],
            bytes_of(&drives, u32::to_le_bytes),
        ),
        (
            "descriptors",
            Dtype::F32,
            vec![n, map.descriptor_dim],
            bytes_of(&map.descriptors, f32::to_le_bytes),
        ),
        (
            "cloud_offsets",
            Dtype::U64,
            vec![n + 1],
            bytes_of(&map.cloud_offsets, u64::to_le_bytes),
        ),
        (
            "cloud_points",
            Dtype::I16,
            vec![map.cloud_points.len() / 3, 3],
            bytes_of(&map.cloud_points, i16::to_le_bytes),
        ),
    ];
    let views = || -> Result<Vec<(&str, TensorView<'_>)>, MapError> {
        let mut views = Vec::new();
        for (name, dtype, shape, data) in &buffers {
            views.push((
                *name,
                TensorView::new(*dtype, shape.clone(), data).map_err(st)?,
            ));
        }
        Ok(views)
    };
    let meta = &map.meta;
    let json = |v: serde_json::Result<String>| {
        v.map_err(|e| MapError::Metadata {
            path: path.to_path_buf(),
            key: "preprocess/drives",
            reason: e.to_string(),
        })
    };
    let mut info: HashMap<String, String> = [
        ("format_version", FORMAT_VERSION.to_string()),
        ("weights_id", meta.weights_id.clone()),
        (
            "descriptor_kind",
            json(serde_json::to_string(&meta.descriptor_kind))?
                .trim_matches('"')
                .to_string(),
        ),
        ("descriptor_dim", map.descriptor_dim.to_string()),
        ("spacing", meta.spacing.to_string()),
        ("preprocess", json(serde_json::to_string(&meta.preprocess))?),
        ("drives", json(serde_json::to_string(&meta.drives))?),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    if let Some(c) = &meta.fine_calibration {
        info.insert("fine_calibration".into(), json(serde_json::to_string(c))?);
    }
    // The checksum covers the data section, which the header (and so the checksum itself) does not change.
    let unsummed = safetensors::serialize(views()?, Some(info.clone())).map_err(st)?;
    let sum = data_checksum(&unsummed).ok_or_else(|| MapError::NotAMap {
        path: path.to_path_buf(),
        reason: "serialized map shorter than its header".into(),
    })?;
    info.insert("checksum".into(), sum);
    let meta_sum = meta_checksum(&info);
    info.insert("checksum_meta".into(), meta_sum);
    safetensors::serialize(views()?, Some(info)).map_err(st)
}

impl Map {
    /// Opens a map file by memory map and validates it (see the module documentation).
    pub fn open(path: &Path) -> Result<Map, MapError> {
        let file = std::fs::File::open(path).map_err(|e| MapError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        // SAFETY: the map is opened read-only; a file modified underneath a running process is outside the
        // contract (maps are replaced by rename, which keeps the mapped inode intact).
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| MapError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::from_backing(path, Backing::Mapped(mmap))
    }

    /// Parses a map from bytes in memory (tests, maps received over the wire).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Map, MapError> {
        Self::from_backing(path, Backing::Owned(bytes))
    }

    fn from_backing(path: &Path, backing: Backing) -> Result<Map, MapError> {
        let p = || path.to_path_buf();
        let st = safetensors::SafeTensors::deserialize(&backing).map_err(|e| match e {
            SafeTensorError::MetadataIncompleteBuffer => MapError::Truncated {
                path: p(),
                reason: format!(
                    "{} bytes, fewer than the header's tensors need",
                    backing.len()
                ),
            },
            SafeTensorError::HeaderTooSmall | SafeTensorError::InvalidHeaderLength => {
                MapError::Truncated {
                    path: p(),
                    reason: format!("{} bytes, the header is cut off", backing.len()),
                }
            }
            other => MapError::NotAMap {
                path: p(),
                reason: other.to_string(),
            },
        })?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&backing).map_err(|e| MapError::NotAMap {
                path: p(),
                reason: e.to_string(),
            })?;
        let empty = HashMap::new();
        let md = header.metadata().as_ref().unwrap_or(&empty);
        let get = |key: &'static str| {
            md.get(key).ok_or_else(|| MapError::Metadata {
                path: p(),
                key,
                reason: "missing".into(),
            })
        };
        let bad = |key: &'static str, reason: String| MapError::Metadata {
            path: p(),
            key,
            reason,
        };
        let version = get("format_version")?;
        let Some(v) = version
            .parse::<u32>()
            .ok()
            .filter(|v| (1..=FORMAT_VERSION).contains(v))
        else {
            return Err(MapError::Version {
                path: p(),
                found: version.clone(),
                supported: FORMAT_VERSION,
            });
        };
        match (md.get("checksum"), v) {
            (Some(stored), _) => {
                let computed = data_checksum(&backing).unwrap_or_default();
                if &computed != stored {
                    return Err(MapError::Checksum {
                        path: p(),
                        part: "data",
                        stored: stored.clone(),
                        computed,
                    });
                }
                if let Some(stored) = md.get("checksum_meta") {
                    let computed = meta_checksum(md);
                    if &computed != stored {
                        return Err(MapError::Checksum {
                            path: p(),
                            part: "metadata",
                            stored: stored.clone(),
                            computed,
                        });
                    }
                }
            }
            (None, 3..) => return Err(bad("checksum", "missing".into())),
            (None, _) => tracing::warn!(
                path = %path.display(),
                version = v,
                "map file without a checksum (format {v}): damage to its data cannot be detected; rebuild it \
                 with `mcl-dlf map build`"
            ),
        }
        let kind: DescriptorKind =
            serde_json::from_str(&format!("\"{}\"", get("descriptor_kind")?))
                .map_err(|e| bad("descriptor_kind", e.to_string()))?;
        let dim: usize = get("descriptor_dim")?
            .parse()
            .map_err(|e: std::num::ParseIntError| bad("descriptor_dim", e.to_string()))?;
        let spacing: f64 = get("spacing")?
            .parse()
            .map_err(|e: std::num::ParseFloatError| bad("spacing", e.to_string()))?;
        let preprocess: Preprocess = serde_json::from_str(get("preprocess")?)
            .map_err(|e| bad("preprocess", e.to_string()))?;
        let drives: Vec<String> =
            serde_json::from_str(get("drives")?).map_err(|e| bad("drives", e.to_string()))?;
        let fine_calibration = md
            .get("fine_calibration")
            .map(|j| serde_json::from_str(j).map_err(|e| bad("fine_calibration", e.to_string())))
            .transpose()?;
        let meta = MapMeta {
            weights_id: get("weights_id")?.clone(),
            descriptor_kind: kind,
            spacing,
            preprocess,
            drives,
            fine_calibration,
        };

        let tensor = |name: &'static str, dtype: Dtype, shape: &[Option<usize>]| {
            let t = st
                .tensor(name)
                .map_err(|_| MapError::MissingTensor { path: p(), name })?;
            let ok = t.dtype() == dtype
                && t.shape().len() == shape.len()
                && t.shape()
                    .iter()
                    .zip(shape)
                    .all(|(a, b)| b.is_none_or(|b| *a == b));
            if !ok {
                let fmt = |s: &[Option<usize>]| {
                    s.iter()
                        .map(|v| v.map_or("*".to_string(), |v| v.to_string()))
                        .collect::<Vec<_>>()
                        .join("×")
                };
                return Err(MapError::Shape {
                    path: p(),
                    name,
                    expected: format!("{dtype:?} {}", fmt(shape)),
                    got: format!(
                        "{:?} {}",
                        t.dtype(),
                        t.shape()
                            .iter()
                            .map(|v| v.to_string())
                            .collect::<Vec<_>>()
                            .join("×")
                    ),
                });
            }
            Ok(t)
        };
        let pose = tensor("node_pose", Dtype::F64, &[None, Some(4)])?;
        let n = pose.shape()[0];
        if n == 0 {
            return Err(MapError::Empty(p()));
        }
        // Absent before version 4: level nodes.
        let tilt: Vec<f64> = if v >= 4 {
            tensor("node_tilt", Dtype::F64, &[Some(n), Some(2)])?
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect()
        } else {
            vec![0.0; 2 * n]
        };
        let stamps = tensor("node_stamp", Dtype::I64, &[Some(n)])?;
        let drive = tensor("node_drive", Dtype::U32, &[Some(n)])?;
        let desc = tensor("descriptors", Dtype::F32, &[Some(n), Some(dim)])?;
        if dim == 0 {
            return Err(bad("descriptor_dim", "zero".into()));
        }
        let offsets = tensor("cloud_offsets", Dtype::U64, &[Some(n + 1)])?;
        let points = tensor("cloud_points", Dtype::I16, &[None, Some(3)])?;

        let pose: Vec<f64> = pose
            .data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect();
        let stamps: Vec<i64> = stamps
            .data()
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect();
        let drive: Vec<u32> = drive
            .data()
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
            .collect();
        let descriptors: Vec<f32> = desc
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
            .collect();
        let cloud_offsets: Vec<u64> = offsets
            .data()
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect();
        let total = points.shape()[0] as u64;
        if cloud_offsets[0] != 0
            || cloud_offsets.windows(2).any(|w| w[1] < w[0])
            || cloud_offsets[n] != total
        {
            return Err(MapError::Shape {
                path: p(),
                name: "cloud_offsets",
                expected: format!("non-decreasing from 0 to {total}"),
                got: format!("{} … {}", cloud_offsets[0], cloud_offsets[n]),
            });
        }
        if let Some(d) = drive.iter().find(|&&d| d as usize >= meta.drives.len()) {
            return Err(bad(
                "drives",
                format!(
                    "node drive index {d}, but only {} drives listed",
                    meta.drives.len()
                ),
            ));
        }
        if !pose.iter().chain(&tilt).all(|v| v.is_finite())
            || !descriptors.iter().all(|v| v.is_finite())
        {
            return Err(MapError::Shape {
                path: p(),
                name: "node_pose/descriptors",
                expected: "finite values".into(),
                got: "NaN or infinite values".into(),
            });
        }
        let nodes = (0..n)
            .map(|i| MapNode {
                x: pose[4 * i],
                y: pose[4 * i + 1],
                z: pose[4 * i + 2],
                yaw: pose[4 * i + 3],
                roll: tilt[2 * i],
                pitch: tilt[2 * i + 1],
                drive: drive[i],
                stamp_ns: stamps[i],
            })
            .collect();
        // Byte range of the points inside the whole buffer.
        let start = points.data().as_ptr() as usize - backing.as_ptr() as usize;
        let cloud_bytes = start..start + points.data().len();
        drop(st);
        Ok(Map {
            path: p(),
            meta,
            nodes,
            descriptor_dim: dim,
            descriptors,
            cloud_offsets,
            backing,
            cloud_bytes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{MapData, MapMeta, MapNode, Preprocess, encode_cloud};
    use nalgebra::Point3;

    fn sample() -> MapData {
        let cloud = crate::cloud::PointCloud::from_points(vec![
            Point3::new(1.234, -5.0, 0.5),
            Point3::new(-80.0, 12.5, -1.25),
        ]);
        let (cm, dropped) = encode_cloud(&cloud);
        assert_eq!(dropped, 0);
        MapData {
            meta: MapMeta {
                weights_id: "w-123".into(),
                descriptor_kind: DescriptorKind::Scancontext,
                spacing: 1.0,
                preprocess: Preprocess::default(),
                drives: vec!["a".into(), "b".into()],
                fine_calibration: None,
            },
            nodes: vec![
                MapNode {
                    x: 1.0,
                    y: 2.0,
                    z: 0.5,
                    yaw: 0.3,
                    roll: 0.0,
                    pitch: 0.0,
                    drive: 0,
                    stamp_ns: 10,
                },
                MapNode {
                    x: -4.0,
                    y: 7.5,
                    z: 0.0,
                    yaw: -3.0,
                    roll: 0.0,
                    pitch: 0.0,
                    drive: 1,
                    stamp_ns: 20,
                },
            ],
            descriptor_dim: 3,
            descriptors: vec![1.0, 2.0, 3.0, -1.0, 0.5, 0.25],
            cloud_offsets: vec![0, 2, 3],
            cloud_points: [cm, vec![100, 200, 300]].concat(),
        }
    }

    #[test]
    fn round_trip_by_mmap() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let data = sample();
        write_map(&path, &data).unwrap();
        let m = Map::open(&path).unwrap();
        assert_eq!(m.meta(), &data.meta);
        assert_eq!(m.nodes(), &data.nodes[..]);
        assert_eq!(m.descriptor(1).unwrap(), &[-1.0, 0.5, 0.25]);
        let c0 = m.node_cloud(0).unwrap();
        assert_eq!(c0.len(), 2);
        assert!((c0.points[0] - Point3::new(1.23, -5.0, 0.5)).norm() < 1e-5);
        assert!((c0.points[1] - Point3::new(-80.0, 12.5, -1.25)).norm() < 1e-5);
        assert_eq!(
            m.node_cloud(1).unwrap().points,
            vec![Point3::new(1.0, 2.0, 3.0)]
        );
        assert!(matches!(
            m.node_cloud(2),
            Err(MapError::NodeIndex { index: 2, len: 2 })
        ));
        let nodes = m.nodes_for_mcl().unwrap();
        assert_eq!(nodes.len(), 2);
        assert_eq!(nodes.position(1), [-4.0, 7.5]);
        m.check_descriptor(DescriptorKind::Scancontext, "w-123")
            .unwrap();
        assert!(matches!(
            m.check_descriptor(DescriptorKind::Scancontext, "other"),
            Err(MapError::WeightsMismatch { .. })
        ));
        assert!(matches!(
            m.check_descriptor(DescriptorKind::Minkunext, "w-123"),
            Err(MapError::KindMismatch { .. })
        ));
    }

    /// Writes `data` with its metadata edited by `edit` (and its metadata checksum made to match, as a writer of
    /// such a file would).
    fn write_edited(path: &Path, data: &MapData, edit: impl Fn(&mut HashMap<String, String>)) {
        write_raw_edited(path, data, |m| {
            edit(m);
            if m.contains_key("checksum_meta") {
                let sum = meta_checksum(m);
                m.insert("checksum_meta".into(), sum);
            }
        });
    }

    /// Writes `data` with its metadata edited by `edit`, checksums left as they were.
    fn write_raw_edited(path: &Path, data: &MapData, edit: impl Fn(&mut HashMap<String, String>)) {
        write_map(path, data).unwrap();
        let bytes = std::fs::read(path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let mut md = header.metadata().clone().unwrap();
        edit(&mut md);
        let views: Vec<(String, TensorView)> = st.tensors();
        safetensors::serialize_to_file(views, Some(md), path).unwrap();
    }

    #[test]
    fn damaged_metadata_fails_its_checksum_and_a_map_written_before_it_still_loads() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let data = sample();
        // A digit of the node spacing changed: still a valid number, so only the checksum can tell.
        write_raw_edited(&path, &data, |m| {
            let spacing = m["spacing"].replace('1', "3");
            assert_ne!(spacing, m["spacing"]);
            m.insert("spacing".into(), spacing);
        });
        match Map::open(&path) {
            Err(
                e @ MapError::Checksum {
                    part: "metadata", ..
                },
            ) => {
                assert!(e.to_string().contains("metadata's checksum"), "{e}")
            }
            other => panic!("expected a metadata checksum error, got {other:?}"),
        }
        // Written before `checksum_meta` existed: checked on its data only.
        write_raw_edited(&path, &data, |m| {
            m.remove("checksum_meta");
        });
        assert_eq!(Map::open(&path).unwrap().len(), 2);
    }

    #[test]
    fn damaged_data_fails_the_checksum_and_a_format_2_map_without_one_still_loads() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let data = sample();
        write_map(&path, &data).unwrap();
        let good = std::fs::read(&path).unwrap();
        assert!(Map::open(&path).is_ok());
        // One bit of the last tensor byte flipped: the header still parses, the data is wrong.
        let mut bad = good.clone();
        *bad.last_mut().unwrap() ^= 0x01;
        std::fs::write(&path, &bad).unwrap();
        match Map::open(&path) {
            Err(MapError::Checksum {
                stored, computed, ..
            }) => {
                assert!(stored.starts_with("crc32:") && computed.starts_with("crc32:"));
                assert_ne!(stored, computed);
            }
            other => panic!("expected a checksum error, got {other:?}"),
        }
        // A format-2 file has no checksum: it loads (with a warning); a format-3 file without one is refused.
        write_edited(&path, &data, |m| {
            m.remove("checksum");
            m.insert("format_version".into(), "2".into());
        });
        assert_eq!(Map::open(&path).unwrap().len(), 2);
        write_edited(&path, &data, |m| {
            m.remove("checksum");
        });
        assert!(matches!(
            Map::open(&path),
            Err(MapError::Metadata {
                key: "checksum",
                ..
            })
        ));
    }

    #[test]
    fn node_tilt_round_trips_and_a_format_3_map_has_level_nodes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let mut data = sample();
        data.nodes[0].roll = 0.02;
        data.nodes[0].pitch = -0.03;
        write_map(&path, &data).unwrap();
        let m = Map::open(&path).unwrap();
        assert_eq!((m.nodes()[0].roll, m.nodes()[0].pitch), (0.02, -0.03));
        let (r, p, y) = m.nodes()[0].pose().rotation.euler_angles();
        assert!((r - 0.02).abs() < 1e-12 && (p + 0.03).abs() < 1e-12 && (y - 0.3).abs() < 1e-12);
        // Format 3 did not keep the tilt: its nodes are level, whatever else the file holds.
        write_edited(&path, &data, |m| {
            m.insert("format_version".into(), "3".into());
        });
        let m = Map::open(&path).unwrap();
        assert_eq!((m.nodes()[0].roll, m.nodes()[0].pitch), (0.0, 0.0));
        assert_eq!(m.nodes()[0].yaw, 0.3);
    }

    #[test]
    fn a_format_1_map_loads_without_calibration_and_a_calibrated_one_keeps_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let data = sample();
        // An older file: version 1, no calibration key.
        write_edited(&path, &data, |m| {
            m.insert("format_version".into(), "1".into());
            assert!(!m.contains_key("fine_calibration"));
        });
        let m = Map::open(&path).unwrap();
        assert_eq!(m.meta().fine_calibration, None);
        assert_eq!(m.len(), 2);

        let mut calibrated = data.clone();
        calibrated.meta.fine_calibration =
            Some(crate::map::acceptance::icp_example(&[0.7, 0.66], &[0.31]));
        write_map(&path, &calibrated).unwrap();
        let m = Map::open(&path).unwrap();
        assert_eq!(m.meta(), &calibrated.meta);
        let icp = m
            .meta()
            .fine_calibration
            .as_ref()
            .unwrap()
            .method("icp")
            .unwrap();
        assert!(icp.min_fitness.unwrap() > 0.31 && icp.min_fitness.unwrap() < 0.32);

        // A damaged calibration is a metadata error naming the key.
        write_edited(&path, &calibrated, |m| {
            m.insert("fine_calibration".into(), "{\"methods\": 3}".into());
        });
        assert!(matches!(
            Map::open(&path),
            Err(MapError::Metadata {
                key: "fine_calibration",
                ..
            })
        ));
    }

    #[test]
    fn each_corruption_has_its_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let data = sample();

        write_map(&path, &data).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for cut in [4, 40, bytes.len() - 5] {
            let e = Map::from_bytes(&path, bytes[..cut].to_vec()).unwrap_err();
            assert!(matches!(e, MapError::Truncated { .. }), "cut {cut}: {e}");
            assert!(e.to_string().contains("m.safetensors"));
        }
        let e = Map::from_bytes(&path, b"\x05\0\0\0\0\0\0\0hello".to_vec()).unwrap_err();
        assert!(matches!(e, MapError::NotAMap { .. }), "{e}");

        write_edited(&path, &data, |m| {
            m.insert("format_version".into(), "99".into());
        });
        assert!(matches!(Map::open(&path), Err(MapError::Version { found, .. }) if found == "99"));

        write_edited(&path, &data, |m| {
            m.remove("weights_id");
        });
        assert!(matches!(
            Map::open(&path),
            Err(MapError::Metadata {
                key: "weights_id",
                ..
            })
        ));

        // The header says 4-d descriptors, the tensor is 2×3.
        write_edited(&path, &data, |m| {
            m.insert("descriptor_dim".into(), "4".into());
        });
        assert!(matches!(
            Map::open(&path),
            Err(MapError::Shape {
                name: "descriptors",
                ..
            })
        ));

        let mut bad = data.clone();
        bad.cloud_offsets = vec![0, 3, 2];
        bad.cloud_points.truncate(6);
        write_map(&path, &bad).unwrap();
        assert!(matches!(
            Map::open(&path),
            Err(MapError::Shape {
                name: "cloud_offsets",
                ..
            })
        ));

        let mut bad = data.clone();
        bad.nodes[1].drive = 7;
        write_map(&path, &bad).unwrap();
        assert!(matches!(
            Map::open(&path),
            Err(MapError::Metadata { key: "drives", .. })
        ));

        let empty = MapData {
            nodes: vec![],
            descriptors: vec![],
            cloud_offsets: vec![0],
            cloud_points: vec![],
            ..data.clone()
        };
        write_map(&path, &empty).unwrap();
        assert!(matches!(Map::open(&path), Err(MapError::Empty(_))));

        assert!(matches!(
            Map::open(&dir.path().join("missing.safetensors")),
            Err(MapError::Io { .. })
        ));
    }
}
