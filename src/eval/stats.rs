//! Error statistics of a list of per-update records, in the paper's metrics (median and mean planar position error
//! in metres and absolute yaw error in degrees), per drive, overall, and split indoor/outdoor. Pure functions of
//! the records; the offline replay, the daemon's replay client and the demo all summarise through [`summarize`].

use super::UpdateRecord;
use std::collections::BTreeMap;

/// Statistics of one error series.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ErrorStats {
    /// Number of values.
    pub count: usize,
    /// Median (mean of the two middle values for an even count); NaN when empty.
    pub median: f64,
    /// Mean; NaN when empty.
    pub mean: f64,
    /// 90th percentile (nearest rank); NaN when empty.
    pub p90: f64,
    /// Maximum; NaN when empty.
    pub max: f64,
}

impl ErrorStats {
    /// Statistics of `values` (non-finite values are ignored).
    pub fn of(values: impl IntoIterator<Item = f64>) -> Self {
        let mut v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return Self {
                count: 0,
                median: f64::NAN,
                mean: f64::NAN,
                p90: f64::NAN,
                max: f64::NAN,
            };
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let median = if n % 2 == 1 {
            v[n / 2]
        } else {
            (v[n / 2 - 1] + v[n / 2]) / 2.0
        };
        let rank = ((0.9 * n as f64).ceil() as usize).clamp(1, n);
        Self {
            count: n,
            median,
            mean: v.iter().sum::<f64>() / n as f64,
            p90: v[rank - 1],
            max: v[n - 1],
        }
    }
}

/// Position and yaw error statistics.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct PoseErrors {
    /// Planar position error, metres.
    pub position_m: ErrorStats,
    /// Absolute yaw error, degrees.
    pub yaw_deg: ErrorStats,
}

impl PoseErrors {
    fn of<'a>(rs: impl Iterator<Item = &'a UpdateRecord> + Clone, fine: bool) -> Option<Self> {
        let pick = |r: &UpdateRecord| {
            if fine {
                r.fine.map(|f| (f.error_m, f.error_deg))
            } else {
                Some((r.coarse.error_m, r.coarse.error_deg))
            }
        };
        let pairs: Vec<(f64, f64)> = rs.filter_map(pick).collect();
        if pairs.is_empty() {
            return None;
        }
        Some(Self {
            position_m: ErrorStats::of(pairs.iter().map(|p| p.0)),
            yaw_deg: ErrorStats::of(pairs.iter().map(|p| p.1)),
        })
    }
}

/// Coarse and fine errors of a group of updates.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct GroupSummary {
    /// Number of updates.
    pub updates: usize,
    /// Coarse (particle filter) errors; `None` without updates.
    pub coarse: Option<PoseErrors>,
    /// Fine (registration) errors; `None` when no update was refined.
    pub fine: Option<PoseErrors>,
    /// Share of updates whose coarse error is below 3 m.
    pub within_3m: f64,
    /// Share of updates with status tracking.
    pub tracking: f64,
    /// Share of the off-map updates (ground truth farther than [`ON_MAP_RADIUS_M`] from every node) published
    /// as tracking: no map-based pose can be right there; `None` without off-map updates.
    #[serde(default)]
    pub off_map_tracking: Option<f64>,
}

/// The share of off-map updates (by `truth_to_map_m`) whose status is tracking; `None` without any.
fn off_map_tracking<'a>(
    rows: impl Iterator<Item = (&'a UpdateRecord, crate::localizer::Status)>,
) -> Option<f64> {
    let off: Vec<bool> = rows
        .filter(|(r, _)| r.truth_to_map_m > ON_MAP_RADIUS_M)
        .map(|(_, s)| s == crate::localizer::Status::Tracking)
        .collect();
    (!off.is_empty()).then(|| off.iter().filter(|t| **t).count() as f64 / off.len() as f64)
}

impl GroupSummary {
    /// Summary of the records.
    pub fn of<'a>(rs: impl Iterator<Item = &'a UpdateRecord> + Clone) -> Self {
        let n = rs.clone().count();
        let share = |f: &dyn Fn(&UpdateRecord) -> bool| {
            if n == 0 {
                0.0
            } else {
                rs.clone().filter(|r| f(r)).count() as f64 / n as f64
            }
        };
        Self {
            updates: n,
            coarse: PoseErrors::of(rs.clone(), false),
            fine: PoseErrors::of(rs.clone(), true),
            within_3m: share(&|r| r.coarse.error_m < 3.0),
            tracking: share(&|r| r.status == crate::localizer::Status::Tracking),
            off_map_tracking: off_map_tracking(rs.clone().map(|r| (r, r.status))),
        }
    }
}

/// Updates whose ground truth lies within this distance of a map node count as on the map, metres.
pub const ON_MAP_RADIUS_M: f64 = 5.0;

/// One drive's (or the overall) summary, with indoor/outdoor splits where the records carry the flag.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct SessionSummary {
    /// All updates.
    #[serde(flatten)]
    pub all: GroupSummary,
    /// Updates flagged indoor.
    pub indoor: Option<GroupSummary>,
    /// Updates flagged outdoor.
    pub outdoor: Option<GroupSummary>,
    /// Updates on the map: ground truth within [`ON_MAP_RADIUS_M`] of a node (query drives may leave the mapped
    /// area, where no place recognition can succeed).
    pub on_map: Option<GroupSummary>,
}

impl SessionSummary {
    fn of(rs: &[&UpdateRecord]) -> Self {
        let flagged = rs.iter().any(|r| r.indoor.is_some());
        let split = |want: bool| {
            let g: Vec<&UpdateRecord> = rs
                .iter()
                .copied()
                .filter(|r| r.indoor == Some(want))
                .collect();
            (flagged && !g.is_empty()).then(|| GroupSummary::of(g.iter().copied()))
        };
        let on: Vec<&UpdateRecord> = rs
            .iter()
            .copied()
            .filter(|r| r.truth_to_map_m <= ON_MAP_RADIUS_M)
            .collect();
        Self {
            all: GroupSummary::of(rs.iter().copied()),
            indoor: split(true),
            outdoor: split(false),
            on_map: (!on.is_empty()).then(|| GroupSummary::of(on.iter().copied())),
        }
    }
}

/// One fine method's results over a group of updates.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct MethodGroup {
    /// Updates refined with the method.
    pub updates: usize,
    /// Share of them whose fine pose was accepted.
    pub accepted: f64,
    /// Errors of the output pose at every update (fine when accepted, else coarse): what the localizer running
    /// this method publishes. The headline figure.
    pub output: Option<PoseErrors>,
    /// Output errors over the updates on the map (ground truth within [`ON_MAP_RADIUS_M`] of a node).
    #[serde(default)]
    pub on_map: Option<PoseErrors>,
    /// Errors of the accepted fine poses only (secondary: it leaves out every update the method could not fix).
    pub accepted_only: Option<PoseErrors>,
    /// Output errors over the updates this method's localizer published as tracking (secondary).
    pub tracking: Option<PoseErrors>,
    /// Share of the off-map updates this method's localizer published as tracking.
    #[serde(default)]
    pub off_map_tracking: Option<f64>,
    /// Rejections by reason.
    pub rejections: BTreeMap<String, usize>,
    /// Wall time of the method per update, milliseconds.
    pub time_ms: ErrorStats,
    /// Of which matching + RANSAC + ICP, milliseconds.
    pub register_ms: ErrorStats,
}

impl MethodGroup {
    fn of(rs: &[&UpdateRecord], method: &str) -> Self {
        let pairs: Vec<(&UpdateRecord, &super::FineRecord)> = rs
            .iter()
            .filter_map(|r| {
                r.fine_methods
                    .iter()
                    .find(|f| f.method == method)
                    .map(|f| (*r, f))
            })
            .collect();
        let errors = |it: Vec<(f64, f64)>| {
            (!it.is_empty()).then(|| PoseErrors {
                position_m: ErrorStats::of(it.iter().map(|p| p.0)),
                yaw_deg: ErrorStats::of(it.iter().map(|p| p.1)),
            })
        };
        let mut rejections = BTreeMap::new();
        for (_, f) in &pairs {
            if let Some(r) = &f.rejection {
                *rejections.entry(r.clone()).or_default() += 1;
            }
        }
        let n = pairs.len();
        Self {
            updates: n,
            accepted: if n == 0 {
                0.0
            } else {
                pairs.iter().filter(|(_, f)| f.accepted).count() as f64 / n as f64
            },
            output: errors(
                pairs
                    .iter()
                    .map(|(_, f)| (f.output.error_m, f.output.error_deg))
                    .collect(),
            ),
            accepted_only: errors(
                pairs
                    .iter()
                    .filter(|(_, f)| f.accepted)
                    .filter_map(|(_, f)| f.fine.map(|p| (p.error_m, p.error_deg)))
                    .collect(),
            ),
            on_map: errors(
                pairs
                    .iter()
                    .filter(|(r, _)| r.truth_to_map_m <= ON_MAP_RADIUS_M)
                    .map(|(_, f)| (f.output.error_m, f.output.error_deg))
                    .collect(),
            ),
            tracking: errors(
                pairs
                    .iter()
                    .filter(|(_, f)| f.status == crate::localizer::Status::Tracking)
                    .map(|(_, f)| (f.output.error_m, f.output.error_deg))
                    .collect(),
            ),
            off_map_tracking: off_map_tracking(pairs.iter().map(|(r, f)| (*r, f.status))),
            rejections,
            time_ms: ErrorStats::of(pairs.iter().map(|(_, f)| f.ms)),
            register_ms: ErrorStats::of(pairs.iter().map(|(_, f)| f.register_ms)),
        }
    }
}

/// One fine method's summary per drive and overall.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct MethodSummary {
    /// Per drive, by name.
    pub sessions: BTreeMap<String, MethodGroup>,
    /// Over every update of every drive.
    pub overall: MethodGroup,
}

/// The fine methods of the records, in the order of their first appearance.
pub fn fine_method_names(records: &[UpdateRecord]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for f in records.iter().flat_map(|r| &r.fine_methods) {
        if !out.contains(&f.method) {
            out.push(f.method.clone());
        }
    }
    out
}

/// Mean and median of the per-update timings, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct TimingSummary {
    /// Descriptor (preprocessing + network).
    pub descriptor: ErrorStats,
    /// MCL update.
    pub mcl: ErrorStats,
    /// Fine registration.
    pub fine: ErrorStats,
}

/// The whole evaluation's summary (the `summary.json` / `--json` object).
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// Per drive, by name.
    pub sessions: BTreeMap<String, SessionSummary>,
    /// Over every update of every drive.
    pub overall: SessionSummary,
    /// Total updates.
    pub updates: usize,
    /// Timings.
    pub timing_ms: TimingSummary,
    /// Each evaluated fine method (`eval --fine a,b`), by name; empty for coarse-only runs.
    #[serde(default)]
    pub fine_methods: BTreeMap<String, MethodSummary>,
}

/// The first method's records of `v`; the secondary ones count only in the per-method figures.
fn leads<'a>(v: &[&'a UpdateRecord]) -> Vec<&'a UpdateRecord> {
    v.iter().copied().filter(|r| r.leads()).collect()
}

/// Summarises per-update records (any order; grouped by `session`).
pub fn summarize(records: &[UpdateRecord]) -> Summary {
    let mut by: BTreeMap<String, Vec<&UpdateRecord>> = BTreeMap::new();
    for r in records {
        by.entry(r.session.clone()).or_default().push(r);
    }
    let all: Vec<&UpdateRecord> = records.iter().collect();
    let lead = leads(&all);
    Summary {
        sessions: by
            .iter()
            .map(|(k, v)| (k.clone(), SessionSummary::of(&leads(v))))
            .collect(),
        overall: SessionSummary::of(&lead),
        updates: lead.len(),
        timing_ms: TimingSummary {
            descriptor: ErrorStats::of(lead.iter().map(|r| r.timing.descriptor_ms)),
            mcl: ErrorStats::of(lead.iter().map(|r| r.timing.mcl_ms)),
            fine: ErrorStats::of(lead.iter().filter_map(|r| r.timing.fine_ms)),
        },
        fine_methods: fine_method_names(records)
            .into_iter()
            .map(|m| {
                let s = MethodSummary {
                    sessions: by
                        .iter()
                        .map(|(k, v)| (k.clone(), MethodGroup::of(v, &m)))
                        .collect(),
                    overall: MethodGroup::of(&all, &m),
                };
                (m, s)
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::tests::record;

    /// A method's own fix where the first method's localizer gave none (scan tracking runs per localizer)
    /// counts in that method's figures only.
    #[test]
    fn secondary_records_count_only_for_their_methods() {
        let fine = |method: &str, error_m: f64| super::super::FineRecord {
            method: method.into(),
            output: super::super::ScoredPose {
                x: error_m,
                y: 0.0,
                yaw: 0.0,
                error_m,
                error_deg: 0.0,
            },
            accepted: false,
            fine: None,
            rejection: None,
            fitness: 0.5,
            rmse: 0.05,
            inliers: 100,
            ms: 1.0,
            register_ms: 1.0,
            status: crate::localizer::Status::Tracking,
            coarse: None,
        };
        let mut a = record("d", 1.0, 1.0, None);
        a.fine_methods = vec![fine("icp", 0.1), fine("fpfh+icp", 0.2)];
        let mut b = record("d", 9.0, 1.0, None);
        b.secondary = true;
        b.tracked = true;
        b.fine_methods = vec![fine("fpfh+icp", 0.4)];
        let s = summarize(&[a, b]);
        assert_eq!(s.updates, 1);
        assert_eq!(s.overall.all.updates, 1);
        let coarse = s.overall.all.coarse.expect("coarse");
        assert_eq!(
            coarse.position_m.median, 1.0,
            "the secondary record's coarse is not counted"
        );
        assert_eq!(s.sessions["d"].all.updates, 1);
        assert_eq!(s.fine_methods["icp"].overall.updates, 1);
        let f = &s.fine_methods["fpfh+icp"].overall;
        assert_eq!(f.updates, 2);
        let out = f.output.expect("output");
        assert!((out.position_m.mean - 0.3).abs() < 1e-12, "{out:?}");
    }

    #[test]
    fn statistics_by_hand() {
        let s = ErrorStats::of([3.0, 1.0, 2.0, 10.0, f64::NAN]);
        assert_eq!(s.count, 4);
        assert_eq!(s.median, 2.5);
        assert_eq!(s.mean, 4.0);
        assert_eq!(s.p90, 10.0);
        assert_eq!(s.max, 10.0);
        let s = ErrorStats::of([5.0, 1.0, 3.0]);
        assert_eq!((s.median, s.mean), (3.0, 3.0));
        assert!(ErrorStats::of([]).median.is_nan());
    }

    #[test]
    fn summary_groups_by_drive_and_segment() {
        // Drive a: errors 1, 2, 6 m (indoor, outdoor, outdoor); drive b: 4 m, no segment flags.
        let mut rs = vec![
            record("a", 1.0, 10.0, Some(true)),
            record("a", 2.0, 20.0, Some(false)),
            record("a", 6.0, 30.0, Some(false)),
            record("b", 4.0, 40.0, None),
        ];
        rs[2].truth_to_map_m = 12.0;
        let s = summarize(&rs);
        assert_eq!(s.updates, 4);
        let a = &s.sessions["a"];
        let c = a.all.coarse.unwrap();
        assert_eq!((c.position_m.median, c.position_m.mean), (2.0, 3.0));
        assert_eq!((c.yaw_deg.median, c.yaw_deg.mean), (20.0, 20.0));
        assert_eq!(
            a.indoor.as_ref().unwrap().coarse.unwrap().position_m.median,
            1.0
        );
        assert_eq!(
            a.outdoor.as_ref().unwrap().coarse.unwrap().position_m.mean,
            4.0
        );
        assert!((a.all.within_3m - 2.0 / 3.0).abs() < 1e-12);
        assert!(s.sessions["b"].indoor.is_none());
        let o = s.overall.all.coarse.unwrap();
        assert_eq!((o.position_m.median, o.position_m.mean), (3.0, 3.25));
        assert!(s.overall.all.fine.is_none());
        // The 6 m update lies 12 m off the map: on-map errors 1, 2, 4 m.
        let on = s.overall.on_map.as_ref().unwrap();
        assert_eq!(on.updates, 3);
        assert_eq!(on.coarse.unwrap().position_m.median, 2.0);
        assert_eq!(s.sessions["a"].on_map.as_ref().unwrap().updates, 2);
    }
}
