//! Building a map from mapping drives: a node every `spacing` metres of ground-truth travel on each drive, its
//! global descriptor (the descriptor's own preprocessing on the raw scan) and its cloud for fine registration
//! (range crop, voxel grid, ground removal; [`preprocess_cloud`]). Scans are processed in parallel (rayon); the
//! result is an owned [`MapData`] in drive order, independent of the thread count.

use super::{MapData, MapError, MapMeta, MapNode, Preprocess, encode_cloud};
use crate::cloud::PointCloud;
use crate::cloud::filters::{PlaneRansacParams, crop_range, remove_ground, voxel_downsample};
use crate::geometry::{Pose, yaw_of};
use crate::net::descriptor::PlaceDescriptor;
use rayon::prelude::*;
use std::path::Path;

/// Map build options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BuildOptions {
    /// Ground-truth travel between nodes on a drive, metres.
    pub spacing: f64,
    /// Preprocessing of the stored node clouds.
    pub preprocess: Preprocess,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            spacing: 1.0,
            preprocess: Preprocess::default(),
        }
    }
}

impl BuildOptions {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), MapError> {
        let p = &self.preprocess;
        let bad = |name, reason: String| Err(MapError::InvalidOption { name, reason });
        if !(self.spacing.is_finite() && self.spacing > 0.0) {
            return bad(
                "spacing",
                format!("{} m is not a positive distance", self.spacing),
            );
        }
        if !(p.voxel.is_finite() && p.voxel > 0.0) {
            return bad("voxel", format!("{} m is not a positive size", p.voxel));
        }
        if !(p.min_range >= 0.0 && p.max_range > p.min_range && p.max_range <= 327.0) {
            return bad(
                "range",
                format!(
                    "[{}, {}) m must satisfy 0 ≤ min < max ≤ 327",
                    p.min_range, p.max_range
                ),
            );
        }
        if !(p.ground_threshold >= 0.0 && p.ground_threshold.is_finite()) {
            return bad("ground-threshold", format!("{} m", p.ground_threshold));
        }
        Ok(())
    }
}

/// Indices of the poses where a node goes: the first, then each one at least `spacing` metres of planar travel
/// after the previous node.
pub fn select_nodes(poses: &[Pose], spacing: f64) -> Vec<usize> {
    let mut out = Vec::new();
    let mut acc = 0.0;
    for (i, p) in poses.iter().enumerate() {
        if i == 0 {
            out.push(0);
            continue;
        }
        acc += (p.translation.vector - poses[i - 1].translation.vector)
            .xy()
            .norm();
        if acc >= spacing {
            out.push(i);
            // Carry the remainder so nodes average `spacing` apart (scans rarely fall exactly on it).
            acc = (acc - spacing).min(spacing);
        }
    }
    out
}

/// The cloud stored for fine registration: range crop, voxel downsampling, ground removal (seeded RANSAC).
pub fn preprocess_cloud(cloud: &PointCloud, p: &Preprocess) -> PointCloud {
    let cropped = crop_range(cloud, p.min_range, p.max_range);
    let down = voxel_downsample(&cropped, p.voxel);
    if p.ground_threshold > 0.0 {
        remove_ground(
            &down,
            &PlaneRansacParams {
                distance_threshold: p.ground_threshold,
                iterations: p.ground_iterations.max(1),
                seed: 0,
            },
        )
        .0
    } else {
        down
    }
}

/// Builds a map from `sessions` (folder names under `dataset`); `tick` is called once per processed node.
pub fn build_map(
    dataset: &Path,
    sessions: &[String],
    descriptor: &dyn PlaceDescriptor,
    weights_id: &str,
    opts: &BuildOptions,
    tick: &(dyn Fn() + Sync),
) -> Result<MapData, MapError> {
    opts.validate()?;
    let mut opened = Vec::new();
    for name in sessions {
        let s = crate::dataset::open(&dataset.join(name))?;
        let idx = select_nodes(&s.ground_truth, opts.spacing);
        opened.push((s, idx));
    }
    let jobs: Vec<(usize, usize)> = opened
        .iter()
        .enumerate()
        .flat_map(|(d, (_, idx))| idx.iter().map(move |&i| (d, i)))
        .collect();
    if jobs.is_empty() {
        return Err(MapError::NoNodes {
            sessions: sessions.to_vec(),
        });
    }
    type Job = (MapNode, Vec<f32>, Vec<i16>);
    let results: Vec<Result<Job, MapError>> = jobs
        .par_iter()
        .map(|&(d, i)| {
            let (s, _) = &opened[d];
            let cloud = s.read_scan(i)?;
            let gt = &s.ground_truth[i];
            let desc = descriptor
                .describe_mapped(&cloud, yaw_of(gt))
                .map_err(|e| MapError::Describe {
                    session: s.name.clone(),
                    index: i,
                    source: e,
                })?;
            let (cm, _) = encode_cloud(&preprocess_cloud(&cloud, &opts.preprocess));
            let [_, _, _, roll, pitch, _] = crate::geometry::xyz_rpy_from_pose(gt);
            let node = MapNode {
                x: gt.translation.x,
                y: gt.translation.y,
                z: gt.translation.z,
                yaw: yaw_of(gt),
                roll,
                pitch,
                drive: d as u32,
                stamp_ns: s.scans[i].stamp_ns,
            };
            tick();
            Ok((node, desc, cm))
        })
        .collect();
    let dim = descriptor.dim();
    let mut data = MapData {
        meta: MapMeta {
            weights_id: weights_id.to_string(),
            descriptor_kind: descriptor.kind(),
            spacing: opts.spacing,
            preprocess: opts.preprocess,
            drives: opened.iter().map(|(s, _)| s.name.clone()).collect(),
            fine_calibration: None,
        },
        nodes: Vec::with_capacity(jobs.len()),
        descriptor_dim: dim,
        descriptors: Vec::with_capacity(jobs.len() * dim),
        cloud_offsets: vec![0],
        cloud_points: Vec::new(),
    };
    for r in results {
        let (node, desc, cm) = r?;
        data.nodes.push(node);
        data.descriptors.extend_from_slice(&desc);
        data.cloud_points.extend_from_slice(&cm);
        data.cloud_offsets.push(data.cloud_points.len() as u64 / 3);
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xy_yaw;

    #[test]
    fn nodes_every_spacing_metres() {
        let poses: Vec<Pose> = (0..=20)
            .map(|i| pose_from_xy_yaw(i as f64 * 0.25, 0.0, 0.0))
            .collect();
        // Travel 0.25 m per step: a node every 4 steps.
        assert_eq!(select_nodes(&poses, 1.0), vec![0, 4, 8, 12, 16, 20]);
        // 0.625 m steps: 1.25 → node (carry 0.25), 0.875, 1.5 → node (carry 0.5), 1.125 → node.
        let poses: Vec<Pose> = (0..=5)
            .map(|i| pose_from_xy_yaw(i as f64 * 0.625, 0.0, 0.0))
            .collect();
        assert_eq!(select_nodes(&poses, 1.0), vec![0, 2, 4, 5]);
        assert_eq!(select_nodes(&[], 1.0), Vec::<usize>::new());
        let bad = BuildOptions {
            spacing: 0.0,
            ..BuildOptions::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(MapError::InvalidOption {
                name: "spacing",
                ..
            })
        ));
    }
}
