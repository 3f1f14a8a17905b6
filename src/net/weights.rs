//! MinkUNeXt weights as safetensors: all 171 official state_dict entries (f32, `num_batches_tracked` as i64)
//! plus metadata `config` (paper/small/tiny), `name` and `provenance`. Loading checks the stored config
//! against the requested one and every name/shape through [`MinkUNeXt::from_state_dict`].
//!
//! File I/O only; the network lives in `minkunext`.

use super::NetError;
use super::config::MinkConfig;
use super::descriptor::Orientation;
use super::minkunext::MinkUNeXt;
use candle_core::{DType, Device, Tensor};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::path::Path;

/// Descriptive metadata stored with the weights.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct WeightsInfo {
    /// Architecture configuration name.
    pub config: String,
    /// A short name for these weights.
    pub name: String,
    /// How they were made (e.g. `kaiming init seed 7`, `imported from X.pth`).
    pub provenance: String,
    /// How the global descriptor treats the heading ([`Orientation::label`]; empty in older files = learned).
    pub orientation: String,
}

impl WeightsInfo {
    /// The orientation the weights were trained for.
    pub fn orientation(&self) -> Result<Orientation, NetError> {
        Orientation::parse(&self.orientation)
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> NetError {
    NetError::BadWeights {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Writes the model's state dict and metadata to `path` (weights whose global descriptor learned yaw
/// invariance).
pub fn save(model: &MinkUNeXt, path: &Path, name: &str, provenance: &str) -> Result<(), NetError> {
    save_oriented(model, path, name, provenance, Orientation::Learned)
}

/// [`save`] for weights trained for `orientation`.
pub fn save_oriented(
    model: &MinkUNeXt,
    path: &Path,
    name: &str,
    provenance: &str,
    orientation: Orientation,
) -> Result<(), NetError> {
    let sd = model.state_dict()?;
    let mut bufs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::with_capacity(sd.len());
    for (k, t) in sd {
        let shape = t.dims().to_vec();
        let (dtype, bytes) = match t.dtype() {
            DType::I64 => {
                let v = t.flatten_all()?.to_vec1::<i64>()?;
                (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
            _ => {
                let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
        };
        bufs.push((k, dtype, shape, bytes));
    }
    let views = bufs
        .iter()
        .map(|(k, d, s, b)| {
            TensorView::new(*d, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| bad(path, e.to_string()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta = HashMap::from([
        ("config".to_string(), model.config.name().to_string()),
        ("name".to_string(), name.to_string()),
        ("provenance".to_string(), provenance.to_string()),
        ("orientation".to_string(), orientation.label()),
    ]);
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| bad(path, e.to_string()))?;
    // One cause, named once: the file and what the OS said (safetensors' own error repeats the path).
    std::fs::write(path, bytes).map_err(|e| bad(path, crate::errors::io_reason(&e)))
}

/// Reads the metadata and raw entries of a weights file.
pub fn read(path: &Path) -> Result<(WeightsInfo, Vec<(String, Tensor)>), NetError> {
    let bytes = std::fs::read(path).map_err(|source| NetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let (_, meta) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(path, format!("not safetensors: {e}")))?;
    let m = meta.metadata().clone().unwrap_or_default();
    let info = WeightsInfo {
        config: m.get("config").cloned().unwrap_or_default(),
        name: m.get("name").cloned().unwrap_or_default(),
        provenance: m.get("provenance").cloned().unwrap_or_default(),
        orientation: m.get("orientation").cloned().unwrap_or_default(),
    };
    let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(path, e.to_string()))?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        let shape = view.shape().to_vec();
        let data = view.data();
        let t = match view.dtype() {
            Dtype::F32 => {
                let v: Vec<f32> = data
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
                Tensor::from_vec(v, shape, &Device::Cpu)?
            }
            Dtype::I64 => {
                let v: Vec<i64> = data
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                    .collect();
                Tensor::from_vec(v, shape, &Device::Cpu)?
            }
            d => {
                return Err(bad(
                    path,
                    format!("{name}: unsupported dtype {d:?} (f32 or i64 expected)"),
                ));
            }
        };
        out.push((name, t));
    }
    Ok((info, out))
}

/// Loads weights for the architecture `requested`; a file made for another config is
/// [`NetError::WrongConfig`], a file without a config entry is [`NetError::BadWeights`].
pub fn load(path: &Path, requested: MinkConfig) -> Result<(MinkUNeXt, WeightsInfo), NetError> {
    let (info, entries) = read(path)?;
    if info.config.is_empty() {
        return Err(bad(path, "no `config` entry in the safetensors metadata"));
    }
    if info.config != requested.name() {
        return Err(NetError::WrongConfig {
            path: path.to_path_buf(),
            found: info.config,
            requested: requested.name().to_string(),
        });
    }
    let model = MinkUNeXt::from_state_dict(requested, entries)?;
    Ok((model, info))
}

/// Loads weights for whatever config their metadata names.
pub fn load_any(path: &Path) -> Result<(MinkUNeXt, WeightsInfo), NetError> {
    let (info, entries) = read(path)?;
    let config: MinkConfig = info.config.parse().map_err(|_| {
        bad(
            path,
            format!(
                "metadata config `{}` is not paper, small or tiny",
                info.config
            ),
        )
    })?;
    let model = MinkUNeXt::from_state_dict(config, entries)?;
    Ok((model, info))
}

/// A stable id of a weights file: `minkunext-<config>-<FNV-1a 64 of the file bytes, hex>`. Maps record it and the
/// daemon refuses a map built with other weights.
pub fn weights_id(path: &Path) -> Result<String, NetError> {
    let bytes = std::fs::read(path).map_err(|source| NetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let (info, _) = read(path)?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in &bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    Ok(format!("minkunext-{}-{h:016x}", info.config))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn save_load_round_trip_and_config_check() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        let m = MinkUNeXt::init(MinkConfig::Tiny, 5).unwrap();
        save(&m, &p, "t", "test").unwrap();
        let (m2, info) = load(&p, MinkConfig::Tiny).unwrap();
        assert_eq!(info.config, "tiny");
        assert_eq!(info.provenance, "test");
        let a = m.gem_p.to_vec1::<f32>().unwrap();
        assert_eq!(a, m2.gem_p.to_vec1::<f32>().unwrap());
        assert!(matches!(
            load(&p, MinkConfig::Paper),
            Err(NetError::WrongConfig { .. })
        ));
        std::fs::write(&p, b"garbage").unwrap();
        assert!(matches!(
            load(&p, MinkConfig::Tiny),
            Err(NetError::BadWeights { .. })
        ));
    }
}
