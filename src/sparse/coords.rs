//! Voxel coordinates: `[batch, x, y, z]` rows, their packing into a `u64` key, an open-addressing hash index
//! from key to row, coordinate maps (unique coordinates at one tensor stride) and the reference quantisation
//! `floor(p / q)` in f64 with first-occurrence de-duplication.
//!
//! Pure data structures; no convolution arithmetic and no I/O here.

use super::SparseError;

/// One voxel coordinate `[batch, x, y, z]` in grid units of the quantisation size (stride 1).
pub type Coord = [i32; 4];

const AXIS_BITS: u32 = 18;
const AXIS_BIAS: i64 = 1 << (AXIS_BITS - 1);
const AXIS_MASK: u64 = (1 << AXIS_BITS) - 1;
const BATCH_MAX: i64 = 1022;
const EMPTY: u64 = u64::MAX;

/// Packs a coordinate into a unique `u64` (10 bits batch, 18 bits per axis). `None` when out of range.
#[inline]
pub fn pack(c: Coord) -> Option<u64> {
    let b = c[0] as i64;
    if !(0..=BATCH_MAX).contains(&b) {
        return None;
    }
    let mut key = b as u64;
    for &v in &c[1..] {
        let u = v as i64 + AXIS_BIAS;
        if !(0..(1 << AXIS_BITS)).contains(&u) {
            return None;
        }
        key = (key << AXIS_BITS) | (u as u64 & AXIS_MASK);
    }
    Some(key)
}

/// Open-addressing (linear probing) hash index from packed coordinate to row number.
#[derive(Debug, Clone)]
pub struct CoordIndex {
    keys: Vec<u64>,
    rows: Vec<u32>,
    shift: u32,
    len: usize,
}

impl CoordIndex {
    /// An empty index sized for `n` entries (load factor ≤ 0.5).
    pub fn with_capacity(n: usize) -> Self {
        let cap = (2 * n.max(4)).next_power_of_two();
        Self {
            keys: vec![EMPTY; cap],
            rows: vec![0; cap],
            shift: 64 - cap.trailing_zeros(),
            len: 0,
        }
    }

    #[inline]
    fn slot(&self, key: u64) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> self.shift) as usize
    }

    /// Inserts `key → row` unless the key is present; returns the row stored for the key.
    pub fn insert(&mut self, key: u64, row: u32) -> u32 {
        if 2 * (self.len + 1) > self.keys.len() {
            self.grow();
        }
        let mask = self.keys.len() - 1;
        let mut s = self.slot(key);
        loop {
            let k = self.keys[s];
            if k == EMPTY {
                self.keys[s] = key;
                self.rows[s] = row;
                self.len += 1;
                return row;
            }
            if k == key {
                return self.rows[s];
            }
            s = (s + 1) & mask;
        }
    }

    fn grow(&mut self) {
        let mut bigger = Self::with_capacity(self.keys.len());
        for (k, r) in self.keys.iter().zip(&self.rows) {
            if *k != EMPTY {
                bigger.insert(*k, *r);
            }
        }
        *self = bigger;
    }

    /// The row of `key`, if present.
    #[inline]
    pub fn get(&self, key: u64) -> Option<u32> {
        let mask = self.keys.len() - 1;
        let mut s = self.slot(key);
        loop {
            let k = self.keys[s];
            if k == key {
                return Some(self.rows[s]);
            }
            if k == EMPTY {
                return None;
            }
            s = (s + 1) & mask;
        }
    }

    /// The row of a coordinate, if present.
    #[inline]
    pub fn get_coord(&self, c: Coord) -> Option<u32> {
        pack(c).and_then(|k| self.get(k))
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the index is empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// A coordinate map: unique coordinates at one tensor stride (all spatial coordinates multiples of it), with
/// their row order and a hash index.
#[derive(Debug, Clone)]
pub struct CoordMap {
    /// The coordinates, one row per voxel.
    pub coords: Vec<Coord>,
    /// The tensor stride (1, 2, 4, …) in grid units.
    pub stride: i32,
    index: CoordIndex,
}

impl CoordMap {
    /// Builds a map from unique coordinates; duplicates, off-stride or out-of-range coordinates are errors.
    pub fn new(coords: Vec<Coord>, stride: i32) -> Result<Self, SparseError> {
        let mut index = CoordIndex::with_capacity(coords.len());
        for (i, &c) in coords.iter().enumerate() {
            if c[1..].iter().any(|v| v.rem_euclid(stride) != 0) {
                return Err(SparseError::NotOnStride { coord: c, stride });
            }
            let key = pack(c).ok_or(SparseError::OutOfRange {
                coord: c.map(|v| v as i64),
            })?;
            if index.insert(key, i as u32) != i as u32 {
                return Err(SparseError::Duplicate(c));
            }
        }
        Ok(Self {
            coords,
            stride,
            index,
        })
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    /// Whether the map holds no voxel.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// The row of a coordinate, if present.
    #[inline]
    pub fn row(&self, c: Coord) -> Option<u32> {
        self.index.get_coord(c)
    }

    /// Number of voxels of each batch item (`batch_size` entries).
    pub fn batch_counts(&self, batch_size: usize) -> Vec<usize> {
        let mut n = vec![0; batch_size];
        for c in &self.coords {
            if let Some(slot) = n.get_mut(c[0] as usize) {
                *slot += 1;
            }
        }
        n
    }
}

/// The result of quantising a cloud: unique voxel coordinates (first-occurrence order) and, for every input
/// point, the row of its voxel.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantized {
    /// Unique coordinates `[batch, x, y, z]`.
    pub coords: Vec<Coord>,
    /// For each input point, its voxel row.
    pub inverse: Vec<u32>,
}

impl Quantized {
    /// Per-voxel mean of per-point features (`dim` values per point, row-major), the reference's
    /// UNWEIGHTED_AVERAGE mode.
    pub fn average_features(&self, features: &[f32], dim: usize) -> Result<Vec<f32>, SparseError> {
        if features.len() != self.inverse.len() * dim {
            return Err(SparseError::Shape(format!(
                "{} feature values for {} points × {dim}",
                features.len(),
                self.inverse.len()
            )));
        }
        let mut sum = vec![0f64; self.coords.len() * dim];
        let mut count = vec![0u32; self.coords.len()];
        for (p, &v) in self.inverse.iter().enumerate() {
            let v = v as usize;
            count[v] += 1;
            for d in 0..dim {
                sum[v * dim + d] += features[p * dim + d] as f64;
            }
        }
        Ok(sum
            .iter()
            .enumerate()
            .map(|(i, s)| (s / count[i / dim] as f64) as f32)
            .collect())
    }
}

/// Quantises points (metres or normalised units) as `ME.utils.sparse_quantize`: `floor(p / q)` per axis in f64,
/// duplicates merged keeping the first occurrence's order, batch index `batch` prepended.
pub fn quantize(points: &[[f64; 3]], q: f64, batch: i32) -> Result<Quantized, SparseError> {
    if !(q.is_finite() && q > 0.0) {
        return Err(SparseError::BadQuantization(q));
    }
    if points.is_empty() {
        return Err(SparseError::Empty);
    }
    let mut index = CoordIndex::with_capacity(points.len() / 2);
    let mut coords = Vec::new();
    let mut inverse = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        if p.iter().any(|v| !v.is_finite()) {
            return Err(SparseError::NonFinite { index: i });
        }
        let f = p.map(|v| (v / q).floor());
        let wide = [batch as i64, f[0] as i64, f[1] as i64, f[2] as i64];
        let c = [batch, f[0] as i32, f[1] as i32, f[2] as i32];
        let key = match pack(c) {
            Some(k) if wide[1..].iter().all(|v| v.abs() < AXIS_BIAS) => k,
            _ => return Err(SparseError::OutOfRange { coord: wide }),
        };
        let row = index.insert(key, coords.len() as u32);
        if row as usize == coords.len() {
            coords.push(c);
        }
        inverse.push(row);
    }
    Ok(Quantized { coords, inverse })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantize_floors_by_division_and_keeps_first_occurrence_order() {
        // 0.29 / 0.01 = 28.999… → 28 (division, not multiplication by 100); negatives floor toward −∞.
        let pts = [[0.29, -0.001, 0.0], [0.5, 0.5, 0.5], [0.285, -0.009, 0.001]];
        let q = quantize(&pts, 0.01, 0).unwrap();
        assert_eq!(q.coords, vec![[0, 28, -1, 0], [0, 50, 50, 50]]);
        assert_eq!(q.inverse, vec![0, 1, 0]);
        let avg = q.average_features(&[1.0, 2.0, 3.0], 1).unwrap();
        assert_eq!(avg, vec![2.0, 2.0]);
    }

    #[test]
    fn quantize_rejects_bad_input() {
        assert_eq!(quantize(&[], 0.01, 0), Err(SparseError::Empty));
        assert_eq!(
            quantize(&[[0.0, f64::NAN, 0.0]], 0.01, 0),
            Err(SparseError::NonFinite { index: 0 })
        );
        assert!(matches!(
            quantize(&[[1.0e6, 0.0, 0.0]], 0.01, 0),
            Err(SparseError::OutOfRange { .. })
        ));
        assert_eq!(
            quantize(&[[0.0, 0.0, 0.0]], 0.0, 0),
            Err(SparseError::BadQuantization(0.0))
        );
    }

    #[test]
    fn index_finds_every_inserted_key_and_nothing_else() {
        let mut idx = CoordIndex::with_capacity(2);
        for i in 0..1000i32 {
            let c = [i % 3, i - 500, -i, i * 7 % 101];
            assert_eq!(idx.insert(pack(c).unwrap(), i as u32), i as u32);
        }
        assert_eq!(idx.len(), 1000);
        for i in 0..1000i32 {
            assert_eq!(
                idx.get_coord([i % 3, i - 500, -i, i * 7 % 101]),
                Some(i as u32)
            );
        }
        assert_eq!(idx.get_coord([0, 100_000, 0, 0]), None);
        assert_eq!(idx.get_coord([0, 1 << 20, 0, 0]), None);
    }

    #[test]
    fn map_rejects_duplicates_and_off_stride() {
        assert!(matches!(
            CoordMap::new(vec![[0, 2, 4, -6], [0, 2, 4, -6]], 2),
            Err(SparseError::Duplicate(_))
        ));
        assert!(matches!(
            CoordMap::new(vec![[0, 1, 4, -6]], 2),
            Err(SparseError::NotOnStride { .. })
        ));
        let m = CoordMap::new(vec![[0, 2, 4, -6], [1, 2, 4, -6]], 2).unwrap();
        assert_eq!(m.row([1, 2, 4, -6]), Some(1));
        assert_eq!(m.batch_counts(2), vec![1, 1]);
    }
}
