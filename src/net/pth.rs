//! Reading PyTorch `.pth` checkpoints (the official MinkUNeXt / MCL-DLF weights) into candle tensors.
//!
//! Only the zip serialization that `torch.save` writes by default since torch 1.6 is readable (the archive is
//! indexed here, the pickle is parsed by `candle_core::pickle`); the legacy non-zip format is recognised from its
//! magic number and rejected with a message that says how to re-save the file. A state_dict stored inside a dict (`model_state_dict`, `state_dict`,
//! `model`, as training scripts do) is found automatically, and a DataParallel `module.` prefix is stripped.
//!
//! Floating-point tensors come back as f32 (f16, bf16 and f64 are converted). Integer tensors keep their dtype:
//! BatchNorm's `num_batches_tracked` stays an i64 scalar, so an official MinkUNeXt checkpoint reads as all of its
//! 171 entries; callers that only want parameters drop the `*.num_batches_tracked` keys themselves.
//!
//! This module reads files and hands back named tensors; it knows nothing of the network's architecture (checking
//! names and shapes against a configuration is the importer's job) and never writes anything.

use super::NetError;
use candle_core::pickle::{self, Object};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::io::Read;
use std::ops::Range;
use std::path::Path;

/// The keys under which a state_dict is looked for when the top level of the checkpoint holds no tensors,
/// in the order tried.
pub const NESTED_STATE_DICT_KEYS: [&str; 3] = ["model_state_dict", "state_dict", "model"];

/// The prefix `torch.nn.DataParallel` adds to every key; removed on reading.
pub const DATA_PARALLEL_PREFIX: &str = "module.";

/// A checkpoint's state_dict and where in the file it was found.
#[derive(Debug, Clone)]
pub struct PthCheckpoint {
    /// `None` when the state_dict is the file's top-level object, otherwise the key of the dict entry holding it.
    pub nested_key: Option<String>,
    /// Whether a `module.` prefix was stripped from the keys.
    pub stripped_prefix: bool,
    /// The tensors, sorted by key (floating point as f32, integers unchanged).
    pub tensors: Vec<(String, Tensor)>,
}

/// Reads the state_dict of a zip-format `.pth` file: `(key, tensor)` pairs sorted by key, floating-point tensors as
/// f32, integer tensors (`num_batches_tracked`) kept as i64. See the module documentation for what is accepted.
///
/// Errors: [`NetError::Io`] when the file cannot be opened or read; [`NetError::BadWeights`] when the path is not a
/// regular file, is a legacy non-zip or otherwise not a PyTorch checkpoint, holds no tensors at the top level or
/// under any of [`NESTED_STATE_DICT_KEYS`], or a tensor cannot be decoded.
pub fn read_pth_state_dict(path: &Path) -> Result<Vec<(String, Tensor)>, NetError> {
    Ok(read_pth_checkpoint(path)?.tensors)
}

/// Like [`read_pth_state_dict`], but also says where the state_dict was found (for provenance metadata).
pub fn read_pth_checkpoint(path: &Path) -> Result<PthCheckpoint, NetError> {
    check_container(path)?;
    let bytes = std::fs::read(path).map_err(|source| NetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let entries =
        zip_entries(&bytes).map_err(|e| bad(path, format!("malformed zip archive: {e}")))?;
    let (pkl_name, pkl) = entries
        .iter()
        .filter(|(name, _)| name.ends_with("data.pkl"))
        .min_by_key(|(name, _)| name.len())
        .ok_or_else(|| {
            bad(
                path,
                "zip archive without a data.pkl: not a torch.save checkpoint",
            )
        })?;
    let dir = pkl_name
        .strip_suffix(".pkl")
        .unwrap_or(pkl_name)
        .to_string();
    let root = pkl_name.strip_suffix("data.pkl").unwrap_or("");
    if let Some(order) = entries.get(&format!("{root}byteorder"))
        && bytes[order.clone()].trim_ascii() != b"little"
    {
        return Err(bad(
            path,
            "big-endian checkpoint; only little-endian storages are supported",
        ));
    }
    check_pickle_lengths(&bytes[pkl.clone()])
        .map_err(|e| bad(path, format!("cannot parse {pkl_name}: {e}")))?;
    // candle's unpickler indexes vectors directly in a few places, so a malformed pickle could panic there:
    // contain that as an error about this file.
    let parsed = std::panic::catch_unwind(|| {
        let mut stack = pickle::Stack::empty();
        let mut reader = &bytes[pkl.clone()];
        stack.read_loop(&mut reader)?;
        stack.finalize()
    });
    let top = match parsed {
        Ok(Ok(top)) => top,
        Ok(Err(e)) => return Err(bad(path, format!("cannot parse {pkl_name}: {e}"))),
        Err(_) => return Err(bad(path, format!("malformed pickle in {pkl_name}"))),
    };
    let (nested_key, dict) = locate_state_dict(path, top)?;

    let mut tensors = Vec::with_capacity(dict.len());
    for (name, value) in dict {
        let Object::Unicode(key) = &name else {
            continue;
        };
        let key = key.clone();
        let info = match tensor_info(name, value, &dir) {
            Ok(Some(info)) => info,
            Ok(None) => continue, // not a tensor (e.g. a nested `_metadata` dict)
            Err(e) => return Err(bad(path, format!("entry {key:?}: {e}"))),
        };
        let tensor = decode_tensor(&bytes, &entries, &info)
            .map_err(|e| bad(path, format!("tensor {key:?}: {e}")))?;
        let tensor = match tensor.dtype() {
            DType::F16 | DType::BF16 | DType::F64 => tensor.to_dtype(DType::F32)?,
            _ => tensor,
        };
        tensors.push((key, tensor));
    }
    if tensors.is_empty() {
        return Err(bad(path, "the state_dict holds no tensors"));
    }
    let stripped_prefix = tensors
        .iter()
        .any(|(k, _)| k.starts_with(DATA_PARALLEL_PREFIX));
    for (key, _) in tensors.iter_mut() {
        if let Some(rest) = key.strip_prefix(DATA_PARALLEL_PREFIX) {
            *key = rest.to_string();
        }
    }
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    if let Some(w) = tensors.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(bad(
            path,
            format!(
                "key {:?} occurs twice (with and without the {DATA_PARALLEL_PREFIX:?} prefix)",
                w[0].0
            ),
        ));
    }
    Ok(PthCheckpoint {
        nested_key,
        stripped_prefix,
        tensors,
    })
}

/// Walks the opcodes that candle's unpickler knows and checks every length-prefixed string against the bytes
/// left: candle allocates a `BINUNICODE` string's announced length (up to 4 GiB) before reading it. Stops at
/// `STOP` or at an opcode candle does not know (candle then reports it).
fn check_pickle_lengths(pkl: &[u8]) -> Result<(), String> {
    let mut i = 0;
    while let Some(&op) = pkl.get(i) {
        let arg = match op {
            b'X' => {
                let len = pkl
                    .get(i + 1..i + 5)
                    .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
                    .ok_or("truncated string length")?;
                if len > pkl.len() - (i + 5) {
                    return Err(format!(
                        "string of {len} bytes at byte {i} runs past the end of the pickle"
                    ));
                }
                4 + len
            }
            0x8a => 1 + *pkl.get(i + 1).ok_or("truncated long")? as usize,
            b'c' => {
                // Two newline-terminated names.
                let lines = pkl[i + 1..]
                    .iter()
                    .enumerate()
                    .filter(|&(_, &b)| b == b'\n');
                lines
                    .map(|(k, _)| k + 1)
                    .nth(1)
                    .ok_or("unterminated global name")?
            }
            0x80 | b'q' | b'K' | b'h' => 1,
            b'M' => 2,
            b'r' | b'J' | b'j' => 4,
            b'G' => 8,
            b'.' => return Ok(()),
            b')' | b'R' | b'(' | b't' | b'Q' | 0x85 | 0x86 | 0x87 | 0x88 | 0x89 | b'N' | b's'
            | b'u' | b'}' | b'd' | b'b' | 0x81 | b']' | b'a' | b'e' => 0,
            _ => return Ok(()),
        };
        i += 1 + arg;
    }
    Ok(())
}

/// A pickled dict's `(key, value)` items.
type PickleItems = Vec<(Object, Object)>;

/// [`Object::into_tensor_info`] with its panics (direct `Vec::remove` on malformed argument tuples) turned into
/// errors.
fn tensor_info(
    name: Object,
    value: Object,
    dir: &str,
) -> Result<Option<pickle::TensorInfo>, String> {
    match std::panic::catch_unwind(move || value.into_tensor_info(name, Path::new(dir))) {
        Ok(Ok(info)) => Ok(info),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err("malformed tensor record".to_string()),
    }
}

/// Whether a pickled value is a tensor that [`Object::into_tensor_info`] understands.
fn is_tensor(name: &Object, value: &Object) -> bool {
    matches!(tensor_info(name.clone(), value.clone(), ""), Ok(Some(_)))
}

/// Finds the state_dict in the unpickled top-level object: the object itself when it is a dict holding tensors,
/// otherwise the first of [`NESTED_STATE_DICT_KEYS`] whose value is such a dict.
fn locate_state_dict(path: &Path, top: Object) -> Result<(Option<String>, PickleItems), NetError> {
    let Object::Dict(items) = top else {
        return Err(bad(
            path,
            "the checkpoint's top-level object is not a dict (a whole pickled nn.Module or TorchScript file?); \
             save `model.state_dict()` instead",
        ));
    };
    if items.iter().any(|(k, v)| is_tensor(k, v)) {
        return Ok((None, items));
    }
    for key in NESTED_STATE_DICT_KEYS {
        let found = items
            .iter()
            .find(|(k, _)| matches!(k, Object::Unicode(s) if s == key));
        if let Some((_, Object::Dict(inner))) = found
            && inner.iter().any(|(k, v)| is_tensor(k, v))
        {
            return Ok((Some(key.to_string()), inner.clone()));
        }
    }
    let keys: Vec<String> = items
        .iter()
        .map(|(k, _)| match k {
            Object::Unicode(s) => s.clone(),
            other => format!("{other:?}"),
        })
        .collect();
    Err(bad(
        path,
        format!(
            "no tensors found, neither as a state_dict at the top level nor under any of the keys {} \
             (top-level keys: {})",
            NESTED_STATE_DICT_KEYS.join(", "),
            keys.join(", ")
        ),
    ))
}

/// Builds the tensor described by `info` from its storage entry (contiguous or Fortran-ordered layouts only).
fn decode_tensor(
    bytes: &[u8],
    entries: &HashMap<String, Range<usize>>,
    info: &pickle::TensorInfo,
) -> Result<Tensor, String> {
    let range = entries
        .get(&info.path)
        .ok_or_else(|| format!("storage {:?} is missing from the archive", info.path))?;
    let storage = &bytes[range.clone()];
    let layout = &info.layout;
    let fortran = layout.is_fortran_contiguous() && !layout.is_contiguous();
    if !layout.is_contiguous() && !fortran {
        return Err("non-contiguous tensor; save it with .contiguous()".into());
    }
    let start = layout.start_offset();
    let len = layout
        .dims()
        .iter()
        .try_fold(info.dtype.size_in_bytes(), |n, &d| n.checked_mul(d))
        .ok_or("tensor size overflows")?;
    let end = start.checked_add(len).ok_or("tensor size overflows")?;
    let data = storage.get(start..end).ok_or_else(|| {
        format!(
            "storage {:?} is truncated ({} bytes, need {end})",
            info.path,
            storage.len()
        )
    })?;
    let dims = layout.dims();
    if fortran && dims.len() > 1 {
        let reversed: Vec<usize> = dims.iter().rev().copied().collect();
        let t = Tensor::from_raw_buffer(data, info.dtype, &reversed, &Device::Cpu)
            .map_err(|e| e.to_string())?;
        let order: Vec<usize> = (0..dims.len()).rev().collect();
        t.permute(order)
            .and_then(|t| t.contiguous())
            .map_err(|e| e.to_string())
    } else {
        Tensor::from_raw_buffer(data, info.dtype, dims, &Device::Cpu).map_err(|e| e.to_string())
    }
}

/// The stored (uncompressed) entries of a zip archive, name → byte range of the entry's data.
///
/// Written here rather than taken from the `zip` crate that candle uses: zip 9.x mis-locates the central directory
/// of torch archives whose root folder name is 21 characters long (the zip64 trailer torch writes is then exactly as
/// long as the first central-directory entry, and the crate's "central directory abuts the end record" guess lands
/// on the second entry).
fn zip_entries(bytes: &[u8]) -> Result<HashMap<String, Range<usize>>, String> {
    // Offsets come from the file (up to u64::MAX): every range is computed with checked arithmetic.
    let at = |o: usize, n: usize| {
        o.checked_add(n)
            .and_then(|end| bytes.get(o..end))
            .ok_or_else(|| format!("truncated at byte {o}"))
    };
    let u16_at = |o: usize| -> Result<usize, String> {
        at(o, 2).map(|b| u16::from_le_bytes([b[0], b[1]]) as usize)
    };
    let u32_at = |o: usize| -> Result<u64, String> {
        at(o, 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as u64)
    };
    let u64_at = |o: usize| -> Result<u64, String> {
        at(o, 8)
            .and_then(|b| b.try_into().map_err(|_| format!("truncated at byte {o}")))
            .map(u64::from_le_bytes)
    };
    let sig_at = |o: usize, sig: &[u8; 4]| at(o, 4).ok() == Some(&sig[..]);
    let to_usize = |v: u64| usize::try_from(v).map_err(|_| format!("offset {v} too large"));

    // End of central directory: the last signature whose comment ends exactly at the end of the file.
    const EOCD_LEN: usize = 22;
    let lowest = bytes.len().saturating_sub(EOCD_LEN + u16::MAX as usize);
    let eocd = (lowest..=bytes.len().saturating_sub(EOCD_LEN))
        .rev()
        .find(|&o| {
            sig_at(o, b"PK\x05\x06")
                && u16_at(o + 20).is_ok_and(|c| o + EOCD_LEN + c == bytes.len())
        })
        .ok_or("no end-of-central-directory record")?;
    let (mut count, mut cd_offset) = (u16_at(eocd + 10)? as u64, u32_at(eocd + 16)?);
    // The zip64 locator sits just before it when present (torch always writes one).
    if eocd >= 20 && sig_at(eocd - 20, b"PK\x06\x07") {
        let record = to_usize(u64_at(eocd - 20 + 8)?)?;
        if !sig_at(record, b"PK\x06\x06") {
            return Err("zip64 locator points at no zip64 end record".into());
        }
        count = u64_at(record + 32)?;
        cd_offset = u64_at(record + 48)?;
    }

    let mut entries = HashMap::new();
    let mut o = to_usize(cd_offset)?;
    for _ in 0..count {
        if !sig_at(o, b"PK\x01\x02") {
            return Err(format!("bad central-directory header at byte {o}"));
        }
        let method = u16_at(o + 10)?;
        let (mut size, mut local) = (u32_at(o + 20)?, u32_at(o + 42)?);
        let uncompressed = u32_at(o + 24)?;
        let (name_len, extra_len, comment_len) =
            (u16_at(o + 28)?, u16_at(o + 30)?, u16_at(o + 32)?);
        let name_bytes = bytes
            .get(o + 46..o + 46 + name_len)
            .ok_or("truncated entry name")?;
        let name = String::from_utf8_lossy(name_bytes).into_owned();
        // zip64 extended information: the 8-byte values of the fields set to 0xFFFFFFFF, in this order.
        let mut e = o + 46 + name_len;
        let extra_end = e + extra_len;
        while e + 4 <= extra_end {
            let (id, len) = (u16_at(e)?, u16_at(e + 2)?);
            if id == 1 {
                let mut f = e + 4;
                if uncompressed == u32::MAX as u64 {
                    f += 8;
                }
                if size == u32::MAX as u64 {
                    size = u64_at(f)?;
                    f += 8;
                }
                if local == u32::MAX as u64 {
                    local = u64_at(f)?;
                }
            }
            e += 4 + len;
        }
        if method != 0 {
            return Err(format!(
                "entry {name:?} is compressed (method {method}); torch.save stores entries"
            ));
        }
        let local = to_usize(local)?;
        if !sig_at(local, b"PK\x03\x04") {
            return Err(format!("entry {name:?}: bad local header at byte {local}"));
        }
        let data = local + 30 + u16_at(local + 26)? + u16_at(local + 28)?;
        let end = data.saturating_add(to_usize(size)?);
        if end > bytes.len() {
            return Err(format!("entry {name:?} runs past the end of the file"));
        }
        entries.insert(name, data..end);
        o += 46 + name_len + extra_len + comment_len;
    }
    Ok(entries)
}

/// What the first bytes of a file say it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Container {
    Zip,
    LegacyTorch,
    BarePickle,
    Safetensors,
    Unknown,
}

/// The pickle that the legacy `torch.save` writes first: protocol 2, then the magic number 0x1950a86a20f9469cfc6c
/// as a 10-byte little-endian LONG1.
const LEGACY_MAGIC: [u8; 14] = [
    0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19,
];

fn classify(head: &[u8]) -> Container {
    if head.starts_with(b"PK\x03\x04") {
        Container::Zip
    } else if head.starts_with(&LEGACY_MAGIC) {
        Container::LegacyTorch
    } else if head.first() == Some(&0x80) {
        Container::BarePickle
    } else if head.len() > 8 && head[8] == b'{' {
        Container::Safetensors
    } else {
        Container::Unknown
    }
}

/// Checks that `path` is a regular file in the zip format, with specific errors for everything else.
fn check_container(path: &Path) -> Result<(), NetError> {
    let io = |source| NetError::Io {
        path: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Err(bad(
            path,
            "not a regular file (a .pth checkpoint was expected)",
        ));
    }
    let mut head = Vec::with_capacity(16);
    std::fs::File::open(path)
        .map_err(io)?
        .take(16)
        .read_to_end(&mut head)
        .map_err(io)?;
    match classify(&head) {
        Container::Zip => Ok(()),
        Container::LegacyTorch => Err(bad(
            path,
            "legacy (non-zip) PyTorch serialization, which cannot be read; re-save it in the zip format with \
             a current torch: `torch.save(torch.load(\"old.pth\", map_location=\"cpu\"), \"new.pth\")`",
        )),
        Container::BarePickle => Err(bad(
            path,
            "a bare Python pickle, not a torch.save checkpoint (expected a zip archive)",
        )),
        Container::Safetensors => Err(bad(
            path,
            "looks like a safetensors file, not a .pth checkpoint; load it as safetensors",
        )),
        Container::Unknown if head.is_empty() => {
            Err(bad(path, "empty file, not a .pth checkpoint"))
        }
        Container::Unknown => Err(bad(
            path,
            "not a PyTorch checkpoint (no zip header; expected a file written by torch.save)",
        )),
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> NetError {
    NetError::BadWeights {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &tempfile::TempDir, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn reason(e: NetError) -> String {
        match e {
            NetError::BadWeights { reason, .. } => reason,
            other => panic!("expected BadWeights, got {other:?}"),
        }
    }

    /// A minimal stored (uncompressed) zip archive without zip64 records, as a test vehicle.
    fn stored_zip(files: &[(&str, &[u8])]) -> Vec<u8> {
        let (mut out, mut central) = (Vec::new(), Vec::new());
        for (name, data) in files {
            let offset = out.len() as u32;
            let (n, len) = (name.len() as u16, data.len() as u32);
            out.extend_from_slice(b"PK\x03\x04");
            out.extend_from_slice(&[20, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
            out.extend_from_slice(&len.to_le_bytes());
            out.extend_from_slice(&len.to_le_bytes());
            out.extend_from_slice(&n.to_le_bytes());
            out.extend_from_slice(&0u16.to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(data);
            central.extend_from_slice(b"PK\x01\x02");
            central.extend_from_slice(&[20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
            central.extend_from_slice(&len.to_le_bytes());
            central.extend_from_slice(&len.to_le_bytes());
            central.extend_from_slice(&n.to_le_bytes());
            central.extend_from_slice(&[0; 12]);
            central.extend_from_slice(&offset.to_le_bytes());
            central.extend_from_slice(name.as_bytes());
        }
        let cd_offset = out.len() as u32;
        out.extend_from_slice(&central);
        out.extend_from_slice(b"PK\x05\x06\0\0\0\0");
        let count = files.len() as u16;
        out.extend_from_slice(&count.to_le_bytes());
        out.extend_from_slice(&count.to_le_bytes());
        out.extend_from_slice(&(central.len() as u32).to_le_bytes());
        out.extend_from_slice(&cd_offset.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out
    }

    #[test]
    fn indexes_a_plain_zip_and_rejects_damaged_ones() {
        let zip = stored_zip(&[("a/data.pkl", b"xyz"), ("a/data/0", b"0123")]);
        let entries = zip_entries(&zip).unwrap();
        assert_eq!(&zip[entries["a/data.pkl"].clone()], b"xyz");
        assert_eq!(&zip[entries["a/data/0"].clone()], b"0123");
        for cut in [1, 10, 30, zip.len() / 2, zip.len() - 1] {
            assert!(zip_entries(&zip[..cut]).is_err(), "cut at {cut}");
        }
        let mut bad_offset = zip.clone();
        let n = bad_offset.len();
        bad_offset[n - 6..n - 2].copy_from_slice(&9999u32.to_le_bytes());
        assert!(zip_entries(&bad_offset).is_err());
    }

    #[test]
    fn malformed_pickles_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        // {"a": torch._utils._rebuild_tensor_v2()} -- a tensor record with no arguments.
        let pkl =
            b"\x80\x02}q\x00(X\x01\x00\x00\x00actorch._utils\n_rebuild_tensor_v2\nq\x01)Rq\x02u.";
        let p = write(&dir, "short.pth", &stored_zip(&[("short/data.pkl", pkl)]));
        let r = reason(read_pth_state_dict(&p).unwrap_err());
        assert!(r.contains("\"a\"") || r.contains("no tensors"), "{r}");
        let p = write(
            &dir,
            "garbage.pth",
            &stored_zip(&[("g/data.pkl", b"\x80\x02\xff\xfe")]),
        );
        assert!(reason(read_pth_state_dict(&p).unwrap_err()).contains("pickle"));
        let p = write(&dir, "nopkl.pth", &stored_zip(&[("g/other", b"1")]));
        assert!(reason(read_pth_state_dict(&p).unwrap_err()).contains("data.pkl"));
    }

    #[test]
    fn classifies_headers() {
        assert_eq!(classify(b"PK\x03\x04rest"), Container::Zip);
        let mut legacy = LEGACY_MAGIC.to_vec();
        legacy.push(b'.');
        assert_eq!(classify(&legacy), Container::LegacyTorch);
        assert_eq!(classify(b"\x80\x04\x95"), Container::BarePickle);
        assert_eq!(
            classify(b"\x10\0\0\0\0\0\0\0{\"a\":1}"),
            Container::Safetensors
        );
        assert_eq!(classify(b"hello world"), Container::Unknown);
        assert_eq!(classify(b""), Container::Unknown);
    }

    #[test]
    fn non_checkpoints_get_specific_errors() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.pth");
        assert!(matches!(
            read_pth_state_dict(&missing),
            Err(NetError::Io { .. })
        ));
        assert!(
            reason(read_pth_state_dict(dir.path()).unwrap_err()).contains("not a regular file")
        );
        let empty = write(&dir, "empty.pth", b"");
        assert!(reason(read_pth_state_dict(&empty).unwrap_err()).contains("empty file"));
        let text = write(&dir, "text.pth", b"these are not weights\n");
        assert!(
            reason(read_pth_state_dict(&text).unwrap_err()).contains("not a PyTorch checkpoint")
        );
        let mut legacy = LEGACY_MAGIC.to_vec();
        legacy.extend_from_slice(b".\x80\x02}q\x00.");
        let legacy = write(&dir, "legacy.pth", &legacy);
        let r = reason(read_pth_state_dict(&legacy).unwrap_err());
        assert!(r.contains("legacy") && r.contains("torch.save"), "{r}");
        let st = write(&dir, "w.safetensors", b"\x02\0\0\0\0\0\0\0{}");
        assert!(reason(read_pth_state_dict(&st).unwrap_err()).contains("safetensors"));
        let broken_zip = write(&dir, "broken.pth", b"PK\x03\x04 truncated archive");
        assert!(
            reason(read_pth_state_dict(&broken_zip).unwrap_err()).contains("malformed zip archive")
        );
    }
}
