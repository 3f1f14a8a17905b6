//! The localization map: nodes taken every `spacing` metres along mapping drives, each with its ground-truth pose,
//! its global descriptor and its preprocessed cloud for fine registration; one safetensors file, memory-mapped.
//!
//! [`Map`] is the loaded, read-only map (shared by every robot); [`MapData`] is an owned map being built or written.
//! [`builder`] makes a map from dataset sessions, [`format`] reads and writes the file, [`plot`] draws it and
//! [`descriptor`] is the single place where a descriptor (and its weights id) is constructed from CLI choices.
//! This module does no localization: [`Map::nodes_for_mcl`] hands the filter what it needs.

pub mod acceptance;
pub mod builder;
pub mod descriptor;
pub mod format;
pub mod plot;

use crate::cloud::PointCloud;
use crate::dataset::DatasetError;
use crate::mcl::calibration::DescriptorCalibration;
use crate::mcl::search::DescriptorMatrix;
use crate::mcl::{MapNodes, MclError};
use crate::net::NetError;
use crate::net::descriptor::DescriptorKind;
use nalgebra::Point3;
use std::path::PathBuf;
use thiserror::Error;

pub use format::FORMAT_VERSION;

/// Errors of building, reading and using a map. Every file error names the file.
#[derive(Debug, Error)]
pub enum MapError {
    /// The operating system refused a read or write.
    #[error("{}: {}", .path.display(), crate::errors::io_reason(.source))]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        #[source]
        source: std::io::Error,
    },
    /// The file is shorter than its header says.
    #[error("{path}: truncated map file ({reason})")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// What was cut off.
        reason: String,
    },
    /// Not a safetensors file (bad header).
    #[error("{path}: not a map file ({reason})")]
    NotAMap {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The tensor data (or the header's metadata) does not match the checksum the file was written with (a
    /// damaged or altered file).
    #[error(
        "{path}: map file damaged: its {part}'s checksum is {computed}, the file says {stored}"
    )]
    Checksum {
        /// The file.
        path: PathBuf,
        /// What the checksum covers: `data` or `metadata`.
        part: &'static str,
        /// The checksum in the file's header.
        stored: String,
        /// The checksum of the data as read.
        computed: String,
    },
    /// The format version is not the one this build reads.
    #[error("{path}: map format version {found}, this build reads versions 1 to {supported}")]
    Version {
        /// The file.
        path: PathBuf,
        /// Version in the file.
        found: String,
        /// Version supported.
        supported: u32,
    },
    /// The map was built with other weights than those in use.
    #[error("{path}: map was built with weights {map}, but the weights in use are {given}")]
    WeightsMismatch {
        /// The file.
        path: PathBuf,
        /// Weights id stored in the map.
        map: String,
        /// Weights id of the descriptor in use.
        given: String,
    },
    /// The map holds another descriptor family than the one in use.
    #[error("{path}: map holds {map:?} descriptors, but the descriptor in use is {given:?}")]
    KindMismatch {
        /// The file.
        path: PathBuf,
        /// Kind stored in the map.
        map: DescriptorKind,
        /// Kind in use.
        given: DescriptorKind,
    },
    /// A required tensor is absent.
    #[error("{path}: tensor {name:?} missing")]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// Tensor name.
        name: &'static str,
    },
    /// A tensor has the wrong shape or element type.
    #[error("{path}: tensor {name:?} is {got}, expected {expected}")]
    Shape {
        /// The file.
        path: PathBuf,
        /// Tensor name.
        name: &'static str,
        /// Expected shape / dtype.
        expected: String,
        /// Found shape / dtype.
        got: String,
    },
    /// A metadata key is absent or unreadable.
    #[error("{path}: metadata {key:?}: {reason}")]
    Metadata {
        /// The file.
        path: PathBuf,
        /// Metadata key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A map without nodes (nothing to localize against).
    #[error("{0}: the map has no nodes")]
    Empty(PathBuf),
    /// Building produced no nodes (drives too short or without ground truth).
    #[error(
        "no map nodes from sessions {sessions:?} (drives shorter than the node spacing, or no ground truth)"
    )]
    NoNodes {
        /// Sessions used.
        sessions: Vec<String>,
    },
    /// A build option is out of range.
    #[error("invalid map option {name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A node index past the end.
    #[error("node {index} out of range (map has {len} nodes)")]
    NodeIndex {
        /// Index asked for.
        index: usize,
        /// Node count.
        len: usize,
    },
    /// The requested descriptor cannot be constructed.
    #[error("descriptor {kind}: {reason}")]
    Descriptor {
        /// Descriptor name.
        kind: String,
        /// Why not.
        reason: String,
    },
    /// Reading a session failed.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// Describing a scan failed.
    #[error("session {session} scan {index}: {source}")]
    Describe {
        /// Session name.
        session: String,
        /// Scan index.
        index: usize,
        /// Cause.
        #[source]
        source: NetError,
    },
    /// The filter refused the node set.
    #[error(transparent)]
    Mcl(#[from] MclError),
}

/// Preprocessing of the node clouds stored for fine registration (recorded in the map's metadata).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Preprocess {
    /// Points nearer than this to the sensor are dropped, metres.
    pub min_range: f32,
    /// Points at or beyond this range are dropped, metres (≤ 327 m: clouds are stored as i16 centimetres).
    pub max_range: f32,
    /// Voxel size of the downsampling, metres.
    pub voxel: f32,
    /// RANSAC ground-plane inlier distance, metres; 0 keeps the ground.
    pub ground_threshold: f32,
    /// RANSAC iterations of the ground fit.
    pub ground_iterations: usize,
}

impl Default for Preprocess {
    fn default() -> Self {
        Self {
            min_range: 1.0,
            max_range: 80.0,
            voxel: 0.2,
            ground_threshold: 0.1,
            ground_iterations: 200,
        }
    }
}

/// The map's metadata.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapMeta {
    /// Identifier of the descriptor weights the map's descriptors were computed with.
    pub weights_id: String,
    /// Descriptor family.
    pub descriptor_kind: DescriptorKind,
    /// Node spacing along each drive, metres.
    pub spacing: f64,
    /// Preprocessing of the stored node clouds.
    pub preprocess: Preprocess,
    /// The mapping drives, in the order `MapNode::drive` indexes them.
    pub drives: Vec<String>,
    /// The fine stage's acceptance thresholds measured on the mapping drives (`None`: a map of format 1, or
    /// built without calibration; the localizer then uses the config's thresholds).
    #[serde(default)]
    pub fine_calibration: Option<acceptance::FineCalibration>,
}

/// One map node.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MapNode {
    /// Map-frame x, metres.
    pub x: f64,
    /// Map-frame y, metres.
    pub y: f64,
    /// Map-frame z, metres.
    pub z: f64,
    /// Heading, radians.
    pub yaw: f64,
    /// Roll and pitch of the node's sensor (R = Rz(yaw)·Ry(pitch)·Rx(roll)), radians; its cloud is in that tilted
    /// frame. 0 in maps of format 3 and older, which did not keep them.
    pub roll: f64,
    /// See `roll`.
    pub pitch: f64,
    /// Index into [`MapMeta::drives`].
    pub drive: u32,
    /// Stamp of the node's scan, nanoseconds.
    pub stamp_ns: i64,
}

impl MapNode {
    /// The pose of the node's sensor, `T_map_node` (the frame its cloud is in).
    pub fn pose(&self) -> crate::geometry::Pose {
        crate::geometry::pose_from_xyz_rpy(self.x, self.y, self.z, self.roll, self.pitch, self.yaw)
    }
}

/// An owned map: what the builder produces and [`format::write_map`] writes.
#[derive(Debug, Clone, PartialEq)]
pub struct MapData {
    /// Metadata.
    pub meta: MapMeta,
    /// Nodes.
    pub nodes: Vec<MapNode>,
    /// Descriptor length.
    pub descriptor_dim: usize,
    /// Row-major `nodes × descriptor_dim` descriptors.
    pub descriptors: Vec<f32>,
    /// Node `i`'s points are `cloud_points[3·offsets[i] .. 3·offsets[i+1]]`; `nodes + 1` entries.
    pub cloud_offsets: Vec<u64>,
    /// Points (x, y, z) in centimetres in the node's sensor frame.
    pub cloud_points: Vec<i16>,
}

/// Centimetre encoding of a cloud in its own frame; points beyond the i16 range are dropped (returned count).
pub fn encode_cloud(cloud: &PointCloud) -> (Vec<i16>, usize) {
    let mut out = Vec::with_capacity(cloud.len() * 3);
    let mut dropped = 0;
    for p in &cloud.points {
        let q = [p.x, p.y, p.z].map(|v| (v * 100.0).round());
        if q.iter()
            .all(|v| v.is_finite() && v.abs() <= i16::MAX as f32)
        {
            out.extend(q.map(|v| v as i16));
        } else {
            dropped += 1;
        }
    }
    (out, dropped)
}

/// Inverse of [`encode_cloud`].
pub fn decode_cloud(cm: impl ExactSizeIterator<Item = i16>) -> PointCloud {
    let mut pts = Vec::with_capacity(cm.len() / 3);
    let mut it = cm;
    while let (Some(x), Some(y), Some(z)) = (it.next(), it.next(), it.next()) {
        pts.push(Point3::new(
            x as f32 * 0.01,
            y as f32 * 0.01,
            z as f32 * 0.01,
        ));
    }
    PointCloud::from_points(pts)
}

enum Backing {
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Backing {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Backing::Mapped(m) => m,
            Backing::Owned(v) => v,
        }
    }
}

/// A loaded map: node table and descriptors decoded, node clouds read in place from the memory-mapped file.
pub struct Map {
    path: PathBuf,
    meta: MapMeta,
    nodes: Vec<MapNode>,
    descriptor_dim: usize,
    descriptors: Vec<f32>,
    cloud_offsets: Vec<u64>,
    backing: Backing,
    /// Byte range of the `cloud_points` tensor inside `backing`.
    cloud_bytes: std::ops::Range<usize>,
}

impl std::fmt::Debug for Map {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Map")
            .field("path", &self.path)
            .field("nodes", &self.nodes.len())
            .field("descriptor_dim", &self.descriptor_dim)
            .field("weights_id", &self.meta.weights_id)
            .finish()
    }
}

impl Map {
    /// The file the map was read from.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Metadata.
    pub fn meta(&self) -> &MapMeta {
        &self.meta
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Always false: loading refuses an empty map.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// The nodes.
    pub fn nodes(&self) -> &[MapNode] {
        &self.nodes
    }

    /// Descriptor length.
    pub fn descriptor_dim(&self) -> usize {
        self.descriptor_dim
    }

    /// Descriptor of node `i`.
    pub fn descriptor(&self, i: usize) -> Result<&[f32], MapError> {
        self.check_index(i)?;
        let d = self.descriptor_dim;
        Ok(&self.descriptors[i * d..(i + 1) * d])
    }

    /// Total stored cloud points.
    pub fn cloud_points(&self) -> usize {
        self.cloud_offsets.last().copied().unwrap_or(0) as usize
    }

    fn check_index(&self, i: usize) -> Result<(), MapError> {
        if i >= self.nodes.len() {
            return Err(MapError::NodeIndex {
                index: i,
                len: self.nodes.len(),
            });
        }
        Ok(())
    }

    /// The preprocessed cloud of node `i` in the node's sensor frame (metres), decoded from the mapped file.
    pub fn node_cloud(&self, i: usize) -> Result<PointCloud, MapError> {
        self.check_index(i)?;
        let (a, b) = (
            self.cloud_offsets[i] as usize,
            self.cloud_offsets[i + 1] as usize,
        );
        let bytes = &self.backing[self.cloud_bytes.clone()][a * 6..b * 6];
        Ok(decode_cloud(
            bytes
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes([c[0], c[1]])),
        ))
    }

    /// Refuses the map unless it was built with this descriptor family and weights id.
    pub fn check_descriptor(&self, kind: DescriptorKind, weights_id: &str) -> Result<(), MapError> {
        if self.meta.descriptor_kind != kind {
            return Err(MapError::KindMismatch {
                path: self.path.clone(),
                map: self.meta.descriptor_kind,
                given: kind,
            });
        }
        if self.meta.weights_id != weights_id {
            return Err(MapError::WeightsMismatch {
                path: self.path.clone(),
                map: self.meta.weights_id.clone(),
                given: weights_id.to_string(),
            });
        }
        Ok(())
    }

    /// The node set of the particle filter (positions + descriptor matrix).
    pub fn nodes_for_mcl(&self) -> Result<MapNodes, MapError> {
        let xy = self.nodes.iter().map(|n| [n.x, n.y]).collect();
        Ok(MapNodes::new(xy, self.descriptor_matrix())?
            .with_calibration(self.descriptor_calibration()))
    }

    /// The node descriptors as one matrix (a copy).
    pub fn descriptor_matrix(&self) -> DescriptorMatrix {
        DescriptorMatrix::new(self.descriptors.clone(), self.descriptor_dim)
    }

    /// The whole map as owned data (what [`format::write_map`] writes): to rewrite a map with new metadata.
    pub fn to_data(&self) -> MapData {
        let bytes = &self.backing[self.cloud_bytes.clone()];
        MapData {
            meta: self.meta.clone(),
            nodes: self.nodes.clone(),
            descriptor_dim: self.descriptor_dim,
            descriptors: self.descriptors.clone(),
            cloud_offsets: self.cloud_offsets.clone(),
            cloud_points: bytes
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes([c[0], c[1]]))
                .collect(),
        }
    }

    /// What a descriptor match means on this map: true revisits against look-alikes (see
    /// [`crate::mcl::calibration`]), measured on the stored descriptors.
    pub fn descriptor_calibration(&self) -> DescriptorCalibration {
        let xy: Vec<[f64; 2]> = self.nodes.iter().map(|n| [n.x, n.y]).collect();
        let drive: Vec<u32> = self.nodes.iter().map(|n| n.drive).collect();
        DescriptorCalibration::measure(&xy, &drive, &self.descriptor_matrix())
    }

    /// Index of the node nearest to a map position (linear scan; the filter's k-d tree serves the hot path).
    pub fn nearest_node(&self, x: f64, y: f64) -> usize {
        let mut best = (f64::INFINITY, 0);
        for (i, n) in self.nodes.iter().enumerate() {
            let d = (n.x - x).powi(2) + (n.y - y).powi(2);
            if d < best.0 {
                best = (d, i);
            }
        }
        best.1
    }
}
