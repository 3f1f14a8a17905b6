//! Place-recognition evaluation of any [`PlaceDescriptor`] on recorded sessions: descriptors of map-drive scans
//! and query-drive scans, then recall@1 / recall@1% (Euclidean for MinkUNeXt; Scan Context's column-shift
//! distance after a ring-key prefilter).

use super::TrainError;
use super::recall::{RecallReport, recall_euclidean, recall_with_ranker};
use super::trainer::ScanSet;
use crate::dataset::Session;
use crate::net::descriptor::{DescriptorKind, PlaceDescriptor};
use crate::net::scancontext::{RingKeyIndex, ScanContext};
use rayon::prelude::*;

/// Which side of the retrieval a scan is described for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// A map scan: its ground-truth heading is known, as a map node's is
    /// ([`PlaceDescriptor::describe_mapped`]).
    Map,
    /// A query of unknown heading ([`PlaceDescriptor::describe`]).
    Query,
}

/// Descriptors (row-major) of the scans of `set`, computed in parallel.
pub fn describe_scans(
    desc: &dyn PlaceDescriptor,
    sessions: &[Session],
    set: &ScanSet,
    side: Side,
) -> Result<Vec<f32>, TrainError> {
    let rows = set
        .items
        .par_iter()
        .map(|&(s, i)| {
            let cloud = sessions[s]
                .read_scan(i)
                .map_err(|e| TrainError::Data(format!("{}: {e}", sessions[s].name)))?;
            let d = match (side, sessions[s].ground_truth.get(i)) {
                (Side::Map, Some(gt)) => desc.describe_mapped(&cloud, crate::geometry::yaw_of(gt)),
                _ => desc.describe(&cloud),
            };
            d.map_err(|e| TrainError::Data(format!("{} scan {i}: {e}", sessions[s].name)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(rows.concat())
}

/// Candidates kept by the Scan Context ring-key prefilter before re-ranking.
pub const SCAN_CONTEXT_CANDIDATES: usize = 50;

/// Recall of `desc` with the scans of `db` as database and `queries` as queries.
pub fn recall_of(
    desc: &dyn PlaceDescriptor,
    db_sessions: &[Session],
    db: &ScanSet,
    q_sessions: &[Session],
    queries: &ScanSet,
    radius: f64,
) -> Result<RecallReport, TrainError> {
    let d = describe_scans(desc, db_sessions, db, Side::Map)?;
    let q = describe_scans(desc, q_sessions, queries, Side::Query)?;
    let dim = desc.dim();
    match desc.kind() {
        DescriptorKind::Minkunext => Ok(recall_euclidean(&d, &db.xy, &q, &queries.xy, dim, radius)),
        DescriptorKind::Scancontext => {
            let sc = ScanContext::new(Default::default())
                .map_err(|e| TrainError::Data(e.to_string()))?;
            let mut index = RingKeyIndex::new(sc.config().rings);
            for row in d.chunks_exact(dim) {
                let key = sc
                    .ring_key(row)
                    .map_err(|e| TrainError::Data(e.to_string()))?;
                index
                    .push(&key)
                    .map_err(|e| TrainError::Data(e.to_string()))?;
            }
            Ok(recall_with_ranker(&db.xy, &queries.xy, radius, |qi, k| {
                let qrow = &q[qi * dim..(qi + 1) * dim];
                let Ok(key) = sc.ring_key(qrow) else {
                    return vec![];
                };
                let Ok(cands) = index.nearest(&key, SCAN_CONTEXT_CANDIDATES.max(k)) else {
                    return vec![];
                };
                let mut scored: Vec<(f32, usize)> = cands
                    .iter()
                    .map(|&(j, _)| (desc.distance(qrow, &d[j * dim..(j + 1) * dim]), j))
                    .collect();
                scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                scored.into_iter().take(k).map(|e| e.1).collect()
            }))
        }
    }
}
