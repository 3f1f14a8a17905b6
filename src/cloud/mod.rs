//! Point clouds: the [`PointCloud`] container, dataset readers/writers and pure filters.
//!
//! Everything that turns bytes on disk into points lives here, so that every later stage reads real files through
//! one tested path. Nothing here knows about networks, maps or localization.

pub mod filters;
pub mod format;
pub mod kitti;
pub mod nclt;
pub mod normals;
pub mod pcd;
pub mod ply;
pub mod stats;

pub use format::{CloudFormat, ReadReport, read_cloud, write_cloud};

use nalgebra::{Isometry3, Point3};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Errors while reading or writing point-cloud files. Every variant names the file.
#[derive(Debug, Error)]
pub enum CloudError {
    /// The operating system refused a read or write (not found, permission denied, ...).
    #[error("{path}: {}", crate::errors::io_reason(.source))]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The bytes are not a valid file of the expected format.
    #[error("{path}: {reason}")]
    Malformed { path: PathBuf, reason: String },
    /// The format could not be chosen from the extension.
    #[error("{path}: unknown point-cloud format (extension {ext:?}); pass an explicit format")]
    UnknownFormat { path: PathBuf, ext: String },
    /// A folder where a scan file was expected.
    #[error("{path}: is a directory, not a scan file")]
    IsDirectory { path: PathBuf },
    /// A `.bin` whose size fits neither float32 layout, so its format cannot be guessed.
    #[error(
        "{path}: file of {len} bytes is not a multiple of 16 (kitti) or 12 (xyz32); pass --format"
    )]
    BinSize { path: PathBuf, len: u64 },
    /// The file has no bytes at all.
    #[error("{path}: empty file (0 bytes)")]
    Empty { path: PathBuf },
    /// A value cannot be represented in the target format.
    #[error("{path}: cannot write: {reason}")]
    Unrepresentable { path: PathBuf, reason: String },
}

impl CloudError {
    /// Shorthand for an I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// Shorthand for a malformed-file error on `path`.
    pub fn malformed(path: &Path, reason: impl Into<String>) -> Self {
        Self::Malformed {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}

/// A 3D point cloud: positions in metres (f32) with optional per-point intensity and laser ring.
///
/// Invariant: `intensity` and `ring`, when present, have exactly one entry per point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Point positions in the cloud's frame, metres.
    pub points: Vec<Point3<f32>>,
    /// Return intensity or reflectance, in the source's units.
    pub intensity: Option<Vec<f32>>,
    /// Laser (ring) index of each return.
    pub ring: Option<Vec<u16>>,
}

impl PointCloud {
    /// A cloud of positions only.
    pub fn from_points(points: Vec<Point3<f32>>) -> Self {
        Self {
            points,
            intensity: None,
            ring: None,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The sub-cloud of the given point indices, attributes carried along.
    pub fn select(&self, indices: &[usize]) -> Self {
        Self {
            points: indices.iter().map(|&i| self.points[i]).collect(),
            intensity: self
                .intensity
                .as_ref()
                .map(|v| indices.iter().map(|&i| v[i]).collect()),
            ring: self
                .ring
                .as_ref()
                .map(|v| indices.iter().map(|&i| v[i]).collect()),
        }
    }

    /// Keeps the points for which `keep(index, point)` is true, attributes carried along.
    pub fn filter(&self, mut keep: impl FnMut(usize, &Point3<f32>) -> bool) -> Self {
        let idx: Vec<usize> = self
            .points
            .iter()
            .enumerate()
            .filter(|(i, p)| keep(*i, p))
            .map(|(i, _)| i)
            .collect();
        self.select(&idx)
    }

    /// Drops points with a NaN or infinite coordinate; returns the cleaned cloud and how many were dropped.
    pub fn without_non_finite(&self) -> (Self, usize) {
        let out = self.filter(|_, p| p.iter().all(|v| v.is_finite()));
        let dropped = self.len() - out.len();
        (out, dropped)
    }

    /// The cloud with every point mapped through `pose` (computed in f64).
    pub fn transformed(&self, pose: &Isometry3<f64>) -> Self {
        let points = self
            .points
            .iter()
            .map(|p| {
                let q = pose * Point3::new(p.x as f64, p.y as f64, p.z as f64);
                Point3::new(q.x as f32, q.y as f32, q.z as f32)
            })
            .collect();
        Self {
            points,
            intensity: self.intensity.clone(),
            ring: self.ring.clone(),
        }
    }

    /// Axis-aligned bounds `(min, max)`, or `None` for an empty cloud.
    pub fn bounds(&self) -> Option<(Point3<f32>, Point3<f32>)> {
        let first = *self.points.first()?;
        Some(
            self.points
                .iter()
                .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p))),
        )
    }

    /// Checks the attribute-length invariant.
    pub fn is_consistent(&self) -> bool {
        self.intensity
            .as_ref()
            .is_none_or(|v| v.len() == self.len())
            && self.ring.as_ref().is_none_or(|v| v.len() == self.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn select_filter_and_non_finite() {
        let c = PointCloud {
            points: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(f32::NAN, 0.0, 0.0),
                Point3::new(1.0, 2.0, f32::INFINITY),
                Point3::new(3.0, -1.0, 2.0),
            ],
            intensity: Some(vec![1.0, 2.0, 3.0, 4.0]),
            ring: Some(vec![0, 1, 2, 3]),
        };
        let (clean, dropped) = c.without_non_finite();
        assert_eq!(dropped, 2);
        assert_eq!(clean.intensity, Some(vec![1.0, 4.0]));
        assert_eq!(clean.ring, Some(vec![0, 3]));
        let (lo, hi) = clean.bounds().unwrap();
        assert_eq!(
            (lo, hi),
            (Point3::new(0.0, -1.0, 0.0), Point3::new(3.0, 0.0, 2.0))
        );
        assert!(clean.is_consistent());
        let moved = clean.transformed(&Isometry3::translation(1.0, 0.0, 0.0));
        assert_eq!(moved.points[1], Point3::new(4.0, -1.0, 2.0));
        assert!(PointCloud::default().bounds().is_none());
    }
}
