//! PCD (PCL) point files through the `pcd-rs` crate: any schema is read with its dynamic reader, with x, y, z found
//! by field name; an intensity-like field (`intensity`, `reflectance`, `reflectivity`, `i`; or, failing those, the
//! red channel of a packed `rgb`/`rgba` as the ARVC exporter stores reflectivity) and a ring-like field (`ring`,
//! `laser_id`, `laser`, `line`) are kept. Files are written as x, y, z [intensity] [ring] in any of the three
//! encodings.
//!
//! Only the container lives here: non-finite points are passed through (counted and dropped in `format.rs`).

use super::{CloudError, PointCloud};
use nalgebra::Point3;
use pcd_rs::{
    DataKind, DynReader, DynRecord, Field, FieldDef, PcdMeta, Schema, ValueKind, WriterInit,
};
use std::io::{BufReader, Cursor};
use std::path::Path;

/// Field names accepted as intensity, in order of preference.
pub const INTENSITY_FIELDS: [&str; 4] = ["intensity", "reflectance", "reflectivity", "i"];
/// Field names accepted as the laser ring, in order of preference.
pub const RING_FIELDS: [&str; 4] = ["ring", "laser_id", "laser", "line"];

/// How a PCD payload is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PcdEncoding {
    /// One text line a point.
    Ascii,
    /// Packed little-endian records.
    #[default]
    Binary,
    /// LZF-compressed struct-of-arrays.
    BinaryCompressed,
}

impl From<PcdEncoding> for DataKind {
    fn from(e: PcdEncoding) -> Self {
        match e {
            PcdEncoding::Ascii => DataKind::Ascii,
            PcdEncoding::Binary => DataKind::Binary,
            PcdEncoding::BinaryCompressed => DataKind::BinaryCompressed,
        }
    }
}

/// The first element of a field as f64.
fn first_value(field: &Field) -> Option<f64> {
    match field {
        Field::I8(v) => v.first().map(|&x| x as f64),
        Field::I16(v) => v.first().map(|&x| x as f64),
        Field::I32(v) => v.first().map(|&x| x as f64),
        Field::I64(v) => v.first().map(|&x| x as f64),
        Field::U8(v) => v.first().map(|&x| x as f64),
        Field::U16(v) => v.first().map(|&x| x as f64),
        Field::U32(v) => v.first().map(|&x| x as f64),
        Field::U64(v) => v.first().map(|&x| x as f64),
        Field::F32(v) => v.first().map(|&x| x as f64),
        Field::F64(v) => v.first().copied(),
    }
}

/// Red channel of a packed PCL colour field (bytes B, G, R, A little-endian).
fn red_of_packed(field: &Field) -> Option<f64> {
    let bits = match field {
        Field::F32(v) => v.first()?.to_bits(),
        Field::U32(v) => *v.first()?,
        Field::I32(v) => *v.first()? as u32,
        _ => return None,
    };
    Some(((bits >> 16) & 0xff) as f64)
}

fn field_index(fields: &[FieldDef], names: &[&str]) -> Option<usize> {
    names.iter().find_map(|want| {
        fields
            .iter()
            .position(|f| f.name.eq_ignore_ascii_case(want) && f.count >= 1)
    })
}

/// LZF (the `binary_compressed` codec) expands at most this much: a 3-byte back reference stands for 264 bytes.
const LZF_MAX_EXPANSION: u64 = 88;

/// Checks the sizes a PCD header announces against the bytes that follow it, before `pcd-rs` allocates and
/// indexes by them (it sizes buffers from `binary_compressed`'s two length words, indexes its decompressed data by
/// `POINTS` × record size, and sums `COUNT`s unchecked). A header that does not parse is left to the reader's own
/// error.
fn check_sizes(bytes: &[u8], path: &Path) -> Result<(), CloudError> {
    let mut head = Cursor::new(bytes);
    let Ok(meta) = PcdMeta::from_reader(&mut head) else {
        return Ok(());
    };
    let data = &bytes[(head.position() as usize).min(bytes.len())..];
    let bad = |reason: String| Err(CloudError::malformed(path, format!("PCD: {reason}")));
    let record = meta.field_defs.fields.iter().try_fold(0u64, |sum, f| {
        f.count
            .checked_mul(f.kind.byte_size() as u64)
            .and_then(|b| sum.checked_add(b))
    });
    let Some(record) = record else {
        return bad("the fields' COUNT × SIZE overflows".into());
    };
    let len = data.len() as u64;
    match meta.data {
        // A text value takes at least 2 bytes ("0 ") for at most 8 in memory.
        DataKind::Ascii if meta.num_points > 0 && record > 4 * len => bad(format!(
            "one point of {record} bytes cannot be in {len} bytes of ASCII data"
        )),
        DataKind::Binary if meta.num_points > 0 && record > len => bad(format!(
            "one point of {record} bytes cannot be in {len} bytes of binary data"
        )),
        DataKind::BinaryCompressed if data.len() >= 8 => {
            let word =
                |i: usize| u32::from_le_bytes([data[i], data[i + 1], data[i + 2], data[i + 3]]);
            let (compressed, uncompressed) = (word(0) as u64, word(4) as u64);
            if compressed == 0 && uncompressed == 0 {
                return Ok(());
            }
            if compressed > len - 8 {
                return bad(format!(
                    "compressed size {compressed} exceeds the {} bytes after the header",
                    len - 8
                ));
            }
            if uncompressed > compressed * LZF_MAX_EXPANSION {
                return bad(format!(
                    "uncompressed size {uncompressed} is more than LZF can make of {compressed} bytes"
                ));
            }
            let expected = meta.num_points.checked_mul(record);
            if meta.num_points > 0 && expected != Some(uncompressed) {
                return bad(format!(
                    "uncompressed size {uncompressed} is not POINTS {} × {record} bytes",
                    meta.num_points
                ));
            }
            Ok(())
        }
        _ => Ok(()),
    }
}

/// Decodes PCD bytes (`path` is only used in errors).
pub fn decode_pcd(bytes: &[u8], path: &Path) -> Result<PointCloud, CloudError> {
    if bytes.is_empty() {
        return Err(CloudError::malformed(path, "empty file, not a PCD"));
    }
    check_sizes(bytes, path)?;
    let reader = DynReader::from_reader(BufReader::new(Cursor::new(bytes)))
        .map_err(|e| CloudError::malformed(path, format!("PCD header: {e}")))?;
    let fields = reader.meta().field_defs.fields.clone();
    let names: Vec<&str> = fields.iter().map(|f| f.name.as_str()).collect();
    let axis = |n: &str| {
        field_index(&fields, &[n]).ok_or_else(|| {
            CloudError::malformed(
                path,
                format!("PCD has no '{n}' field (fields: {})", names.join(" ")),
            )
        })
    };
    let (ix, iy, iz) = (axis("x")?, axis("y")?, axis("z")?);
    let i_int = field_index(&fields, &INTENSITY_FIELDS);
    let i_rgb = field_index(&fields, &["rgb", "rgba"]).filter(|_| i_int.is_none());
    let i_ring = field_index(&fields, &RING_FIELDS);
    let n = reader.meta().num_points as usize;
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n.min(bytes.len())),
        intensity: (i_int.is_some() || i_rgb.is_some()).then(Vec::new),
        ring: i_ring.map(|_| Vec::new()),
    };
    for (k, rec) in reader.enumerate() {
        let DynRecord(values) =
            rec.map_err(|e| CloudError::malformed(path, format!("PCD point {k}: {e}")))?;
        let get = |i: usize| values.get(i).and_then(first_value);
        let bad = || CloudError::malformed(path, format!("PCD point {k}: missing a value"));
        let (x, y, z) = (
            get(ix).ok_or_else(bad)?,
            get(iy).ok_or_else(bad)?,
            get(iz).ok_or_else(bad)?,
        );
        cloud.points.push(Point3::new(x as f32, y as f32, z as f32));
        if let Some(v) = cloud.intensity.as_mut() {
            let val = match (i_int, i_rgb) {
                (Some(i), _) => get(i),
                (None, Some(i)) => values.get(i).and_then(red_of_packed),
                _ => None,
            };
            v.push(val.ok_or_else(bad)? as f32);
        }
        if let (Some(v), Some(i)) = (cloud.ring.as_mut(), i_ring) {
            v.push(get(i).ok_or_else(bad)?.clamp(0.0, u16::MAX as f64) as u16);
        }
    }
    Ok(cloud)
}

/// Reads a PCD file.
pub fn read_pcd(path: &Path) -> Result<PointCloud, CloudError> {
    let bytes = std::fs::read(path).map_err(|e| CloudError::io(path, e))?;
    decode_pcd(&bytes, path)
}

/// Encodes a cloud as PCD bytes: x, y, z (F32), then `intensity` (F32) and `ring` (U16) where present.
pub fn encode_pcd(
    cloud: &PointCloud,
    encoding: PcdEncoding,
    path: &Path,
) -> Result<Vec<u8>, CloudError> {
    if !cloud.is_consistent() {
        return Err(CloudError::Unrepresentable {
            path: path.to_path_buf(),
            reason: "attribute lengths differ from the point count".into(),
        });
    }
    let def = |name: &str, kind| FieldDef {
        name: name.to_string(),
        kind,
        count: 1,
    };
    let mut fields = vec![
        def("x", ValueKind::F32),
        def("y", ValueKind::F32),
        def("z", ValueKind::F32),
    ];
    if cloud.intensity.is_some() {
        fields.push(def("intensity", ValueKind::F32));
    }
    if cloud.ring.is_some() {
        fields.push(def("ring", ValueKind::U16));
    }
    let init = WriterInit {
        width: cloud.len() as u64,
        height: 1,
        viewpoint: Default::default(),
        data_kind: encoding.into(),
        schema: Some(Schema { fields }),
        version: None,
    };
    let err = |e: pcd_rs::Error| CloudError::Unrepresentable {
        path: path.to_path_buf(),
        reason: format!("PCD writer: {e}"),
    };
    let mut buf = Cursor::new(Vec::new());
    let mut writer = init
        .build_from_writer::<DynRecord, _>(&mut buf)
        .map_err(err)?;
    for (i, p) in cloud.points.iter().enumerate() {
        let mut rec = vec![
            Field::F32(vec![p.x]),
            Field::F32(vec![p.y]),
            Field::F32(vec![p.z]),
        ];
        if let Some(v) = &cloud.intensity {
            rec.push(Field::F32(vec![v[i]]));
        }
        if let Some(v) = &cloud.ring {
            rec.push(Field::U16(vec![v[i]]));
        }
        if let Err(e) = writer.push(&DynRecord(rec)) {
            // The writer panics when dropped unfinished.
            let _ = writer.finish();
            return Err(err(e));
        }
    }
    writer.finish().map_err(err)?;
    Ok(buf.into_inner())
}

/// Writes a PCD file.
pub fn write_pcd(path: &Path, cloud: &PointCloud, encoding: PcdEncoding) -> Result<(), CloudError> {
    let bytes = encode_pcd(cloud, encoding, path)?;
    std::fs::write(path, bytes).map_err(|e| CloudError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            points: vec![
                Point3::new(1.5, -2.25, 0.1),
                Point3::new(-80.0, 3.3, -1.7),
                Point3::new(0.0, 1e-7, 12345.678),
            ],
            intensity: Some(vec![0.25, 17.0, 255.0]),
            ring: Some(vec![0, 31, 127]),
        }
    }

    #[test]
    fn round_trips_in_all_encodings() {
        let c = sample();
        let p = Path::new("t.pcd");
        for enc in [
            PcdEncoding::Ascii,
            PcdEncoding::Binary,
            PcdEncoding::BinaryCompressed,
        ] {
            let bytes = encode_pcd(&c, enc, p).unwrap();
            let back = decode_pcd(&bytes, p).unwrap();
            if enc == PcdEncoding::Ascii {
                for (a, b) in back.points.iter().zip(&c.points) {
                    assert!((a - b).norm() <= 1e-6 * b.coords.norm().max(1.0));
                }
            } else {
                assert_eq!(back, c, "{enc:?}");
            }
        }
        let bare = PointCloud::from_points(c.points.clone());
        let bytes = encode_pcd(&bare, PcdEncoding::Binary, p).unwrap();
        assert_eq!(decode_pcd(&bytes, p).unwrap(), bare);
    }

    #[test]
    fn fields_found_by_name_in_any_order_and_type() {
        let text = "# .PCD v0.7\nVERSION 0.7\nFIELDS ring z reflectivity y x\nSIZE 1 8 2 4 4\n\
                    TYPE U F U F F\nCOUNT 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n\
                    3 1.5 200 2 1\n7 -4 10 5 4\n";
        let c = decode_pcd(text.as_bytes(), Path::new("a.pcd")).unwrap();
        assert_eq!(
            c.points,
            vec![Point3::new(1.0, 2.0, 1.5), Point3::new(4.0, 5.0, -4.0)]
        );
        assert_eq!(c.intensity, Some(vec![200.0, 10.0]));
        assert_eq!(c.ring, Some(vec![3, 7]));
    }

    #[test]
    fn rgb_red_channel_is_the_intensity_fallback() {
        let packed = f32::from_bits(0x00ff_0000);
        let text = format!(
            "VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 1\nHEIGHT 1\n\
             POINTS 1\nDATA ascii\n1 2 3 {packed:e}\n"
        );
        let c = decode_pcd(text.as_bytes(), Path::new("r.pcd")).unwrap();
        assert_eq!(c.intensity, Some(vec![255.0]));
    }

    #[test]
    fn missing_axis_and_garbage_are_errors() {
        let text = "VERSION 0.7\nFIELDS x y intensity\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\n\
                    HEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n";
        let e = decode_pcd(text.as_bytes(), Path::new("/n/noz.pcd")).unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("/n/noz.pcd") && s.contains("no 'z' field"),
            "{s}"
        );
        assert!(decode_pcd(b"", Path::new("e.pcd")).is_err());
        assert!(decode_pcd(b"hello world\n", Path::new("g.pcd")).is_err());
        // Truncated binary payload.
        let bytes = encode_pcd(&sample(), PcdEncoding::Binary, Path::new("t.pcd")).unwrap();
        let e = decode_pcd(&bytes[..bytes.len() - 5], Path::new("t.pcd")).unwrap_err();
        assert!(e.to_string().contains("t.pcd"));
    }
}
