//! Retrieval evaluation (PointNetVLAD protocol): for each query scan, rank the database (map drives) by
//! descriptor distance; recall@1 = share of queries whose best match lies within `radius` metres of the query's
//! true position, recall@1% = share with a true match among the top max(1, round(1 % of the database)).
//! Queries with no database scan within `radius` cannot be answered and are skipped and counted.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// Result of a retrieval evaluation.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RecallReport {
    /// Share of evaluated queries whose top-1 match is a true positive.
    pub recall_at_1: f64,
    /// Share of evaluated queries with a true positive among the top 1 % of the database.
    pub recall_at_1pct: f64,
    /// Number of evaluated queries.
    pub queries: usize,
    /// Queries skipped because no database scan lies within the radius.
    pub skipped_no_positive: usize,
    /// How many candidates "1 %" meant.
    pub top_k_1pct: usize,
    /// Median distance from a query to its wrong top-1 match, metres (`None` when none is wrong): tells near
    /// misses along the same road from confusions across the map.
    pub median_wrong_top1_m: Option<f64>,
}

/// Evaluates recall with a caller-supplied ranking: `rank(query, k)` returns the indices of the `k` best
/// database entries for that query, best first.
pub fn recall_with_ranker(
    db_xy: &[[f64; 2]],
    query_xy: &[[f64; 2]],
    radius: f64,
    rank: impl Fn(usize, usize) -> Vec<usize> + Sync,
) -> RecallReport {
    let k = ((db_xy.len() as f64 / 100.0).round() as usize).max(1);
    let empty = RecallReport {
        recall_at_1: 0.0,
        recall_at_1pct: 0.0,
        queries: 0,
        skipped_no_positive: query_xy.len(),
        top_k_1pct: k,
        median_wrong_top1_m: None,
    };
    // An empty database: no query has a positive.
    if db_xy.is_empty() {
        return empty;
    }
    let Ok(tree) = ImmutableKdTree::<f64, 2>::new_from_slice(db_xy) else {
        return empty;
    };
    let r2 = radius * radius;
    let results: Vec<Option<(bool, bool, f64)>> = query_xy
        .par_iter()
        .enumerate()
        .map(|(qi, q)| {
            let nearest = tree
                .query(q)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute();
            if nearest.distance >= r2 {
                return None;
            }
            let ranked = rank(qi, k);
            let is_true = |j: usize| {
                let p = db_xy[j];
                (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) < r2
            };
            let top1 = ranked.first().is_some_and(|&j| is_true(j));
            let topk = ranked.iter().take(k).any(|&j| is_true(j));
            let top1_m = ranked.first().map_or(f64::INFINITY, |&j| {
                let p = db_xy[j];
                ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()
            });
            Some((top1, topk, top1_m))
        })
        .collect();
    let evaluated: Vec<(bool, bool, f64)> = results.iter().flatten().copied().collect();
    let n = evaluated.len();
    let mut wrong: Vec<f64> = evaluated.iter().filter(|e| !e.0).map(|e| e.2).collect();
    wrong.sort_by(f64::total_cmp);
    let median_wrong_top1_m = (!wrong.is_empty()).then(|| {
        let m = wrong.len() / 2;
        if wrong.len() % 2 == 1 {
            wrong[m]
        } else {
            0.5 * (wrong[m - 1] + wrong[m])
        }
    });
    let frac = |f: fn(&(bool, bool, f64)) -> bool| {
        if n == 0 {
            0.0
        } else {
            evaluated.iter().filter(|e| f(e)).count() as f64 / n as f64
        }
    };
    RecallReport {
        recall_at_1: frac(|e| e.0),
        recall_at_1pct: frac(|e| e.1),
        queries: n,
        skipped_no_positive: query_xy.len() - n,
        top_k_1pct: k,
        median_wrong_top1_m,
    }
}

/// The `k` rows of `db` (row-major, `dim` columns) nearest to `query` in Euclidean distance, best first. A
/// query of several `dim`-long vectors (an oriented descriptor's turned copies) is as near to a row as the
/// nearest of its vectors.
pub fn nearest_rows(db: &[f32], dim: usize, query: &[f32], k: usize) -> Vec<usize> {
    let mut d: Vec<(f32, usize)> = db
        .chunks_exact(dim)
        .enumerate()
        .map(|(i, row)| {
            let best = query
                .chunks_exact(dim)
                .map(|q| {
                    row.iter()
                        .zip(q)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum::<f32>()
                })
                .fold(f32::INFINITY, f32::min);
            (best, i)
        })
        .collect();
    let k = k.min(d.len());
    if k == 0 {
        return vec![];
    }
    d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
    d.truncate(k);
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.into_iter().map(|e| e.1).collect()
}

/// Recall with Euclidean descriptor distance; `db` is a row-major matrix with `dim` columns, `queries` holds
/// one row per query of one or more `dim`-long vectors (see [`nearest_rows`]).
pub fn recall_euclidean(
    db: &[f32],
    db_xy: &[[f64; 2]],
    queries: &[f32],
    query_xy: &[[f64; 2]],
    dim: usize,
    radius: f64,
) -> RecallReport {
    let row = if query_xy.is_empty() {
        dim
    } else {
        queries.len() / query_xy.len()
    };
    recall_with_ranker(db_xy, query_xy, radius, |qi, k| {
        nearest_rows(db, dim, &queries[qi * row..(qi + 1) * row], k)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recall_by_hand() {
        // Database: 4 places on a line; descriptors = position, except place 3 whose descriptor looks like place 0.
        let db_xy = [[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [150.0, 0.0]];
        let db = [0.0f32, 50.0, 100.0, 1.0];
        // Queries near places 0, 1, 3 and one with no place within 10 m.
        let q_xy = [[1.0, 0.0], [52.0, 0.0], [151.0, 0.0], [300.0, 0.0]];
        let q = [0.5f32, 49.0, 150.0, 300.0];
        let r = recall_euclidean(&db, &db_xy, &q, &q_xy, 1, 10.0);
        assert_eq!(r.queries, 3);
        assert_eq!(r.skipped_no_positive, 1);
        assert_eq!(r.top_k_1pct, 1);
        // Query at 151 m has descriptor 150 → nearest db descriptor 100 (place 2): wrong.
        assert!((r.recall_at_1 - 2.0 / 3.0).abs() < 1e-12);
        // The one wrong match: query at 151 m, retrieved place at 100 m.
        assert_eq!(r.median_wrong_top1_m, Some(51.0));
        assert_eq!(nearest_rows(&db, 1, &[0.9], 2), vec![3, 0]);
        // A query of two vectors ranks by the nearer one: 49 is nearest place 1, 101 place 2.
        assert_eq!(nearest_rows(&db, 1, &[101.0, 49.0], 2), vec![1, 2]);
        let two = [0.5f32, 70.0, 49.0, 300.0, 150.0, 100.5, 300.0, 300.0];
        let r2 = recall_euclidean(&db, &db_xy, &two, &q_xy, 1, 10.0);
        assert!((r2.recall_at_1 - 2.0 / 3.0).abs() < 1e-12, "{r2:?}");
    }
}
