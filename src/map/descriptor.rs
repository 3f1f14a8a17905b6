//! The one place where a global descriptor is constructed from the command line's choices (`--descriptor`,
//! `--weights`), together with the weights id that maps record and check. Map building, `eval` and the daemon all
//! call [`build_descriptor`], so a map is always queried with the descriptor it was built with.

use super::MapError;
use crate::cloud::PointCloud;
use crate::net::NetError;
use crate::net::descriptor::{DescriptorKind, PlaceDescriptor};
use crate::net::scancontext::{BeamPattern, HeightReference, ScanContext, ScanContextConfig};
use std::path::Path;
use std::sync::Arc;

/// Parses a `--descriptor` value.
pub fn parse_kind(name: &str) -> Result<DescriptorKind, MapError> {
    match name.to_ascii_lowercase().as_str() {
        "minkunext" => Ok(DescriptorKind::Minkunext),
        "scancontext" | "scan-context" => Ok(DescriptorKind::Scancontext),
        other => Err(MapError::Descriptor {
            kind: other.to_string(),
            reason: "unknown descriptor (expected minkunext or scancontext)".into(),
        }),
    }
}

/// Harmonics per ring kept by [`ScanContextSpectrum`].
pub const SPECTRUM_HARMONICS: usize = 8;

/// The weights id of a Scan Context configuration (it has no weights: the id names its parameters, and a beam
/// pattern as `-beams{lower}to{upper}x{count}z{origin_z}`).
pub fn scancontext_id(c: &ScanContextConfig) -> String {
    // Heights from the origin: `-h{offset}` (the maps built before heights from the ground); from the ground:
    // `-g{offset}`.
    let reference = match c.heights {
        HeightReference::Origin => 'h',
        HeightReference::Ground => 'g',
    };
    let mut id = format!(
        "scancontext-fft{}-r{}-s{}-m{}-{reference}{}",
        SPECTRUM_HARMONICS, c.rings, c.sectors, c.max_radius, c.sensor_height
    );
    if let Some(b) = c.beams {
        id.push_str(&format!(
            "-beams{}to{}x{}z{}",
            b.lower_deg, b.upper_deg, b.count, b.origin_z
        ));
    }
    id
}

/// Reads `{lower}to{upper}x{count}z{origin_z}`.
fn parse_beams(text: &str) -> Option<BeamPattern> {
    let (lower, rest) = text.split_once("to")?;
    let (upper, rest) = rest.split_once('x')?;
    let (count, origin_z) = rest.split_once('z')?;
    Some(BeamPattern {
        lower_deg: lower.parse().ok()?,
        upper_deg: upper.parse().ok()?,
        count: count.parse().ok()?,
        origin_z: origin_z.parse().ok()?,
    })
}

/// The Scan Context configuration that a map's descriptor id names: the defaults with the id's beam pattern.
/// An id this build does not produce from that configuration (other bins, say) is an error that names both.
pub fn scancontext_config_of(id: &str) -> Result<ScanContextConfig, MapError> {
    let bad = |reason: String| MapError::Descriptor {
        kind: "scancontext".into(),
        reason,
    };
    let mut config = ScanContextConfig::default();
    // The heights' reference and offset, up to the beam pattern.
    let plain = id.split_once("-beams").map_or(id, |(plain, _)| plain);
    for (tag, heights) in [
        ("-h", HeightReference::Origin),
        ("-g", HeightReference::Ground),
    ] {
        if let Some((_, value)) = plain.rsplit_once(tag) {
            config.heights = heights;
            config.sensor_height = value.parse().map_err(|_| {
                bad(format!(
                    "descriptor id `{id}`: unreadable height offset `{value}`"
                ))
            })?;
        }
    }
    if let Some((_, beams)) = id.split_once("-beams") {
        config.beams = Some(parse_beams(beams).ok_or_else(|| {
            bad(format!(
                "descriptor id `{id}`: unreadable beam pattern `{beams}`"
            ))
        })?);
    }
    let expected = scancontext_id(&config);
    if expected != id {
        return Err(bad(format!(
            "descriptor id `{id}` is not one this build computes (closest: `{expected}`)"
        )));
    }
    Ok(config)
}

/// A Scan Context descriptor (the yaw-invariant spectrum the filter retrieves with) of `config`, and its id.
pub fn build_scancontext(
    config: ScanContextConfig,
) -> Result<(Arc<dyn PlaceDescriptor>, String), MapError> {
    let fail = |e: NetError| MapError::Descriptor {
        kind: "scancontext".into(),
        reason: e.to_string(),
    };
    let sc = ScanContext::new(config).map_err(fail)?;
    let spectrum = ScanContextSpectrum::new(sc, SPECTRUM_HARMONICS).map_err(fail)?;
    Ok((Arc::new(spectrum), scancontext_id(&config)))
}

/// The descriptor that queries a map: [`build_descriptor`], except that Scan Context takes the configuration
/// that the map's descriptor id names (its beam pattern), so that queries are binned as the map was.
pub fn descriptor_for_map(
    kind: DescriptorKind,
    weights: Option<&Path>,
    map_weights_id: &str,
) -> Result<(Arc<dyn PlaceDescriptor>, String), MapError> {
    match kind {
        // An id this build cannot read gives the default descriptor: checking it against the map then names
        // both ids (`Map::check_descriptor`).
        DescriptorKind::Scancontext if weights.is_none() => {
            build_scancontext(scancontext_config_of(map_weights_id).unwrap_or_default())
        }
        _ => build_descriptor(kind, weights),
    }
}

/// The beam pattern a map was built for (`map build --sc-beams`: the query sensor's beams that the mapping sensor
/// covers), read from its descriptor id; `None` for any other map. The fine stage registers only a query's points
/// on these beams, as the map's calibration did, so that a sparser or taller sensor is compared on what both see.
pub fn beam_pattern_of(kind: DescriptorKind, map_weights_id: &str) -> Option<BeamPattern> {
    match kind {
        DescriptorKind::Scancontext => scancontext_config_of(map_weights_id).ok()?.beams,
        _ => None,
    }
}

/// Scan Context made yaw-invariant for Euclidean retrieval: for each ring, the magnitudes of the first
/// `harmonics` discrete Fourier coefficients of its sector heights (a circular shift of the sectors, i.e. a
/// sensor yaw, changes only their phases). The filter's B-nearest search is Euclidean over the descriptor matrix;
/// the raw Scan Context matrix would make a drive in the opposite direction look like another place.
#[derive(Debug, Clone)]
pub struct ScanContextSpectrum {
    sc: ScanContext,
    harmonics: usize,
}

impl ScanContextSpectrum {
    /// Over a Scan Context with `harmonics` ≥ 1 coefficients per ring (at most sectors / 2 + 1).
    pub fn new(sc: ScanContext, harmonics: usize) -> Result<Self, NetError> {
        let max = sc.config().sectors / 2 + 1;
        if harmonics == 0 || harmonics > max {
            return Err(NetError::InvalidConfig(format!(
                "{harmonics} harmonics per ring is not in 1..={max}"
            )));
        }
        Ok(Self { sc, harmonics })
    }

    /// The spectrum of a Scan Context matrix (rings × sectors, row-major).
    pub fn spectrum(&self, matrix: &[f32]) -> Vec<f32> {
        let s = self.sc.config().sectors;
        let mut out = Vec::with_capacity(self.dim());
        for ring in matrix.chunks_exact(s) {
            for k in 0..self.harmonics {
                let (mut re, mut im) = (0.0f64, 0.0f64);
                for (j, &v) in ring.iter().enumerate() {
                    let a = std::f64::consts::TAU * (k * j) as f64 / s as f64;
                    re += v as f64 * a.cos();
                    im -= v as f64 * a.sin();
                }
                out.push((re.hypot(im) / s as f64) as f32);
            }
        }
        out
    }
}

impl PlaceDescriptor for ScanContextSpectrum {
    fn kind(&self) -> DescriptorKind {
        DescriptorKind::Scancontext
    }

    fn dim(&self) -> usize {
        self.sc.config().rings * self.harmonics
    }

    fn describe(&self, cloud: &PointCloud) -> Result<Vec<f32>, NetError> {
        Ok(self.spectrum(&self.sc.matrix(cloud)?))
    }
}

/// The descriptor of `kind` (with `weights` for learned descriptors) and its weights id.
pub fn build_descriptor(
    kind: DescriptorKind,
    weights: Option<&Path>,
) -> Result<(Arc<dyn PlaceDescriptor>, String), MapError> {
    match kind {
        DescriptorKind::Scancontext => {
            if let Some(w) = weights {
                return Err(MapError::Descriptor {
                    kind: "scancontext".into(),
                    reason: format!("takes no weights (got --weights {})", w.display()),
                });
            }
            build_scancontext(ScanContextConfig::default())
        }
        DescriptorKind::Minkunext => {
            let w = weights.ok_or_else(|| MapError::Descriptor {
                kind: "minkunext".into(),
                reason: "needs --weights W.safetensors".into(),
            })?;
            let fail = |e: NetError| MapError::Descriptor {
                kind: "minkunext".into(),
                reason: e.to_string(),
            };
            let (model, info) = crate::net::weights::load_any(w).map_err(fail)?;
            let orientation = info.orientation().map_err(fail)?;
            let id = crate::net::weights::weights_id(w).map_err(fail)?;
            Ok((
                Arc::new(crate::net::MinkUNeXtDescriptor::new(model).with_orientation(orientation)),
                id,
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn spectrum_is_yaw_invariant_and_kinds_parse() {
        let (d, id) = build_descriptor(DescriptorKind::Scancontext, None).unwrap();
        assert!(id.starts_with("scancontext-fft8-r20-s60"));
        let pts: Vec<Point3<f32>> = (0..2000)
            .map(|i| {
                let a = i as f32 * 0.0008;
                let r = 3.0 + (i % 37) as f32;
                Point3::new(r * a.cos(), r * a.sin(), (i % 7) as f32 * 0.3)
            })
            .collect();
        let cloud = PointCloud::from_points(pts);
        // Rotating by exactly 10 sectors (60°) shifts the columns: identical magnitudes.
        let rot = nalgebra::Isometry3::rotation(nalgebra::Vector3::z() * 60f64.to_radians());
        let a = d.describe(&cloud).unwrap();
        let b = d.describe(&cloud.transformed(&rot)).unwrap();
        assert_eq!(a.len(), 160);
        let diff: f32 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum();
        let norm: f32 = a.iter().map(|x| x.abs()).sum();
        // Points on sector borders may change bins under the float rotation: a few percent.
        assert!(diff < 0.08 * norm, "{diff} vs {norm}");
        // The raw matrix, by contrast, changes completely.
        let sc = ScanContext::new(ScanContextConfig::default()).unwrap();
        let (ra, rb) = (
            sc.matrix(&cloud).unwrap(),
            sc.matrix(&cloud.transformed(&rot)).unwrap(),
        );
        let raw: f32 = ra.iter().zip(&rb).map(|(x, y)| (x - y).abs()).sum();
        assert!(raw > 0.3 * ra.iter().map(|x| x.abs()).sum::<f32>());
        assert!(matches!(
            parse_kind("nope"),
            Err(MapError::Descriptor { .. })
        ));
        assert_eq!(
            parse_kind("scancontext").unwrap(),
            DescriptorKind::Scancontext
        );
        assert!(build_descriptor(DescriptorKind::Minkunext, None).is_err());
        assert!(build_descriptor(DescriptorKind::Scancontext, Some(Path::new("w"))).is_err());
    }

    #[test]
    fn a_maps_scancontext_id_names_its_beam_pattern() {
        let plain = scancontext_id(&ScanContextConfig::default());
        assert_eq!(
            scancontext_config_of(&plain).unwrap(),
            ScanContextConfig::default()
        );
        let cropped = ScanContextConfig {
            beams: Some(BeamPattern {
                lower_deg: -15.0,
                upper_deg: 1.0,
                count: 9,
                origin_z: 0.95,
            }),
            ..Default::default()
        };
        let id = scancontext_id(&cropped);
        assert_eq!(id, format!("{plain}-beams-15to1x9z0.95"));
        assert_eq!(scancontext_config_of(&id).unwrap(), cropped);
        let (_, queried) = descriptor_for_map(DescriptorKind::Scancontext, None, &id).unwrap();
        assert_eq!(queried, id, "queries are binned as the map was");
        // The fine stage's view of it: the pattern of a Scan Context map that has one, else none.
        assert_eq!(
            beam_pattern_of(DescriptorKind::Scancontext, &id),
            cropped.beams
        );
        assert_eq!(beam_pattern_of(DescriptorKind::Scancontext, &plain), None);
        assert_eq!(beam_pattern_of(DescriptorKind::Minkunext, &id), None);
        // Heights from the ground are `-g`; the maps built before (heights from the origin + 2 m) still read.
        assert_eq!(plain, "scancontext-fft8-r20-s60-m80-g0");
        let origin = ScanContextConfig::reference();
        assert_eq!(scancontext_id(&origin), "scancontext-fft8-r20-s60-m80-h2");
        assert_eq!(
            scancontext_config_of("scancontext-fft8-r20-s60-m80-h2").unwrap(),
            origin
        );
        assert_eq!(
            scancontext_config_of("scancontext-fft8-r20-s60-m80-h2-beams-15to1x9z0.95").unwrap(),
            ScanContextConfig {
                beams: cropped.beams,
                ..origin
            }
        );
        for bad in [
            format!("{plain}x"),
            "scancontext-fft8-r20-s60-m80-h".to_string(),
            format!("{plain}-beamsxto1x9z0.95"),
            format!("{plain}-beams-15to1x9"),
            "scancontext-fft8-r40-s60-m80-h2".to_string(),
        ] {
            assert!(
                matches!(
                    scancontext_config_of(&bad),
                    Err(MapError::Descriptor { .. })
                ),
                "{bad}"
            );
        }
    }
}
