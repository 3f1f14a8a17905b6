//! The points of a scan as bytes, for a transport that copies them (a robot on another host; iceoryx2 on one host
//! shares the `[LidarPoint]` slice itself and needs none of this).
//!
//! A payload is a 24-byte little-endian header, then the points in one of three encodings, optionally LZ4
//! compressed (the LZ4 block format with its uncompressed size first, as `lz4_flex::compress_prepend_size` and
//! Python's `lz4.block.compress(store_size=True)` write it):
//!
//! | bytes | field |
//! |---:|---|
//! | 0–3 | magic `MDLS` |
//! | 4–5 | codec version, 1 |
//! | 6 | encoding: 0 `f32` (x, y, z, intensity: 16 bytes a point, lossless), 1 `f16` (8 bytes; the step grows with the range: 3 cm at 32–64 m, 6 cm at 64–128 m), 2 `quantized` (x, y, z as `i16` steps of `step_m`, intensity `f16`: 8 bytes, a uniform step) |
//! | 7 | compression: 0 none, 1 LZ4 |
//! | 8–11 | points, `u32` |
//! | 12–15 | `step_m`, `f32` (quantized only; 0 otherwise) |
//! | 16–19 | body bytes after the header, `u32` |
//! | 20–23 | reserved, 0 |
//!
//! The decoder trusts nothing: every length is checked against the bytes there and against the caller's bound on
//! points before anything is allocated, and each failure is its own [`CodecError`].

use crate::LidarPoint;

/// The first four bytes of a payload.
pub const SCAN_CODEC_MAGIC: [u8; 4] = *b"MDLS";
/// The codec version this build writes and reads.
pub const SCAN_CODEC_VERSION: u16 = 1;
/// Bytes of the header.
pub const SCAN_CODEC_HEADER_LEN: usize = 24;

/// How the points are written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PointEncoding {
    /// x, y, z, intensity as `f32`: 16 bytes a point, lossless.
    F32,
    /// x, y, z, intensity as IEEE half floats: 8 bytes a point, the step growing with the range.
    F16,
    /// x, y, z as `i16` multiples of `step_m` (at least the step that keeps the farthest coordinate in range),
    /// intensity as a half float: 8 bytes a point, a uniform step.
    Quantized {
        /// The step, metres (for example 0.005: ±163 m in range).
        step_m: f32,
    },
}

impl PointEncoding {
    fn code(self) -> u8 {
        match self {
            PointEncoding::F32 => 0,
            PointEncoding::F16 => 1,
            PointEncoding::Quantized { .. } => 2,
        }
    }

    /// Bytes a point takes before compression.
    pub fn point_bytes(self) -> usize {
        match self {
            PointEncoding::F32 => 16,
            PointEncoding::F16 | PointEncoding::Quantized { .. } => 8,
        }
    }
}

/// Why a payload cannot be written or read.
#[derive(Debug, Clone, PartialEq)]
pub enum CodecError {
    /// Fewer bytes than the header, or than the header says follow.
    Truncated {
        /// Bytes needed.
        need: usize,
        /// Bytes there.
        got: usize,
    },
    /// Bytes after the body.
    TrailingBytes(usize),
    /// The first four bytes are not [`SCAN_CODEC_MAGIC`].
    BadMagic([u8; 4]),
    /// Another codec version.
    UnsupportedVersion(u16),
    /// An encoding byte this version does not know.
    UnknownEncoding(u8),
    /// A compression byte this version does not know.
    UnknownCompression(u8),
    /// More points than the caller accepts.
    TooManyPoints {
        /// Points in the payload.
        got: u64,
        /// The caller's bound.
        max: usize,
    },
    /// A quantisation step that is not a finite number > 0.
    BadStep(f32),
    /// A point with a coordinate that is not finite, which the quantized encoding cannot hold.
    NonFinite(usize),
    /// The LZ4 body does not decompress, or not to the size the points need.
    Decompress(String),
    /// More points than a `u32` counts, or a body longer than a `u32`.
    TooLarge(usize),
}

impl core::fmt::Display for CodecError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            CodecError::Truncated { need, got } => {
                write!(f, "scan payload truncated: {got} bytes, {need} needed")
            }
            CodecError::TrailingBytes(n) => write!(f, "scan payload has {n} bytes after its body"),
            CodecError::BadMagic(m) => write!(f, "not a scan payload (magic {m:02x?})"),
            CodecError::UnsupportedVersion(v) => write!(
                f,
                "scan payload codec version {v}, this build reads {SCAN_CODEC_VERSION}"
            ),
            CodecError::UnknownEncoding(e) => write!(f, "unknown point encoding {e}"),
            CodecError::UnknownCompression(c) => write!(f, "unknown compression {c}"),
            CodecError::TooManyPoints { got, max } => {
                write!(f, "scan payload has {got} points, at most {max} accepted")
            }
            CodecError::BadStep(s) => write!(f, "quantisation step {s} is not a finite number > 0"),
            CodecError::NonFinite(i) => {
                write!(f, "point {i} has a coordinate that is not finite")
            }
            CodecError::Decompress(why) => write!(f, "LZ4 body: {why}"),
            CodecError::TooLarge(n) => write!(f, "{n} does not fit the payload's u32 fields"),
        }
    }
}

impl std::error::Error for CodecError {}

/// The step that keeps every coordinate of `points` within `i16` at `step_m` or coarser.
fn fitting_step(points: &[LidarPoint], step_m: f32) -> Result<f32, CodecError> {
    if !(step_m.is_finite() && step_m > 0.0) {
        return Err(CodecError::BadStep(step_m));
    }
    let mut far = 0.0f32;
    for (i, p) in points.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(CodecError::NonFinite(i));
        }
        far = far.max(p.x.abs()).max(p.y.abs()).max(p.z.abs());
    }
    // One step of margin, so that rounding never passes i16::MAX.
    Ok(step_m.max(far / (f32::from(i16::MAX) - 1.0)))
}

fn quantize(v: f32, step: f32) -> i16 {
    // In range by `fitting_step`; the cast saturates in any case.
    (v / step).round() as i16
}

/// Writes `points` as a payload.
pub fn encode_points(
    points: &[LidarPoint],
    encoding: PointEncoding,
    lz4: bool,
) -> Result<Vec<u8>, CodecError> {
    let n = u32::try_from(points.len()).map_err(|_| CodecError::TooLarge(points.len()))?;
    let (encoding, step) = match encoding {
        PointEncoding::Quantized { step_m } => {
            let step = fitting_step(points, step_m)?;
            (PointEncoding::Quantized { step_m: step }, step)
        }
        e => (e, 0.0),
    };
    let mut raw = Vec::with_capacity(points.len() * encoding.point_bytes());
    for p in points {
        match encoding {
            PointEncoding::F32 => {
                for v in [p.x, p.y, p.z, p.intensity] {
                    raw.extend_from_slice(&v.to_le_bytes());
                }
            }
            PointEncoding::F16 => {
                for v in [p.x, p.y, p.z, p.intensity] {
                    raw.extend_from_slice(&half::f16::from_f32(v).to_le_bytes());
                }
            }
            PointEncoding::Quantized { .. } => {
                for v in [p.x, p.y, p.z] {
                    raw.extend_from_slice(&quantize(v, step).to_le_bytes());
                }
                raw.extend_from_slice(&half::f16::from_f32(p.intensity).to_le_bytes());
            }
        }
    }
    let body = if lz4 {
        lz4_flex::compress_prepend_size(&raw)
    } else {
        raw
    };
    let body_len = u32::try_from(body.len()).map_err(|_| CodecError::TooLarge(body.len()))?;
    let mut out = Vec::with_capacity(SCAN_CODEC_HEADER_LEN + body.len());
    out.extend_from_slice(&SCAN_CODEC_MAGIC);
    out.extend_from_slice(&SCAN_CODEC_VERSION.to_le_bytes());
    out.push(encoding.code());
    out.push(u8::from(lz4));
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&step.to_le_bytes());
    out.extend_from_slice(&body_len.to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    out.extend_from_slice(&body);
    Ok(out)
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Reads a payload of at most `max_points` points.
pub fn decode_points(bytes: &[u8], max_points: usize) -> Result<Vec<LidarPoint>, CodecError> {
    if bytes.len() < SCAN_CODEC_HEADER_LEN {
        return Err(CodecError::Truncated {
            need: SCAN_CODEC_HEADER_LEN,
            got: bytes.len(),
        });
    }
    let magic = [bytes[0], bytes[1], bytes[2], bytes[3]];
    if magic != SCAN_CODEC_MAGIC {
        return Err(CodecError::BadMagic(magic));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != SCAN_CODEC_VERSION {
        return Err(CodecError::UnsupportedVersion(version));
    }
    let step = f32::from_le_bytes([bytes[12], bytes[13], bytes[14], bytes[15]]);
    let encoding = match bytes[6] {
        0 => PointEncoding::F32,
        1 => PointEncoding::F16,
        2 if step.is_finite() && step > 0.0 => PointEncoding::Quantized { step_m: step },
        2 => return Err(CodecError::BadStep(step)),
        e => return Err(CodecError::UnknownEncoding(e)),
    };
    let lz4 = match bytes[7] {
        0 => false,
        1 => true,
        c => return Err(CodecError::UnknownCompression(c)),
    };
    let n = u32_at(bytes, 8) as usize;
    if n > max_points {
        return Err(CodecError::TooManyPoints {
            got: n as u64,
            max: max_points,
        });
    }
    let body_len = u32_at(bytes, 16) as usize;
    let need = SCAN_CODEC_HEADER_LEN + body_len;
    if bytes.len() < need {
        return Err(CodecError::Truncated {
            need,
            got: bytes.len(),
        });
    }
    if bytes.len() > need {
        return Err(CodecError::TrailingBytes(bytes.len() - need));
    }
    let body = &bytes[SCAN_CODEC_HEADER_LEN..];
    let raw_len = n * encoding.point_bytes();
    let decompressed;
    let raw = if lz4 {
        // The size the body claims must be the size the points need, before anything is allocated.
        let claimed = (body.len() >= 4).then(|| u32_at(body, 0) as usize);
        if claimed != Some(raw_len) {
            return Err(CodecError::Decompress(format!(
                "it claims {claimed:?} bytes, {raw_len} needed for {n} points"
            )));
        }
        decompressed = lz4_flex::decompress_size_prepended(body)
            .map_err(|e| CodecError::Decompress(e.to_string()))?;
        if decompressed.len() != raw_len {
            return Err(CodecError::Decompress(format!(
                "{} bytes, {raw_len} needed",
                decompressed.len()
            )));
        }
        &decompressed[..]
    } else if body.len() != raw_len {
        return Err(CodecError::Truncated {
            need: SCAN_CODEC_HEADER_LEN + raw_len,
            got: bytes.len(),
        });
    } else {
        body
    };
    let f32_at = |c: &[u8], k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
    let f16_at = |c: &[u8], k: usize| half::f16::from_le_bytes([c[k], c[k + 1]]).to_f32();
    let i16_at = |c: &[u8], k: usize| f32::from(i16::from_le_bytes([c[k], c[k + 1]])) * step;
    let points = raw
        .chunks_exact(encoding.point_bytes())
        .map(|c| match encoding {
            PointEncoding::F32 => LidarPoint {
                x: f32_at(c, 0),
                y: f32_at(c, 4),
                z: f32_at(c, 8),
                intensity: f32_at(c, 12),
            },
            PointEncoding::F16 => LidarPoint {
                x: f16_at(c, 0),
                y: f16_at(c, 2),
                z: f16_at(c, 4),
                intensity: f16_at(c, 6),
            },
            PointEncoding::Quantized { .. } => LidarPoint {
                x: i16_at(c, 0),
                y: i16_at(c, 2),
                z: i16_at(c, 4),
                intensity: f16_at(c, 6),
            },
        })
        .collect();
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ring of points out to `far` metres, with intensities 0–255.
    fn scan(n: usize, far: f32) -> Vec<LidarPoint> {
        (0..n)
            .map(|i| {
                let a = i as f32 * 0.013;
                let r = 1.0 + (far - 1.0) * ((i * 7919) % n) as f32 / n as f32;
                LidarPoint {
                    x: r * a.cos(),
                    y: r * a.sin(),
                    z: -1.7 + 0.3 * (a * 3.0).sin(),
                    intensity: (i % 256) as f32,
                }
            })
            .collect()
    }

    fn max_error(a: &[LidarPoint], b: &[LidarPoint]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(p, q)| {
                (p.x - q.x)
                    .abs()
                    .max((p.y - q.y).abs())
                    .max((p.z - q.z).abs())
            })
            .fold(0.0, f32::max)
    }

    #[test]
    fn each_encoding_round_trips_within_its_step() {
        let pts = scan(5000, 120.0);
        for lz4 in [false, true] {
            let f32s = decode_points(&encode_points(&pts, PointEncoding::F32, lz4).unwrap(), 5000);
            assert_eq!(f32s.unwrap(), pts, "f32 is lossless");
            let q = encode_points(&pts, PointEncoding::Quantized { step_m: 0.005 }, lz4).unwrap();
            let back = decode_points(&q, 5000).unwrap();
            // 120 m in i16 steps: the step is 120 / 32766 = 3.7 mm, finer than asked; half a step of error.
            assert!(
                max_error(&pts, &back) <= 0.0025 + 1e-4,
                "{}",
                max_error(&pts, &back)
            );
            assert!(
                back.iter()
                    .zip(&pts)
                    .all(|(a, b)| a.intensity == b.intensity)
            );
            let h = decode_points(&encode_points(&pts, PointEncoding::F16, lz4).unwrap(), 5000)
                .unwrap();
            // Half floats at 64–128 m: a step of 1/16 m, half of it the error.
            assert!(max_error(&pts, &h) <= 0.0313, "{}", max_error(&pts, &h));
        }
        // Far points coarsen the step instead of wrapping: 400 m at 5 mm would not fit an i16.
        let far = scan(100, 400.0);
        let q = encode_points(&far, PointEncoding::Quantized { step_m: 0.005 }, false).unwrap();
        let step = f32::from_le_bytes([q[12], q[13], q[14], q[15]]);
        let farthest = far
            .iter()
            .map(|p| p.x.abs().max(p.y.abs()).max(p.z.abs()))
            .fold(0.0, f32::max);
        assert!(
            farthest > 300.0 && step > 0.005,
            "{farthest} m, step {step}"
        );
        // The coarsest step that fits, with its one step of margin.
        assert!(
            (step - farthest / 32766.0).abs() < 1e-6,
            "{farthest} m, step {step}"
        );
        assert!(max_error(&far, &decode_points(&q, 100).unwrap()) <= step / 2.0 + 1e-3);
    }

    #[test]
    fn sizes_are_the_header_and_the_points() {
        let pts = scan(1000, 50.0);
        let raw = encode_points(&pts, PointEncoding::F32, false).unwrap();
        assert_eq!(raw.len(), SCAN_CODEC_HEADER_LEN + 16_000);
        let q = encode_points(&pts, PointEncoding::Quantized { step_m: 0.01 }, false).unwrap();
        assert_eq!(q.len(), SCAN_CODEC_HEADER_LEN + 8_000);
        assert_eq!(
            decode_points(&encode_points(&[], PointEncoding::F16, true).unwrap(), 0).unwrap(),
            vec![]
        );
    }

    #[test]
    fn bad_payloads_get_their_own_errors() {
        let pts = scan(100, 30.0);
        let good = encode_points(&pts, PointEncoding::Quantized { step_m: 0.01 }, true).unwrap();
        assert_eq!(
            decode_points(&good[..10], 100),
            Err(CodecError::Truncated { need: 24, got: 10 })
        );
        let cut = &good[..good.len() - 1];
        assert!(matches!(
            decode_points(cut, 100),
            Err(CodecError::Truncated { .. })
        ));
        let mut longer = good.clone();
        longer.push(0);
        assert_eq!(
            decode_points(&longer, 100),
            Err(CodecError::TrailingBytes(1))
        );
        let mut m = good.clone();
        m[0] = b'X';
        assert!(matches!(
            decode_points(&m, 100),
            Err(CodecError::BadMagic(_))
        ));
        let mut v = good.clone();
        v[4] = 9;
        assert_eq!(
            decode_points(&v, 100),
            Err(CodecError::UnsupportedVersion(9))
        );
        let mut e = good.clone();
        e[6] = 7;
        assert_eq!(decode_points(&e, 100), Err(CodecError::UnknownEncoding(7)));
        let mut c = good.clone();
        c[7] = 3;
        assert_eq!(
            decode_points(&c, 100),
            Err(CodecError::UnknownCompression(3))
        );
        assert_eq!(
            decode_points(&good, 99),
            Err(CodecError::TooManyPoints { got: 100, max: 99 })
        );
        let mut s = good.clone();
        s[12..16].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            decode_points(&s, 100),
            Err(CodecError::BadStep(_))
        ));
        // A count that the LZ4 body does not hold: refused before decompressing.
        let mut n = good.clone();
        n[8..12].copy_from_slice(&90u32.to_le_bytes());
        assert!(matches!(
            decode_points(&n, 100),
            Err(CodecError::Decompress(_))
        ));
        // Garbage where the LZ4 body should be, with the right claimed size.
        let mut g = good.clone();
        for b in &mut g[SCAN_CODEC_HEADER_LEN + 4..] {
            *b = 0xff;
        }
        assert!(matches!(
            decode_points(&g, 100),
            Err(CodecError::Decompress(_))
        ));
        let mut nan = pts.clone();
        nan[3].y = f32::NAN;
        assert_eq!(
            encode_points(&nan, PointEncoding::Quantized { step_m: 0.01 }, false),
            Err(CodecError::NonFinite(3))
        );
        assert_eq!(
            encode_points(&pts, PointEncoding::Quantized { step_m: 0.0 }, false),
            Err(CodecError::BadStep(0.0))
        );
    }

    #[test]
    fn every_truncation_and_byte_flip_of_a_payload_is_an_error_or_a_bounded_scan() {
        let pts = scan(64, 20.0);
        for (encoding, lz4) in [
            (PointEncoding::F32, false),
            (PointEncoding::F16, true),
            (PointEncoding::Quantized { step_m: 0.01 }, true),
        ] {
            let good = encode_points(&pts, encoding, lz4).unwrap();
            for cut in 0..good.len() {
                assert!(decode_points(&good[..cut], 64).is_err(), "cut at {cut}");
            }
            for i in 0..good.len() {
                for bit in 0..8 {
                    let mut b = good.clone();
                    b[i] ^= 1 << bit;
                    if let Ok(p) = decode_points(&b, 64) {
                        assert!(p.len() <= 64);
                    }
                }
            }
        }
    }
}
