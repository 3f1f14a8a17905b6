//! Reading PyTorch `.pth` checkpoints (the official MinkUNeXt / MCL-DLF weights) into candle tensors.
//!
//! Only the zip serialization that `torch.save` writes by default since torch 1.6 is readable (through
//! `candle_core::pickle`); the legacy non-zip format is recognised from its magic number and rejected with a
//! message that says how to re-save the file. A state_dict stored inside a dict (`model_state_dict`, `state_dict`,
//! `model`, as training scripts do) is found automatically, and a DataParallel `module.` prefix is stripped.
//!
//! Floating-point tensors come back as f32 (f16, bf16 and f64 are converted). Integer tensors keep their dtype:
//! BatchNorm's `num_batches_tracked` stays an i64 scalar, so an official MinkUNeXt checkpoint reads as all of its
//! 171 entries; callers that only want parameters drop the `*.num_batches_tracked` keys themselves.
//!
//! This module reads files and hands back named tensors; it knows nothing of the network's architecture (checking
//! names and shapes against a configuration is the importer's job) and never writes anything.

use super::NetError;
use candle_core::{DType, Tensor, pickle};
use std::io::Read;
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
    let nested_key = locate_state_dict(path)?;
    let lazy = pickle::PthTensors::new(path, nested_key.as_deref())
        .map_err(|e| bad(path, format!("cannot read the checkpoint's pickle: {e}")))?;
    let mut names: Vec<String> = lazy.tensor_infos().keys().cloned().collect();
    names.sort();
    let stripped_prefix = names.iter().any(|n| n.starts_with(DATA_PARALLEL_PREFIX));
    let mut tensors = Vec::with_capacity(names.len());
    for name in names {
        let tensor = match lazy.get(&name) {
            Ok(Some(t)) => t,
            Ok(None) => return Err(bad(path, format!("tensor {name:?} vanished while reading"))),
            Err(e) => {
                return Err(bad(
                    path,
                    format!(
                        "cannot decode tensor {name:?}: {e} (non-contiguous tensors must be saved with \
                         .contiguous())"
                    ),
                ));
            }
        };
        let tensor = match tensor.dtype() {
            DType::F16 | DType::BF16 | DType::F64 => tensor.to_dtype(DType::F32)?,
            _ => tensor,
        };
        let key = name
            .strip_prefix(DATA_PARALLEL_PREFIX)
            .unwrap_or(&name)
            .to_string();
        tensors.push((key, tensor));
    }
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    if let Some(w) = tensors.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(bad(
            path,
            format!(
                "key {:?} occurs both with and without the {DATA_PARALLEL_PREFIX:?} prefix",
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

/// Finds the state_dict: `None` for the top level, else the first of [`NESTED_STATE_DICT_KEYS`] that holds tensors.
fn locate_state_dict(path: &Path) -> Result<Option<String>, NetError> {
    let top = pickle::read_pth_tensor_info(path, false, None)
        .map_err(|e| bad(path, format!("cannot read the PyTorch zip archive: {e}")))?;
    if !top.is_empty() {
        return Ok(None);
    }
    // The pickle parsed above, so an error here can only be candle's "key not found": try the next key.
    for key in NESTED_STATE_DICT_KEYS {
        if let Ok(infos) = pickle::read_pth_tensor_info(path, false, Some(key))
            && !infos.is_empty()
        {
            return Ok(Some(key.to_string()));
        }
    }
    Err(bad(
        path,
        format!(
            "no tensors found, neither as a state_dict at the top level nor under any of the keys {}",
            NESTED_STATE_DICT_KEYS.join(", ")
        ),
    ))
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
        assert!(reason(read_pth_state_dict(&broken_zip).unwrap_err()).contains("zip archive"));
    }
}
