//! From a sensor-frame cloud to network input, as the reference `filter_pcd` + `sparse_quantize`
//! (docs/minkunext.md §4.2–4.4): range crop, optional normalisation, voxel downsampling, RANSAC ground removal
//! and quantisation. [`MinkUNeXtDescriptor`] is the MinkUNeXt [`PlaceDescriptor`] (global path) and also gives
//! local features (registration path).
//!
//! Reuses `cloud::filters`; no network arithmetic and no file I/O here.

use super::NetError;
use super::descriptor::{DescriptorKind, Orientation, PlaceDescriptor};
use super::infer::FastNet;
use super::minkunext::{LocalFeatures, MinkUNeXt, Mode, Output, SparseInput};
use crate::cloud::PointCloud;
use crate::cloud::filters::{
    PlaneRansacParams, crop_range, normalize_fixed_scale, normalize_unit_ball, remove_ground,
    voxel_downsample,
};
use crate::sparse::quantize;
use nalgebra::Point3;
use std::sync::OnceLock;

/// Fewest points left after preprocessing that the network is run on.
pub const MIN_POINTS: usize = 8;

/// How the global path normalises a cropped cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Normalization {
    /// The reference code: subtract the centroid, divide by the largest radius (unit ball).
    UnitBall,
    /// The paper text: divide by a fixed scale (metres), no centring.
    FixedScale(f32),
    /// No normalisation (metric coordinates).
    None,
}

/// Preprocessing of the global-descriptor path. Defaults are the reference's (`MonteCarlo.calculate_descriptor`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlobalPreprocess {
    /// Keep points with range < this, metres.
    pub max_range: f32,
    /// Normalisation after the crop.
    pub normalization: Normalization,
    /// Voxel-downsampling size, in the units after normalisation.
    pub voxel: f32,
    /// Ground-plane RANSAC inlier threshold, same units; ≤ 0 disables ground removal.
    pub ground_threshold: f32,
    /// RANSAC iterations.
    pub ground_iterations: usize,
    /// RANSAC seed.
    pub seed: u64,
    /// Quantisation size of the sparse grid, same units.
    pub quantization: f64,
}

impl Default for GlobalPreprocess {
    fn default() -> Self {
        Self {
            max_range: 50.0,
            normalization: Normalization::UnitBall,
            voxel: 0.006,
            ground_threshold: 0.001,
            ground_iterations: 1000,
            seed: 0,
            quantization: 0.01,
        }
    }
}

impl GlobalPreprocess {
    /// The paper-text variant: fixed-scale normalisation by the crop radius instead of the unit ball.
    pub fn paper_text() -> Self {
        Self {
            normalization: Normalization::FixedScale(50.0),
            ..Self::default()
        }
    }
}

/// Preprocessing of the local-feature (registration) path: no normalisation. Defaults per docs §4.2/4.4 (NCLT).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalPreprocess {
    /// Keep points with range < this, metres.
    pub max_range: f32,
    /// Voxel-downsampling size, metres (0.1 NCLT, 0.25 UMH/ARVC).
    pub voxel: f32,
    /// Ground-plane threshold, metres; ≤ 0 disables ground removal.
    pub ground_threshold: f32,
    /// RANSAC iterations.
    pub ground_iterations: usize,
    /// RANSAC seed.
    pub seed: u64,
    /// Quantisation size, metres.
    pub quantization: f64,
}

impl Default for LocalPreprocess {
    fn default() -> Self {
        Self {
            max_range: 50.0,
            voxel: 0.1,
            ground_threshold: 0.1,
            ground_iterations: 200,
            seed: 0,
            quantization: 0.01,
        }
    }
}

fn check_input(cloud: &PointCloud) -> Result<(), NetError> {
    if cloud.is_empty() {
        return Err(NetError::EmptyCloud);
    }
    let bad = cloud
        .points
        .iter()
        .filter(|p| !p.coords.iter().all(|v| v.is_finite()))
        .count();
    if bad > 0 {
        return Err(NetError::NonFinite { count: bad });
    }
    Ok(())
}

fn filter(
    cloud: &PointCloud,
    max_range: f32,
    norm: Normalization,
    voxel: f32,
    ground: f32,
    iterations: usize,
    seed: u64,
) -> Result<PointCloud, NetError> {
    check_input(cloud)?;
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(NetError::BadParameter(format!(
            "voxel size must be positive, got {voxel}"
        )));
    }
    let c = crop_range(cloud, 0.0, max_range);
    if c.len() < MIN_POINTS {
        return Err(NetError::TooFewPoints {
            got: c.len(),
            need: MIN_POINTS,
        });
    }
    let c = match norm {
        Normalization::UnitBall => normalize_unit_ball(&c).0,
        Normalization::FixedScale(s) if s > 0.0 && s.is_finite() => normalize_fixed_scale(&c, s),
        Normalization::FixedScale(s) => {
            return Err(NetError::BadParameter(format!(
                "normalisation scale must be positive, got {s}"
            )));
        }
        Normalization::None => c,
    };
    let c = voxel_downsample(&c, voxel);
    let c = if ground > 0.0 {
        let params = PlaneRansacParams {
            distance_threshold: ground,
            iterations,
            seed,
        };
        remove_ground(&c, &params).0
    } else {
        c
    };
    if c.len() < MIN_POINTS {
        return Err(NetError::TooFewPoints {
            got: c.len(),
            need: MIN_POINTS,
        });
    }
    Ok(c)
}

fn voxel_coords(cloud: &PointCloud, q: f64) -> Result<Vec<[i32; 3]>, NetError> {
    let pts: Vec<[f64; 3]> = cloud
        .points
        .iter()
        .map(|p| [p.x as f64, p.y as f64, p.z as f64])
        .collect();
    quantized(&pts, q)
}

fn quantized(pts: &[[f64; 3]], q: f64) -> Result<Vec<[i32; 3]>, NetError> {
    Ok(quantize(pts, q, 0)?
        .coords
        .iter()
        .map(|c| [c[1], c[2], c[3]])
        .collect())
}

impl GlobalPreprocess {
    /// The unique stride-1 voxel coordinates of a cloud, after the whole global preprocessing.
    pub fn voxelize(&self, cloud: &PointCloud) -> Result<Vec<[i32; 3]>, NetError> {
        voxel_coords(&self.filtered(cloud)?, self.quantization)
    }

    /// Every step of the global preprocessing but the quantisation (crop, normalisation, voxel
    /// downsampling, ground removal): the cloud in normalised units. Training caches this.
    pub fn filtered(&self, cloud: &PointCloud) -> Result<PointCloud, NetError> {
        filter(
            cloud,
            self.max_range,
            self.normalization,
            self.voxel,
            self.ground_threshold,
            self.ground_iterations,
            self.seed,
        )
    }

    /// The voxel coordinates of a [`Self::filtered`] cloud turned by `yaw` radians about z.
    pub fn quantize_turned(
        &self,
        filtered: &PointCloud,
        yaw: f64,
    ) -> Result<Vec<[i32; 3]>, NetError> {
        if yaw == 0.0 {
            return voxel_coords(filtered, self.quantization);
        }
        let (s, c) = yaw.sin_cos();
        let pts: Vec<[f64; 3]> = filtered
            .points
            .iter()
            .map(|p| {
                let (x, y) = (p.x as f64, p.y as f64);
                [c * x - s * y, s * x + c * y, p.z as f64]
            })
            .collect();
        quantized(&pts, self.quantization)
    }
}

impl LocalPreprocess {
    /// The unique stride-1 voxel coordinates of a cloud, after the registration preprocessing.
    pub fn voxelize(&self, cloud: &PointCloud) -> Result<Vec<[i32; 3]>, NetError> {
        let c = filter(
            cloud,
            self.max_range,
            Normalization::None,
            self.voxel,
            self.ground_threshold,
            self.ground_iterations,
            self.seed,
        )?;
        voxel_coords(&c, self.quantization)
    }
}

/// MinkUNeXt as a place descriptor: the network plus both preprocessing paths.
///
/// Global descriptors use the graph-free [`FastNet`], a snapshot of `model`'s weights taken on first use; call
/// [`MinkUNeXtDescriptor::reload_weights`] after changing `model`'s parameters.
#[derive(Debug)]
pub struct MinkUNeXtDescriptor {
    /// The network (local features run on it directly).
    pub model: MinkUNeXt,
    fast: OnceLock<FastNet>,
    /// Global-descriptor preprocessing.
    pub global: GlobalPreprocess,
    /// Local-feature preprocessing.
    pub local: LocalPreprocess,
    /// How the global descriptor treats the heading (from the weights' metadata).
    pub orientation: Orientation,
}

impl MinkUNeXtDescriptor {
    /// Wraps a model with the reference preprocessing defaults.
    pub fn new(model: MinkUNeXt) -> Self {
        Self {
            model,
            fast: OnceLock::new(),
            global: GlobalPreprocess::default(),
            local: LocalPreprocess::default(),
            orientation: Orientation::Learned,
        }
    }

    /// The same descriptor with another orientation.
    pub fn with_orientation(mut self, orientation: Orientation) -> Self {
        self.orientation = orientation;
        self
    }

    /// Descriptors of one cloud turned by each of `yaws` (radians), preprocessed once, in one batched forward.
    pub fn describe_turned(
        &self,
        cloud: &PointCloud,
        yaws: &[f64],
    ) -> Result<Vec<Vec<f32>>, NetError> {
        let filtered = self.global.filtered(cloud)?;
        let coords = yaws
            .iter()
            .map(|&y| self.global.quantize_turned(&filtered, y))
            .collect::<Result<Vec<_>, _>>()?;
        let input = SparseInput::from_clouds(&coords)?;
        self.fast_net()?.descriptors(&input)
    }

    /// Descriptors of several clouds in one batched forward.
    pub fn describe_batch(&self, clouds: &[PointCloud]) -> Result<Vec<Vec<f32>>, NetError> {
        let coords = clouds
            .iter()
            .map(|c| self.global.voxelize(c))
            .collect::<Result<Vec<_>, _>>()?;
        let input = SparseInput::from_clouds(&coords)?;
        self.fast_net()?.descriptors(&input)
    }

    /// The inference snapshot of the weights (built on first use).
    pub fn fast_net(&self) -> Result<&FastNet, NetError> {
        if let Some(f) = self.fast.get() {
            return Ok(f);
        }
        let f = FastNet::new(&self.model)?;
        Ok(self.fast.get_or_init(|| f))
    }

    /// Drops the inference snapshot so the next descriptor uses `model`'s current weights.
    pub fn reload_weights(&mut self) {
        self.fast = OnceLock::new();
    }

    /// Per-voxel features of the named layer (e.g. `convtr5p8s2`, `bntr5`, `relu7`, `convtr4p16s2`, `bntr4`),
    /// computed with the registration preprocessing and only as far as that layer.
    pub fn local_features(
        &self,
        cloud: &PointCloud,
        layer: &str,
    ) -> Result<LocalFeatures, NetError> {
        let coords = self.local.voxelize(cloud)?;
        let input = SparseInput::from_clouds(&[coords])?;
        let (level, features, dim) = self.fast_net()?.layer(&input, layer)?;
        Ok(LocalFeatures {
            coords_m: metres(&input, level, self.local.quantization),
            features,
            dim,
        })
    }
}

/// Local features of a layer for already-quantised coordinates (grid size `q` metres), through the candle
/// eval-mode forward (the reference for the fast path used by [`MinkUNeXtDescriptor::local_features`]).
pub fn local_features_of(
    model: &MinkUNeXt,
    coords: &[[i32; 3]],
    layer: &str,
    q: f64,
) -> Result<LocalFeatures, NetError> {
    let input = SparseInput::from_clouds(&[coords.to_vec()])?;
    let Output::Layer { level, features } = model.forward_until(&input, layer, Mode::Eval)? else {
        return Err(NetError::UnknownLayer {
            name: layer.to_string(),
            known: "a layer before the GeM output".into(),
        });
    };
    let dim = features.dim(1)?;
    let features = features.flatten_all()?.to_vec1::<f32>()?;
    Ok(LocalFeatures {
        coords_m: metres(&input, level, q),
        features,
        dim,
    })
}

fn metres(input: &SparseInput, level: usize, q: f64) -> Vec<Point3<f32>> {
    input.pyramid.levels[level]
        .coords
        .iter()
        .map(|c| {
            Point3::new(
                (c[1] as f64 * q) as f32,
                (c[2] as f64 * q) as f32,
                (c[3] as f64 * q) as f32,
            )
        })
        .collect()
}

impl PlaceDescriptor for MinkUNeXtDescriptor {
    fn kind(&self) -> DescriptorKind {
        DescriptorKind::Minkunext
    }

    fn dim(&self) -> usize {
        self.model.config.out_dim()
    }

    fn describe(&self, cloud: &PointCloud) -> Result<Vec<f32>, NetError> {
        match self.orientation {
            Orientation::Learned => {
                let mut v = self.describe_batch(std::slice::from_ref(cloud))?;
                v.pop().ok_or(NetError::EmptyCloud)
            }
            o @ Orientation::NorthUp { .. } => {
                Ok(self.describe_turned(cloud, &o.query_yaws())?.concat())
            }
        }
    }

    fn query_vectors(&self) -> usize {
        self.orientation.query_yaws().len()
    }

    fn describe_mapped(
        &self,
        cloud: &PointCloud,
        yaw_map_sensor: f64,
    ) -> Result<Vec<f32>, NetError> {
        match self.orientation {
            Orientation::Learned => self.describe(cloud),
            Orientation::NorthUp { .. } => {
                let mut v = self.describe_turned(cloud, &[yaw_map_sensor])?;
                v.pop().ok_or(NetError::EmptyCloud)
            }
        }
    }
}
