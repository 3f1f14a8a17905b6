//! The registration variants as compositions of the building blocks: [`Method`] names them, [`PipelineConfig`]
//! holds every setting (each with a default), [`register_clouds`] runs a variant on two clouds and
//! [`register_features`] runs "caller's features → matching → RANSAC → optional ICP polish" (the shape the
//! deep-local-feature variants take: the network supplies points in metres and an n × d feature matrix).
//!
//! Composition only: no file I/O, no network, no choice of initial guesses.

use super::fpfh::{FpfhParams, compute_fpfh};
use super::icp::{CoarseIcp, IcpParams, IcpTarget, point_to_plane};
use super::matching::{MatchParams, match_features};
use super::ransac::{RansacParams, ransac};
use super::{
    FailureReason, Features, Registration, RegistrationError, StageTimings, check_points, ms_since,
};
use crate::cloud::PointCloud;
use crate::cloud::filters::voxel_downsample;
use crate::cloud::normals::{NormalParams, estimate_normals};
use nalgebra::{Isometry3, Point3};
use serde::Serialize;
use std::fmt;
use std::str::FromStr;
use std::time::Instant;

/// A registration variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum Method {
    /// Point-to-plane ICP from an initial guess.
    Icp,
    /// FPFH features → mutual matching → RANSAC, no initial guess.
    Fpfh,
    /// `Fpfh`, then ICP from its result.
    FpfhIcp,
    /// Deep local features (supplied by the caller) → matching → RANSAC.
    Dlf,
    /// `Dlf`, then ICP from its result.
    DlfIcp,
}

impl Method {
    /// Every variant, in CLI order.
    pub const ALL: [Method; 5] = [
        Method::Icp,
        Method::Fpfh,
        Method::FpfhIcp,
        Method::Dlf,
        Method::DlfIcp,
    ];

    /// The CLI / config name (`icp`, `fpfh`, `fpfh+icp`, `dlf`, `dlf+icp`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Icp => "icp",
            Self::Fpfh => "fpfh",
            Self::FpfhIcp => "fpfh+icp",
            Self::Dlf => "dlf",
            Self::DlfIcp => "dlf+icp",
        }
    }

    /// True for the variants that end with an ICP polish (or are ICP).
    pub fn uses_icp(self) -> bool {
        matches!(self, Self::Icp | Self::FpfhIcp | Self::DlfIcp)
    }

    /// True for the variants that need no initial guess (feature matching + RANSAC first).
    pub fn is_global(self) -> bool {
        matches!(self, Self::Dlf | Self::DlfIcp | Self::Fpfh | Self::FpfhIcp)
    }

    /// True for the variants whose features come from the network (the caller).
    pub fn needs_network(self) -> bool {
        matches!(self, Self::Dlf | Self::DlfIcp)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| {
                format!("unknown method {s:?}; expected icp, fpfh, fpfh+icp, dlf or dlf+icp")
            })
    }
}

/// Every setting of the pipeline. [`PipelineConfig::for_voxel`] derives the feature settings from one voxel size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PipelineConfig {
    /// Voxel size (metres) both clouds are downsampled to before ICP; 0 keeps every point.
    pub icp_voxel: f32,
    /// Voxel size (metres) for the feature clouds (FPFH).
    pub feature_voxel: f32,
    /// Normals of the feature clouds.
    pub feature_normals: NormalParams,
    /// FPFH neighbourhood.
    pub fpfh: FpfhParams,
    /// Feature matching.
    pub matching: MatchParams,
    /// RANSAC.
    pub ransac: RansacParams,
    /// ICP (also its target normals).
    pub icp: IcpParams,
    /// Optional coarse ICP stage before `icp` (both for `icp` and for the polish after RANSAC).
    pub coarse: Option<CoarseIcp>,
}

impl PipelineConfig {
    /// Settings for scans downsampled to `voxel` for ICP: features on a 1.5 × coarser grid (normals within
    /// 2 feature voxels, FPFH within 5), RANSAC threshold 1.5 feature voxels, default ICP.
    pub fn for_voxel(voxel: f32) -> Self {
        let fv = 1.5 * voxel;
        Self {
            icp_voxel: voxel,
            feature_voxel: fv,
            feature_normals: NormalParams {
                k: 30,
                radius: Some(2.0 * fv),
                viewpoint: Point3::origin(),
            },
            fpfh: FpfhParams::for_voxel(fv),
            matching: MatchParams::default(),
            ransac: RansacParams::with_threshold(1.5 * fv as f64),
            icp: IcpParams::default(),
            coarse: Some(CoarseIcp::default()),
        }
    }

    /// The MCL-DLF reference's settings: single-stage ICP as [`IcpParams::reference`] on clouds downsampled to
    /// `voxel`, and Open3D-default RANSAC with a 1 m threshold and no refit.
    pub fn reference(voxel: f32) -> Self {
        Self {
            icp: IcpParams::reference(),
            coarse: None,
            ransac: RansacParams::open3d(1.0),
            ..Self::for_voxel(voxel)
        }
    }
}

impl Default for PipelineConfig {
    /// [`PipelineConfig::for_voxel`] with 0.3 m.
    fn default() -> Self {
        Self::for_voxel(0.3)
    }
}

fn downsample(cloud: &PointCloud, voxel: f32) -> PointCloud {
    let (finite, _) = cloud.without_non_finite();
    if voxel > 0.0 {
        voxel_downsample(&finite, voxel)
    } else {
        finite
    }
}

/// FPFH features of a cloud on the feature grid; points without a normal are left out.
pub fn fpfh_features(
    cloud: &PointCloud,
    cfg: &PipelineConfig,
) -> Result<Features, RegistrationError> {
    let ds = downsample(cloud, cfg.feature_voxel);
    check_points("feature cloud", &ds.points, 3)?;
    let normals = estimate_normals(&ds, &cfg.feature_normals);
    let keep: Vec<usize> = (0..ds.len())
        .filter(|&i| normals.normals[i].norm_squared() > 0.5)
        .collect();
    let pts: Vec<Point3<f32>> = keep.iter().map(|&i| ds.points[i]).collect();
    let nrm: Vec<_> = keep.iter().map(|&i| normals.normals[i]).collect();
    if pts.len() < 3 {
        return Err(RegistrationError::failed(FailureReason::DegenerateSample));
    }
    compute_fpfh(&pts, &nrm, &cfg.fpfh)
}

/// ICP polish inputs for [`register_features`]: the source points (own frame) and a prepared target.
#[derive(Debug, Clone, Copy)]
pub struct Polish<'a> {
    /// Source points for ICP.
    pub source: &'a [Point3<f32>],
    /// Prepared ICP target.
    pub target: &'a IcpTarget,
    /// ICP settings.
    pub params: &'a IcpParams,
    /// Optional coarse stage run first: its source points, its target and its settings.
    pub coarse: Option<(&'a [Point3<f32>], &'a IcpTarget, IcpParams)>,
}

/// Runs the optional coarse stage, then the fine one, from `init`.
fn run_icp(
    p: &Polish<'_>,
    init: &Isometry3<f64>,
) -> Result<super::icp::IcpResult, RegistrationError> {
    let start = match &p.coarse {
        Some((src, tgt, params)) => point_to_plane(src, tgt, init, params)?.transform,
        None => *init,
    };
    point_to_plane(p.source, p.target, &start, p.params)
}

/// The source side of ICP prepared once: the cloud downsampled to the ICP grid and, when the schedule has a coarse
/// stage, to the coarse grid.
#[derive(Debug, Clone)]
pub struct IcpSource {
    /// Points on the ICP grid.
    pub fine: Vec<Point3<f32>>,
    /// Points on the coarse-stage grid.
    pub coarse: Option<Vec<Point3<f32>>>,
}

impl IcpSource {
    /// Downsamples `cloud` (non-finite points dropped) as `cfg` says.
    pub fn new(cloud: &PointCloud, cfg: &PipelineConfig) -> Result<Self, RegistrationError> {
        let fine = downsample(cloud, cfg.icp_voxel).points;
        check_points("downsampled source", &fine, 3)?;
        let coarse = match &cfg.coarse {
            Some(c) => {
                let cs = downsample(cloud, c.voxel).points;
                check_points("coarse source", &cs, 3)?;
                Some(cs)
            }
            None => None,
        };
        Ok(Self { fine, coarse })
    }
}

/// The target side of ICP prepared once (a map node's, reused for every query): normals and k-d trees of the
/// ICP grid and of the coarse-stage grid.
#[derive(Debug)]
pub struct IcpTargets {
    /// Target on the ICP grid.
    pub fine: IcpTarget,
    /// Coarse-stage target and settings.
    pub coarse: Option<(IcpTarget, IcpParams)>,
}

impl IcpTargets {
    /// Downsamples `cloud` and estimates normals as `cfg` says.
    pub fn new(cloud: &PointCloud, cfg: &PipelineConfig) -> Result<Self, RegistrationError> {
        let fine = IcpTarget::new(&downsample(cloud, cfg.icp_voxel), &cfg.icp.normals)?;
        let coarse = match &cfg.coarse {
            Some(c) => {
                let params = c.params(&cfg.icp);
                Some((
                    IcpTarget::new(&downsample(cloud, c.voxel), &params.normals)?,
                    params,
                ))
            }
            None => None,
        };
        Ok(Self { fine, coarse })
    }
}

impl<'a> Polish<'a> {
    /// The polish of prepared source and target with `cfg`'s ICP settings; a coarse stage runs only when both
    /// sides have one.
    pub fn prepared(
        source: &'a IcpSource,
        target: &'a IcpTargets,
        cfg: &'a PipelineConfig,
    ) -> Self {
        Self {
            source: &source.fine,
            target: &target.fine,
            params: &cfg.icp,
            coarse: match (&source.coarse, &target.coarse) {
                (Some(s), Some((t, p))) => Some((s.as_slice(), t, *p)),
                _ => None,
            },
        }
    }
}

/// ICP alone on prepared inputs from `init` (`T_target_source` guess); timings cover the ICP stages only.
pub fn register_icp(
    polish: &Polish<'_>,
    init: &Isometry3<f64>,
) -> Result<Registration, RegistrationError> {
    let t = Instant::now();
    let r = run_icp(polish, init)?;
    let ms = ms_since(t);
    Ok(Registration {
        transform: r.transform,
        fitness: r.fitness,
        rmse: r.rmse,
        inliers: r.inliers,
        iterations: r.iterations,
        correspondences: 0,
        timings: StageTimings {
            icp_ms: ms,
            total_ms: ms,
            ..StageTimings::default()
        },
    })
}

/// Caller's features → mutual matching → RANSAC → optional ICP polish. Stage timings cover matching, RANSAC and
/// ICP only (features and preprocessing are the caller's).
pub fn register_features(
    source: &Features,
    target: &Features,
    matching: &MatchParams,
    ransac_params: &RansacParams,
    polish: Option<Polish<'_>>,
) -> Result<Registration, RegistrationError> {
    let t0 = Instant::now();
    let mut timings = StageTimings::default();
    check_points("source features", source.points(), 3)?;
    check_points("target features", target.points(), 3)?;
    let t = Instant::now();
    let matches = match_features(source, target, matching)?;
    timings.matching_ms = ms_since(t);
    if matches.len() < 3 {
        return Err(RegistrationError::failed(
            FailureReason::TooFewCorrespondences {
                got: matches.len(),
                need: 3,
            },
        ));
    }
    let src: Vec<Point3<f64>> = matches
        .iter()
        .map(|m| source.points()[m.source as usize].cast())
        .collect();
    let dst: Vec<Point3<f64>> = matches
        .iter()
        .map(|m| target.points()[m.target as usize].cast())
        .collect();
    let t = Instant::now();
    let r = ransac(&src, &dst, ransac_params)?;
    timings.ransac_ms = ms_since(t);
    let mut out = Registration {
        transform: r.transform,
        fitness: r.fitness,
        rmse: r.rmse,
        inliers: r.inliers.len(),
        iterations: r.iterations,
        correspondences: matches.len(),
        timings,
    };
    if let Some(p) = polish {
        let t = Instant::now();
        let icp = run_icp(&p, &out.transform)?;
        out.timings.icp_ms = ms_since(t);
        out.transform = icp.transform;
        out.fitness = icp.fitness;
        out.rmse = icp.rmse;
        out.inliers = icp.inliers;
        out.iterations = icp.iterations;
    }
    out.timings.total_ms = ms_since(t0);
    Ok(out)
}

/// Runs `method` on two clouds (see the module documentation). `init` (`T_target_source` guess) is required by
/// `icp` and ignored by the others; `dlf` / `dlf+icp` need network features and give `MissingInput` here (use
/// [`register_features`]).
pub fn register_clouds(
    source: &PointCloud,
    target: &PointCloud,
    method: Method,
    init: Option<&Isometry3<f64>>,
    cfg: &PipelineConfig,
) -> Result<Registration, RegistrationError> {
    let t0 = Instant::now();
    if method.needs_network() {
        return Err(RegistrationError::MissingInput {
            method: method.name(),
            what: "network local features (use register_features)",
        });
    }
    if method == Method::Icp && init.is_none() {
        return Err(RegistrationError::MissingInput {
            method: method.name(),
            what: "an initial guess",
        });
    }
    check_points("source cloud", &source.points, 3)?;
    check_points("target cloud", &target.points, 3)?;
    let mut timings = StageTimings::default();
    let prepared = if method.uses_icp() {
        let t = Instant::now();
        let src = IcpSource::new(source, cfg)?;
        let tgt = IcpTargets::new(target, cfg)?;
        timings.preprocess_ms = ms_since(t);
        Some((src, tgt))
    } else {
        None
    };
    let polish = prepared.as_ref().map(|(s, t)| Polish::prepared(s, t, cfg));
    let mut out = match method {
        Method::Icp => {
            let p = polish.ok_or(RegistrationError::MissingInput {
                method: "icp",
                what: "a prepared target",
            })?;
            let guess = init.copied().unwrap_or_else(Isometry3::identity);
            let mut r = register_icp(&p, &guess)?;
            r.timings.preprocess_ms = timings.preprocess_ms;
            r
        }
        _ => {
            let t = Instant::now();
            let fs = fpfh_features(source, cfg)?;
            let ft = fpfh_features(target, cfg)?;
            let features_ms = ms_since(t);
            let mut r = register_features(&fs, &ft, &cfg.matching, &cfg.ransac, polish)?;
            r.timings.features_ms = features_ms;
            r.timings.preprocess_ms = timings.preprocess_ms;
            r
        }
    };
    out.timings.total_ms = ms_since(t0);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_names_round_trip() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>(), Ok(m));
        }
        assert!("gicp".parse::<Method>().is_err());
    }

    #[test]
    fn missing_inputs_are_errors() {
        let c = PointCloud::from_points(vec![Point3::origin(); 10]);
        let cfg = PipelineConfig::default();
        assert!(matches!(
            register_clouds(&c, &c, Method::Icp, None, &cfg),
            Err(RegistrationError::MissingInput { .. })
        ));
        assert!(matches!(
            register_clouds(&c, &c, Method::Dlf, None, &cfg),
            Err(RegistrationError::MissingInput { .. })
        ));
        let two = PointCloud::from_points(vec![Point3::origin(); 2]);
        assert!(matches!(
            register_clouds(&two, &c, Method::Fpfh, None, &cfg),
            Err(RegistrationError::TooFewPoints { .. })
        ));
    }
}
