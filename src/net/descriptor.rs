//! The [`PlaceDescriptor`] trait: one global vector per scan, and the distance under which vectors are compared.

use super::NetError;
use crate::cloud::PointCloud;

/// Which family a descriptor comes from (stored in map files so a map is never queried with the wrong kind).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DescriptorKind {
    /// MinkUNeXt GeM output.
    Minkunext,
    /// Scan Context ring/sector max-height matrix.
    Scancontext,
}

/// A global place descriptor of a whole scan.
///
/// `describe` takes a cloud in the sensor frame (REP-103: x forward, y left, z up, metres) and applies the
/// descriptor's own preprocessing. Implementations are `Send + Sync` so one instance serves many robots.
pub trait PlaceDescriptor: Send + Sync {
    /// The family of this descriptor.
    fn kind(&self) -> DescriptorKind;
    /// Length of the vectors `describe` returns.
    fn dim(&self) -> usize;
    /// The descriptor of one scan.
    fn describe(&self, cloud: &PointCloud) -> Result<Vec<f32>, NetError>;
    /// Distance between two descriptors of this kind (smaller is more similar). Euclidean unless the
    /// descriptor defines its own (Scan Context's column-shift distance).
    fn distance(&self, a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f32>()
            .sqrt()
    }
}
