//! What every robot of the daemon shares read-only: the map nodes with their descriptors, and the place
//! descriptor that turns a scan into a query. Loaded once at start (and again on reload) by
//! [`load_map_and_descriptor`].
//!
//! Two sources: a map file built by `mcl-dlf map build` (memory-mapped by [`Map::open`], checked against the
//! descriptor it is queried with), or a recorded session folder whose ground-truth poses become nodes described
//! with Scan Context in memory (no registration clouds; for quick trials). This module must not know about IPC or
//! robots.

use super::ServiceError;
use super::config::ServiceConfig;
use crate::dataset;
use crate::localizer::FineStage;
use crate::map::Map;
use crate::map::descriptor::descriptor_for_map;
use crate::mcl::MapNodes;
use crate::mcl::search::DescriptorMatrix;
use crate::net::MinkUNeXtDescriptor;
use crate::net::descriptor::{DescriptorKind, PlaceDescriptor};
use crate::net::scancontext::{ScanContext, ScanContextConfig};
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;

/// The resident, shared part of the daemon.
#[derive(Clone)]
pub struct SharedMap {
    /// Map nodes and descriptors (the particle filter's view).
    pub nodes: Arc<MapNodes>,
    /// The descriptor used for queries (the one the map was described with).
    pub descriptor: Arc<dyn PlaceDescriptor>,
    /// The memory-mapped map file with the node clouds for fine registration; `None` for a session-folder map.
    pub map: Option<Arc<Map>>,
    /// The MinkUNeXt network when the map uses it (its local features serve fine registration); `None` for
    /// Scan Context.
    pub network: Option<Arc<MinkUNeXtDescriptor>>,
    /// The fine-registration stage every robot shares (node-feature cache included); `None` for a
    /// session-folder map (no node clouds) or `[localizer.fine] method = "none"`.
    pub fine: Option<Arc<FineStage>>,
    /// Identifies the map (reported in status responses, recorded in state files).
    pub map_id: String,
    /// Identifies the weights / descriptor (reported in status responses).
    pub weights_id: String,
}

impl std::fmt::Debug for SharedMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SharedMap")
            .field("nodes", &self.nodes.len())
            .field(
                "map_file",
                &self.map.as_ref().map(|m| m.path().to_path_buf()),
            )
            .field("network", &self.network.is_some())
            .field("map_id", &self.map_id)
            .field("weights_id", &self.weights_id)
            .finish()
    }
}

/// Loads the map and the descriptor named by the configuration: a map file (with `weights` when it was built
/// with MinkUNeXt) or a session folder (Scan Context, no weights).
pub fn load_map_and_descriptor(cfg: &ServiceConfig) -> Result<SharedMap, ServiceError> {
    let Some(path) = &cfg.map.path else {
        return Err(ServiceError::NoMap);
    };
    if let Some(w) = &cfg.weights
        && !w.is_file()
    {
        return Err(ServiceError::WeightsNotFound(w.clone()));
    }
    if path.is_dir() {
        if let Some(w) = &cfg.weights {
            return Err(ServiceError::Unsupported(format!(
                "{}: a session-folder map is described with Scan Context and takes no weights (got {}); \
                 build a map file with `mcl-dlf map build --descriptor minkunext` instead",
                path.display(),
                w.display()
            )));
        }
        session_map(path, cfg.map.node_spacing_m)
    } else if path.is_file() {
        let mut shared = map_file(path, cfg.weights.as_deref())?;
        let mut fine_cfg = cfg.localizer.fine;
        if shared.network.is_none() && fine_cfg.method.method().is_some_and(|m| m.needs_network()) {
            // The default pipeline needs the network; a Scan Context map without weights still gets the
            // geometric polish rather than a daemon that refuses to start on a default setting.
            tracing::warn!(
                "[localizer.fine] method = \"{}\" needs MinkUNeXt weights (`weights`), none given: using \"icp\"",
                fine_cfg.method
            );
            fine_cfg.method = crate::localizer::FineMethod::Register(crate::register::Method::Icp);
        }
        if let (Some(map), Some(_)) = (&shared.map, fine_cfg.method.method()) {
            let stage =
                FineStage::new(map.clone(), shared.network.clone(), fine_cfg).map_err(|e| {
                    ServiceError::Unsupported(format!(
                        "[localizer.fine] method = \"{}\": {e}",
                        fine_cfg.method
                    ))
                })?;
            shared.fine = Some(Arc::new(stage));
        }
        Ok(shared)
    } else {
        Err(ServiceError::MapNotFound(path.to_path_buf()))
    }
}

/// Opens a map file and the descriptor it was built with, refusing a corrupt file or a descriptor whose weights
/// id differs from the map's.
pub fn map_file(path: &Path, weights: Option<&Path>) -> Result<SharedMap, ServiceError> {
    let map = Map::open(path).map_err(ServiceError::MapFile)?;
    let kind = map.meta().descriptor_kind;
    let (descriptor, network, weights_id): (Arc<dyn PlaceDescriptor>, _, String) = match kind {
        DescriptorKind::Scancontext => {
            let (d, id) = descriptor_for_map(kind, None, &map.meta().weights_id)
                .map_err(ServiceError::MapFile)?;
            // Weights with a Scan Context map serve the fine stage's deep local features only.
            let network = match weights {
                Some(w) => {
                    let (model, _) =
                        crate::net::weights::load_any(w).map_err(|e| ServiceError::Weights {
                            path: w.to_path_buf(),
                            reason: e.to_string(),
                        })?;
                    Some(Arc::new(MinkUNeXtDescriptor::new(model)))
                }
                None => None,
            };
            (d, network, id)
        }
        DescriptorKind::Minkunext => {
            let Some(w) = weights else {
                return Err(ServiceError::NeedsWeights {
                    path: path.to_path_buf(),
                    weights_id: map.meta().weights_id.clone(),
                });
            };
            let weights_err = |e: crate::net::NetError| ServiceError::Weights {
                path: w.to_path_buf(),
                reason: e.to_string(),
            };
            let (model, info) = crate::net::weights::load_any(w).map_err(weights_err)?;
            let orientation = info.orientation().map_err(weights_err)?;
            let id = crate::net::weights::weights_id(w).map_err(weights_err)?;
            let net = Arc::new(MinkUNeXtDescriptor::new(model).with_orientation(orientation));
            let d: Arc<dyn PlaceDescriptor> = net.clone();
            (d, Some(net), id)
        }
    };
    map.check_descriptor(kind, &weights_id)
        .map_err(|e| ServiceError::Mismatch(e.to_string()))?;
    if descriptor.dim() != map.descriptor_dim() {
        return Err(ServiceError::Mismatch(format!(
            "{}: the map's descriptors have {} values, the descriptor makes {}",
            path.display(),
            map.descriptor_dim(),
            descriptor.dim()
        )));
    }
    let nodes = map.nodes_for_mcl().map_err(ServiceError::MapFile)?;
    let map_id = map_file_id(path, &map);
    Ok(SharedMap {
        nodes: Arc::new(nodes),
        descriptor,
        map: Some(Arc::new(map)),
        network,
        fine: None,
        map_id,
        weights_id,
    })
}

/// A content id of a map file: its file stem and an FNV-1a hash over node poses, descriptors and weights id, so
/// a rebuilt map (other nodes or weights) gets another id and saved poses are not applied to it.
fn map_file_id(path: &Path, map: &Map) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    eat(map.meta().weights_id.as_bytes());
    for (i, n) in map.nodes().iter().enumerate() {
        for v in [n.x, n.y, n.z, n.yaw] {
            eat(&v.to_le_bytes());
        }
        if let Ok(d) = map.descriptor(i) {
            for v in d {
                eat(&v.to_le_bytes());
            }
        }
    }
    let stem: String = path
        .file_stem()
        .map(|s| s.to_string_lossy().chars().take(40).collect())
        .unwrap_or_default();
    format!("map:{stem}:{h:016x}")
}

/// Builds a map in memory from a recorded session: a node every `spacing` metres of ground-truth travel (and the
/// first scan), described with Scan Context.
pub fn session_map(path: &Path, spacing: f64) -> Result<SharedMap, ServiceError> {
    let map_err = |reason: String| ServiceError::Map {
        path: path.to_path_buf(),
        reason,
    };
    let session = dataset::open(path).map_err(|e| map_err(e.to_string()))?;
    if session.ground_truth.len() != session.len() {
        return Err(map_err(
            "the session has no ground truth for its scans".into(),
        ));
    }
    let mut picked = Vec::new();
    let mut last: Option<nalgebra::Vector2<f64>> = None;
    for (i, gt) in session.ground_truth.iter().enumerate() {
        let p = gt.translation.vector.xy();
        if last.is_none_or(|l| (p - l).norm() >= spacing) {
            picked.push(i);
            last = Some(p);
        }
    }
    let sc = Arc::new(
        ScanContext::new(ScanContextConfig::default()).map_err(|e| map_err(e.to_string()))?,
    );
    let descriptors: Result<Vec<Vec<f32>>, ServiceError> = picked
        .par_iter()
        .map(|&i| {
            let cloud = session.read_scan(i).map_err(|e| map_err(e.to_string()))?;
            sc.describe(&cloud)
                .map_err(|e| map_err(format!("scan {i}: {e}")))
        })
        .collect();
    let descriptors = descriptors?;
    let xy: Vec<[f64; 2]> = picked
        .iter()
        .map(|&i| {
            let t = session.ground_truth[i].translation;
            [t.x, t.y]
        })
        .collect();
    let dim = sc.dim();
    let flat: Vec<f32> = descriptors.into_iter().flatten().collect();
    let nodes =
        MapNodes::new(xy, DescriptorMatrix::new(flat, dim)).map_err(|e| map_err(e.to_string()))?;
    Ok(SharedMap {
        nodes: Arc::new(nodes),
        descriptor: sc,
        map: None,
        network: None,
        fine: None,
        map_id: format!("session:{}@{}m", session.name, spacing),
        weights_id: "scancontext".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::descriptor::build_descriptor;
    use crate::map::format::write_map;
    use crate::map::{MapData, MapMeta, MapNode, Preprocess};

    /// A two-node map file with the given descriptor family, weights id and descriptor length.
    fn write_small_map(path: &Path, kind: DescriptorKind, weights_id: &str, dim: usize) {
        let node = |x: f64| MapNode {
            x,
            y: 0.0,
            z: 0.0,
            yaw: 0.0,
            roll: 0.0,
            pitch: 0.0,
            drive: 0,
            stamp_ns: 0,
        };
        let data = MapData {
            meta: MapMeta {
                weights_id: weights_id.into(),
                descriptor_kind: kind,
                spacing: 2.0,
                preprocess: Preprocess::default(),
                drives: vec!["d".into()],
                fine_calibration: None,
            },
            nodes: vec![node(0.0), node(2.0)],
            descriptor_dim: dim,
            descriptors: (0..2 * dim).map(|i| i as f32).collect(),
            cloud_offsets: vec![0, 1, 2],
            cloud_points: vec![100, 0, 0, 0, 100, 0],
        };
        write_map(path, &data).unwrap();
    }

    fn cfg(map: &Path, weights: Option<&Path>) -> ServiceConfig {
        let mut c = ServiceConfig::default();
        c.map.path = Some(map.to_path_buf());
        c.weights = weights.map(Path::to_path_buf);
        c
    }

    #[test]
    fn a_scan_context_map_file_loads_and_bad_files_name_their_fault() {
        let dir = tempfile::tempdir().unwrap();
        let (sc, sc_id) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
        let good = dir.path().join("good.safetensors");
        write_small_map(&good, DescriptorKind::Scancontext, &sc_id, sc.dim());
        let m = load_map_and_descriptor(&cfg(&good, None)).unwrap();
        assert_eq!(m.nodes.len(), 2);
        assert!(m.map.is_some() && m.network.is_none());
        assert_eq!(m.weights_id, sc_id);
        assert!(m.map_id.starts_with("map:good:"), "{}", m.map_id);
        assert!(m.map_id.len() <= mcl_dlf_proto::ID_STRING_LEN);
        // The same file gives the same id; another map another one.
        assert_eq!(
            load_map_and_descriptor(&cfg(&good, None)).unwrap().map_id,
            m.map_id
        );

        let garbage = dir.path().join("garbage.safetensors");
        std::fs::write(&garbage, b"\x07\x00\x00\x00\x00\x00\x00\x00not json").unwrap();
        let e = load_map_and_descriptor(&cfg(&garbage, None)).unwrap_err();
        assert!(matches!(e, ServiceError::MapFile(_)), "{e}");

        let bytes = std::fs::read(&good).unwrap();
        let cut = dir.path().join("cut.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = load_map_and_descriptor(&cfg(&cut, None)).unwrap_err();
        assert!(matches!(e, ServiceError::MapFile(_)), "{e}");

        let other = dir.path().join("other.safetensors");
        write_small_map(
            &other,
            DescriptorKind::Scancontext,
            "scancontext-other",
            sc.dim(),
        );
        let e = load_map_and_descriptor(&cfg(&other, None)).unwrap_err();
        assert!(
            matches!(e, ServiceError::Mismatch(_)) && e.to_string().contains("scancontext-other"),
            "{e}"
        );

        // Weights with a Scan Context map feed the fine stage's local features: a map file is not weights.
        let e = load_map_and_descriptor(&cfg(&good, Some(&good))).unwrap_err();
        assert!(matches!(e, ServiceError::Weights { .. }), "{e}");
        let missing = dir.path().join("missing.safetensors");
        let e = load_map_and_descriptor(&cfg(&good, Some(&missing))).unwrap_err();
        assert!(matches!(e, ServiceError::WeightsNotFound(_)), "{e}");
        let e = load_map_and_descriptor(&cfg(&missing, None)).unwrap_err();
        assert!(matches!(e, ServiceError::MapNotFound(_)), "{e}");
    }

    #[test]
    fn a_minkunext_map_needs_its_own_weights() {
        let dir = tempfile::tempdir().unwrap();
        let model = crate::net::MinkUNeXt::init(crate::net::MinkConfig::Tiny, 7).unwrap();
        let w = dir.path().join("w.safetensors");
        crate::net::weights::save(&model, &w, "test", "kaiming").unwrap();
        let id = crate::net::weights::weights_id(&w).unwrap();
        let dim = MinkUNeXtDescriptor::new(model).dim();
        let map = dir.path().join("mink.safetensors");
        write_small_map(&map, DescriptorKind::Minkunext, &id, dim);
        let e = load_map_and_descriptor(&cfg(&map, None)).unwrap_err();
        assert!(matches!(e, ServiceError::NeedsWeights { .. }), "{e}");
        let m = load_map_and_descriptor(&cfg(&map, Some(&w))).unwrap();
        assert!(m.network.is_some() && m.map.is_some());
        assert_eq!(m.weights_id, id);

        let other_model = crate::net::MinkUNeXt::init(crate::net::MinkConfig::Tiny, 8).unwrap();
        let w2 = dir.path().join("w2.safetensors");
        crate::net::weights::save(&other_model, &w2, "test", "kaiming").unwrap();
        let e = load_map_and_descriptor(&cfg(&map, Some(&w2))).unwrap_err();
        assert!(matches!(e, ServiceError::Mismatch(_)), "{e}");
        let e = load_map_and_descriptor(&cfg(&map, Some(&map))).unwrap_err();
        assert!(matches!(e, ServiceError::Weights { .. }), "{e}");
    }
}
