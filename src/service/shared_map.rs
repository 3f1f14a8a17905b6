//! What every robot of the daemon shares read-only: the map nodes with their descriptors, and the place
//! descriptor that turns a scan into a query. Loaded once at start behind [`load_map_and_descriptor`].
//!
//! Until map files (`mcl-dlf map build`) land, the map is built in memory from a recorded session: its
//! ground-truth poses every `node_spacing_m` metres become nodes, described with Scan Context. This module must
//! not know about IPC or robots.

use super::ServiceError;
use super::config::ServiceConfig;
use crate::dataset;
use crate::mcl::MapNodes;
use crate::mcl::search::DescriptorMatrix;
use crate::net::descriptor::PlaceDescriptor;
use crate::net::scancontext::{ScanContext, ScanContextConfig};
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;

/// The resident, shared part of the daemon.
#[derive(Clone)]
pub struct SharedMap {
    /// Map nodes and descriptors.
    pub nodes: Arc<MapNodes>,
    /// The descriptor used for queries (the one the map was described with).
    pub descriptor: Arc<dyn PlaceDescriptor>,
    /// Identifies the map (reported in status responses).
    pub map_id: String,
    /// Identifies the weights / descriptor (reported in status responses).
    pub weights_id: String,
}

impl std::fmt::Debug for SharedMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SharedMap")
            .field("nodes", &self.nodes.len())
            .field("map_id", &self.map_id)
            .field("weights_id", &self.weights_id)
            .finish()
    }
}

/// Loads the map and the descriptor named by the configuration.
pub fn load_map_and_descriptor(cfg: &ServiceConfig) -> Result<SharedMap, ServiceError> {
    if let Some(w) = &cfg.weights {
        return Err(ServiceError::Unsupported(format!(
            "{}: MinkUNeXt weights are not wired into the daemon yet; leave `weights` unset to use Scan Context",
            w.display()
        )));
    }
    let Some(path) = &cfg.map.path else {
        return Err(ServiceError::NoMap);
    };
    if path.is_dir() {
        session_map(path, cfg.map.node_spacing_m)
    } else if path.is_file() {
        Err(ServiceError::Unsupported(format!(
            "{}: map files are not readable by the daemon yet; give a recorded session folder",
            path.display()
        )))
    } else {
        Err(ServiceError::MapNotFound(path.to_path_buf()))
    }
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
        map_id: format!("session:{}@{}m", session.name, spacing),
        weights_id: "scancontext".into(),
    })
}
