//! Training tuples from ground-truth positions: for every scan, its positives (other scans within `pos_radius`,
//! across drives and months) and its negatives (scans beyond `neg_radius`); scans in between are neither.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Radii that define positives and negatives, metres (planar distance).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TupleRadii {
    /// Scans closer than this are positives.
    pub pos_radius: f64,
    /// Scans farther than this are negatives.
    pub neg_radius: f64,
}

impl Default for TupleRadii {
    fn default() -> Self {
        Self {
            pos_radius: 10.0,
            neg_radius: 25.0,
        }
    }
}

/// Positives and non-negatives of every scan; negatives are the complement of non-negatives.
#[derive(Debug, Clone)]
pub struct TrainingTuples {
    /// Per scan, indices of positives (sorted, self excluded).
    pub positives: Vec<Vec<u32>>,
    /// Per scan, indices within `neg_radius` (sorted, self included): everything else is a negative.
    pub non_negatives: Vec<Vec<u32>>,
    /// The radii used.
    pub radii: TupleRadii,
}

impl TrainingTuples {
    /// Builds tuples for planar positions `xy` with a k-d tree (O(n log n)).
    pub fn build(xy: &[[f64; 2]], radii: TupleRadii) -> Self {
        assert!(
            radii.pos_radius <= radii.neg_radius,
            "pos_radius must not exceed neg_radius"
        );
        let no_tuples = || Self {
            positives: vec![],
            non_negatives: vec![],
            radii,
        };
        if xy.is_empty() {
            return no_tuples();
        }
        let Ok(tree) = ImmutableKdTree::<f64, 2>::new_from_slice(xy) else {
            return no_tuples();
        };
        let within = |q: &[f64; 2], r: f64| -> Vec<(u32, f64)> {
            tree.query(q)
                .within::<SquaredEuclidean<f64>>(r * r)
                .unsorted()
                .execute()
                .into_iter()
                .map(|n| (n.item, n.distance))
                .collect()
        };
        let (mut positives, mut non_negatives) =
            (Vec::with_capacity(xy.len()), Vec::with_capacity(xy.len()));
        let pos2 = radii.pos_radius * radii.pos_radius;
        for (i, q) in xy.iter().enumerate() {
            let near = within(q, radii.neg_radius);
            let mut nn: Vec<u32> = near.iter().map(|n| n.0).collect();
            nn.sort_unstable();
            let mut pos: Vec<u32> = near
                .iter()
                .filter(|n| n.1 < pos2 && n.0 as usize != i)
                .map(|n| n.0)
                .collect();
            pos.sort_unstable();
            positives.push(pos);
            non_negatives.push(nn);
        }
        Self {
            positives,
            non_negatives,
            radii,
        }
    }

    /// Number of scans.
    pub fn len(&self) -> usize {
        self.positives.len()
    }

    /// True when there are no scans.
    pub fn is_empty(&self) -> bool {
        self.positives.is_empty()
    }

    /// Whether `b` is a positive of `a`.
    pub fn is_positive(&self, a: usize, b: usize) -> bool {
        self.positives[a].binary_search(&(b as u32)).is_ok()
    }

    /// Whether `b` is a negative of `a`.
    pub fn is_negative(&self, a: usize, b: usize) -> bool {
        self.non_negatives[a].binary_search(&(b as u32)).is_err()
    }

    /// Positive and negative masks (row-major `n × n`) for a batch of scan indices.
    pub fn batch_masks(&self, batch: &[usize]) -> (Vec<bool>, Vec<bool>) {
        let n = batch.len();
        let (mut pos, mut neg) = (vec![false; n * n], vec![false; n * n]);
        for (i, &a) in batch.iter().enumerate() {
            for (j, &b) in batch.iter().enumerate() {
                if i != j {
                    pos[i * n + j] = self.is_positive(a, b);
                    neg[i * n + j] = self.is_negative(a, b);
                }
            }
        }
        (pos, neg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positives_and_negatives_by_distance() {
        let xy = [
            [0.0, 0.0],
            [5.0, 0.0],
            [9.99, 0.0],
            [20.0, 0.0],
            [30.0, 0.0],
        ];
        let t = TrainingTuples::build(&xy, TupleRadii::default());
        assert_eq!(t.positives[0], vec![1, 2]);
        assert_eq!(t.non_negatives[0], vec![0, 1, 2, 3]);
        assert!(t.is_negative(0, 4) && !t.is_negative(0, 3) && !t.is_positive(0, 3));
        assert_eq!(t.positives[3], Vec::<u32>::new());
        let (pos, neg) = t.batch_masks(&[0, 2, 4]);
        assert_eq!(
            pos,
            vec![false, true, false, true, false, false, false, false, false]
        );
        // 9.99 m and 30 m are 20.01 m apart: inside the 25 m negative radius, so not negatives of each other.
        assert_eq!(
            neg,
            vec![false, false, true, false, false, false, true, false, false]
        );
        assert!(TrainingTuples::build(&[], TupleRadii::default()).is_empty());
    }
}
