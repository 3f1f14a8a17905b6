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
    /// The descriptor of one query scan of unknown heading: [`Self::query_vectors`] vectors of [`Self::dim`]
    /// values, concatenated. A query matches a map descriptor by the nearest of its vectors.
    fn describe(&self, cloud: &PointCloud) -> Result<Vec<f32>, NetError>;
    /// How many vectors [`Self::describe`] returns per query scan (1 unless the descriptor is oriented).
    fn query_vectors(&self) -> usize {
        1
    }
    /// The descriptor of a map scan whose heading in the map frame is known (`yaw_map_sensor`, radians about
    /// the map's z axis): one vector of [`Self::dim`] values. A yaw-invariant descriptor ignores the yaw.
    fn describe_mapped(
        &self,
        cloud: &PointCloud,
        yaw_map_sensor: f64,
    ) -> Result<Vec<f32>, NetError> {
        let _ = yaw_map_sensor;
        self.describe(cloud)
    }
    /// Distance between two descriptors of this kind (smaller is more similar): Euclidean unless the
    /// descriptor defines its own (Scan Context's column-shift distance). When one side holds several
    /// vectors of the other's length (an oriented query), the nearest of them counts.
    fn distance(&self, a: &[f32], b: &[f32]) -> f32 {
        nearest_vector_distance(a, b)
    }
}

/// Euclidean distance between `a` and `b`, or, when the longer one is several vectors of the shorter one's
/// length, the smallest distance between one of them and the shorter one.
pub fn nearest_vector_distance(a: &[f32], b: &[f32]) -> f32 {
    let (long, short) = if a.len() >= b.len() { (a, b) } else { (b, a) };
    if short.is_empty() || !long.len().is_multiple_of(short.len()) {
        return f32::INFINITY;
    }
    long.chunks_exact(short.len())
        .map(|v| {
            v.iter()
                .zip(short)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
        })
        .fold(f32::INFINITY, f32::min)
        .sqrt()
}

/// How a learned global descriptor treats the sensor's heading (stored in the weights' metadata).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Orientation {
    /// One vector per scan; the network learned yaw invariance (full-circle yaw augmentation).
    Learned,
    /// The network was trained on scans turned to the map frame's heading ("north-up"). A map scan is
    /// described once, turned by its known yaw; a query of unknown heading is described turned by each of
    /// `rotations` equally spaced yaws, and matches by the nearest of those vectors. Two CPU cores cannot
    /// teach a sparse CNN full rotation invariance; the search over yaws replaces it, as Scan Context's
    /// column shifts do.
    NorthUp {
        /// Equally spaced query yaws (the largest heading error left is 180° / rotations).
        rotations: usize,
    },
}

impl Orientation {
    /// The metadata text: `learned` or `north-up-K`.
    pub fn label(&self) -> String {
        match self {
            Self::Learned => "learned".into(),
            Self::NorthUp { rotations } => format!("north-up-{rotations}"),
        }
    }

    /// Parses [`Self::label`]'s text (an empty text is [`Orientation::Learned`], as in older weights files).
    pub fn parse(text: &str) -> Result<Self, NetError> {
        match text {
            "" | "learned" => Ok(Self::Learned),
            t => {
                let k = t
                    .strip_prefix("north-up-")
                    .and_then(|k| k.parse::<usize>().ok())
                    .filter(|k| (1..=64).contains(k));
                k.map(|rotations| Self::NorthUp { rotations })
                    .ok_or_else(|| {
                        NetError::InvalidConfig(format!(
                            "orientation `{t}` (expected `learned` or `north-up-K` with K in 1..=64)"
                        ))
                    })
            }
        }
    }

    /// The yaws (radians) a query is turned by: `[0]` for a learned orientation.
    pub fn query_yaws(&self) -> Vec<f64> {
        match *self {
            Self::Learned => vec![0.0],
            Self::NorthUp { rotations } => (0..rotations)
                .map(|k| std::f64::consts::TAU * k as f64 / rotations as f64)
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orientation_labels_round_trip_and_bad_ones_are_refused() {
        for o in [Orientation::Learned, Orientation::NorthUp { rotations: 8 }] {
            assert_eq!(Orientation::parse(&o.label()).unwrap(), o);
        }
        assert_eq!(Orientation::parse("").unwrap(), Orientation::Learned);
        for bad in ["north-up-0", "north-up-x", "sideways", "north-up-65"] {
            assert!(Orientation::parse(bad).is_err(), "{bad}");
        }
        let y = Orientation::NorthUp { rotations: 4 }.query_yaws();
        assert!((y[1] - std::f64::consts::FRAC_PI_2).abs() < 1e-12 && y.len() == 4);
    }

    #[test]
    fn a_query_of_several_vectors_matches_by_its_nearest_one() {
        let node = [1.0f32, 0.0];
        let query = [5.0f32, 0.0, 1.0, 1.0, -3.0, 0.0];
        assert!((nearest_vector_distance(&query, &node) - 1.0).abs() < 1e-6);
        assert!((nearest_vector_distance(&node, &query) - 1.0).abs() < 1e-6);
        assert!((nearest_vector_distance(&[0.0, 3.0], &[4.0, 0.0]) - 5.0).abs() < 1e-6);
        assert!(nearest_vector_distance(&[1.0, 2.0, 3.0], &[1.0, 2.0]).is_infinite());
    }
}
