//! PLY point files through the `ply-rs-bw` crate: the `vertex` element's x, y, z (any scalar type), an
//! intensity-like property (`intensity`, `scalar_intensity` as CloudCompare writes it, `reflectance`,
//! `scalar_Intensity`) and a ring-like property (`ring`, `laser_id`) are read; other elements (faces) are ignored.
//! Files are written binary little-endian (or ASCII) as float x, y, z [float intensity] [ushort ring].
//!
//! Only the container lives here: non-finite points are passed through (counted and dropped in `format.rs`).

use super::{CloudError, PointCloud};
use nalgebra::Point3;
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    Addable, DefaultElement, ElementDef, Encoding, Header, Ply, Property, PropertyAccess,
    PropertyAccessResult, PropertyDef, PropertyType, ScalarType,
};
use ply_rs_bw::writer::Writer;
use std::path::Path;

/// Property names accepted as intensity (compared case-insensitively).
pub const PLY_INTENSITY: [&str; 4] = ["intensity", "scalar_intensity", "reflectance", "i"];
/// Property names accepted as the laser ring.
pub const PLY_RING: [&str; 3] = ["ring", "laser_id", "scalar_ring"];

/// One parsed vertex; NaN marks a value the file did not have.
#[derive(Debug, Clone, Copy)]
struct Vertex {
    xyz: [f64; 3],
    intensity: Option<f64>,
    ring: Option<f64>,
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex {
            xyz: [f64::NAN; 3],
            intensity: None,
            ring: None,
        }
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        let v = match property {
            Property::Char(v) => v as f64,
            Property::UChar(v) => v as f64,
            Property::Short(v) => v as f64,
            Property::UShort(v) => v as f64,
            Property::Int(v) => v as f64,
            Property::UInt(v) => v as f64,
            Property::Float(v) => v as f64,
            Property::Double(v) => v,
            _ => return PropertyAccessResult::Ignored,
        };
        let is = |names: &[&str]| names.iter().any(|n| n.eq_ignore_ascii_case(name));
        match name {
            "x" => self.xyz[0] = v,
            "y" => self.xyz[1] = v,
            "z" => self.xyz[2] = v,
            _ if is(&PLY_INTENSITY) => self.intensity = Some(v),
            _ if is(&PLY_RING) => self.ring = Some(v),
            _ => return PropertyAccessResult::Ignored,
        }
        PropertyAccessResult::Set
    }
}

/// The parser's error in words. Its own text may hold a debug dump (`ParseError { location: LineCol { .. } }`);
/// then only the line it names is kept.
fn ply_reason(e: &impl std::fmt::Display) -> String {
    let text = e.to_string();
    if !text.contains("ParseError") && !text.contains('{') {
        return format!("PLY: {text}");
    }
    let number_after = |tag: &str| {
        text.split(tag).nth(1).and_then(|t| {
            t.trim_start()
                .split(|c: char| !c.is_ascii_digit())
                .next()
                .and_then(|n| n.parse::<usize>().ok())
        })
    };
    match number_after("Line ").or_else(|| number_after("line:")) {
        Some(n) => format!("PLY header could not be parsed (line {n})"),
        None => "PLY header could not be parsed".into(),
    }
}

fn scalar_bytes(t: &ScalarType) -> usize {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// Checks the header's record counts against the `body` after it, before the parser loops over them: every
/// element with records has a property, and the records fit in the body (binary: at least their scalars' and
/// list lengths' bytes each; ASCII: a line each). A count of 4 billion empty records would otherwise spin the
/// parser for minutes (found by the fuzzer, `tests/fuzz_inputs.rs`).
fn check_counts(header: &Header, body: &[u8]) -> Result<(), String> {
    let ascii = matches!(header.encoding, Encoding::Ascii);
    let capacity = if ascii {
        body.iter().filter(|&&b| b == b'\n').count() + 1
    } else {
        body.len()
    };
    let mut needed: usize = 0;
    for def in header.elements.values() {
        if def.count == 0 {
            continue;
        }
        if def.properties.is_empty() {
            return Err(format!(
                "PLY element '{}' announces {} records but has no properties",
                def.name, def.count
            ));
        }
        let record = if ascii {
            1
        } else {
            def.properties
                .values()
                .map(|p| match &p.data_type {
                    PropertyType::Scalar(t) | PropertyType::List(t, _) => scalar_bytes(t),
                })
                .sum()
        };
        needed = def
            .count
            .checked_mul(record)
            .and_then(|n| n.checked_add(needed))
            .filter(|&n| n <= capacity)
            .ok_or_else(|| {
                let what = if ascii { "lines" } else { "bytes" };
                format!(
                    "PLY element '{}' announces {} records, more than the {capacity} {what} after the header hold",
                    def.name, def.count
                )
            })?;
    }
    Ok(())
}

/// Decodes PLY bytes (`path` is only used in errors).
pub fn decode_ply(bytes: &[u8], path: &Path) -> Result<PointCloud, CloudError> {
    if bytes.is_empty() {
        return Err(CloudError::malformed(path, "empty file, not a PLY"));
    }
    if !(bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n")) {
        return Err(CloudError::malformed(
            path,
            "not a PLY file: its first line is not \"ply\"",
        ));
    }
    let parser = Parser::<Vertex>::new();
    let mut reader = Reader::new(bytes);
    let header = parser
        .read_header(&mut reader)
        .map_err(|e| CloudError::malformed(path, ply_reason(&e)))?;
    check_counts(&header, reader.get_ref()).map_err(|e| CloudError::malformed(path, e))?;
    let payload = parser
        .read_payload(&mut reader, &header)
        .map_err(|e| CloudError::malformed(path, ply_reason(&e)))?;
    let Some(def) = header.elements.get("vertex") else {
        return Err(CloudError::malformed(path, "PLY has no 'vertex' element"));
    };
    for axis in ["x", "y", "z"] {
        if !def.properties.contains_key(axis) {
            return Err(CloudError::malformed(
                path,
                format!("PLY vertex element has no '{axis}' property"),
            ));
        }
    }
    let find = |names: &[&str]| {
        def.properties
            .keys()
            .any(|k| names.iter().any(|n| n.eq_ignore_ascii_case(k)))
    };
    let (has_i, has_r) = (find(&PLY_INTENSITY), find(&PLY_RING));
    let empty = Vec::new();
    let verts = payload.get("vertex").unwrap_or(&empty);
    Ok(PointCloud {
        points: verts
            .iter()
            .map(|v| Point3::new(v.xyz[0] as f32, v.xyz[1] as f32, v.xyz[2] as f32))
            .collect(),
        intensity: has_i.then(|| {
            verts
                .iter()
                .map(|v| v.intensity.unwrap_or(0.0) as f32)
                .collect()
        }),
        ring: has_r.then(|| {
            verts
                .iter()
                .map(|v| v.ring.unwrap_or(0.0).clamp(0.0, u16::MAX as f64) as u16)
                .collect()
        }),
    })
}

/// Reads a PLY file.
pub fn read_ply(path: &Path) -> Result<PointCloud, CloudError> {
    let bytes = std::fs::read(path).map_err(|e| CloudError::io(path, e))?;
    decode_ply(&bytes, path)
}

/// Encodes a cloud as PLY bytes, binary little-endian unless `ascii`.
pub fn encode_ply(cloud: &PointCloud, ascii: bool, path: &Path) -> Result<Vec<u8>, CloudError> {
    if !cloud.is_consistent() {
        return Err(CloudError::Unrepresentable {
            path: path.to_path_buf(),
            reason: "attribute lengths differ from the point count".into(),
        });
    }
    let mut ply = Ply::<DefaultElement>::new();
    ply.header.encoding = if ascii {
        Encoding::Ascii
    } else {
        Encoding::BinaryLittleEndian
    };
    let mut def = ElementDef::new("vertex".to_string());
    let float = || PropertyType::Scalar(ScalarType::Float);
    for n in ["x", "y", "z"] {
        def.properties.add(PropertyDef::new(n.to_string(), float()));
    }
    if cloud.intensity.is_some() {
        def.properties
            .add(PropertyDef::new("intensity".to_string(), float()));
    }
    if cloud.ring.is_some() {
        def.properties.add(PropertyDef::new(
            "ring".to_string(),
            PropertyType::Scalar(ScalarType::UShort),
        ));
    }
    ply.header.elements.add(def);
    let verts = cloud
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut e = DefaultElement::new();
            e.insert("x".into(), Property::Float(p.x));
            e.insert("y".into(), Property::Float(p.y));
            e.insert("z".into(), Property::Float(p.z));
            if let Some(v) = &cloud.intensity {
                e.insert("intensity".into(), Property::Float(v[i]));
            }
            if let Some(v) = &cloud.ring {
                e.insert("ring".into(), Property::UShort(v[i]));
            }
            e
        })
        .collect();
    ply.payload.insert("vertex".into(), verts);
    let mut out = Vec::new();
    Writer::new()
        .write_ply(&mut out, &mut ply)
        .map_err(|e| CloudError::Unrepresentable {
            path: path.to_path_buf(),
            reason: format!("PLY writer: {e}"),
        })?;
    Ok(out)
}

/// Writes a PLY file (binary little-endian unless `ascii`).
pub fn write_ply(path: &Path, cloud: &PointCloud, ascii: bool) -> Result<(), CloudError> {
    let bytes = encode_ply(cloud, ascii, path)?;
    std::fs::write(path, bytes).map_err(|e| CloudError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_binary_exact_and_ascii_close() {
        let c = PointCloud {
            points: vec![Point3::new(1.5, -2.25, 0.1), Point3::new(-80.0, 3.3, -1.7)],
            intensity: Some(vec![0.25, 17.0]),
            ring: Some(vec![0, 31]),
        };
        let p = Path::new("t.ply");
        let back = decode_ply(&encode_ply(&c, false, p).unwrap(), p).unwrap();
        assert_eq!(back, c);
        let back = decode_ply(&encode_ply(&c, true, p).unwrap(), p).unwrap();
        assert_eq!(back.ring, c.ring);
        for (a, b) in back.points.iter().zip(&c.points) {
            assert!((a - b).norm() < 1e-4);
        }
    }

    #[test]
    fn counts_beyond_the_body_are_refused_before_parsing() {
        let p = Path::new("c.ply");
        let head = "ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n\
                    property float y\nproperty float z\nend_header\n";
        let mut bytes = head.as_bytes().to_vec();
        bytes.extend([0u8; 24]);
        let e = decode_ply(&bytes, p).unwrap_err().to_string();
        assert!(e.contains("1000 records") && e.contains("24 bytes"), "{e}");
        let ascii = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n\
                     property float z\nend_header\n1 2 3\n";
        let e = decode_ply(ascii.as_bytes(), p).unwrap_err().to_string();
        assert!(e.contains("5 records") && e.contains("lines"), "{e}");
        let fits = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                    property float z\nend_header\n1 2 3\n";
        assert_eq!(decode_ply(fits.as_bytes(), p).unwrap().len(), 1);
    }

    #[test]
    fn double_coordinates_faces_and_bad_files() {
        let text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n\
                    property double z\nproperty uchar scalar_Intensity\nelement face 1\n\
                    property list uchar int vertex_indices\nend_header\n1 2 3 9\n4 5 6 10\n2 0 1\n";
        let c = decode_ply(text.as_bytes(), Path::new("d.ply")).unwrap();
        assert_eq!(c.points[1], Point3::new(4.0, 5.0, 6.0));
        assert_eq!(c.intensity, Some(vec![9.0, 10.0]));
        assert!(c.ring.is_none());
        let noz = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                   end_header\n1 2\n";
        let e = decode_ply(noz.as_bytes(), Path::new("/q/noz.ply")).unwrap_err();
        assert!(e.to_string().contains("/q/noz.ply") && e.to_string().contains("'z'"));
        assert!(decode_ply(b"", Path::new("e.ply")).is_err());
        assert!(decode_ply(b"ply\nformat nonsense\n", Path::new("g.ply")).is_err());
        let bin = encode_ply(
            &PointCloud::from_points(vec![Point3::new(1.0, 2.0, 3.0); 4]),
            false,
            Path::new("t.ply"),
        )
        .unwrap();
        assert!(decode_ply(&bin[..bin.len() - 3], Path::new("t.ply")).is_err());
    }
}
