//! Report files of an evaluation from its per-update records: `results.csv` (one row per update), `summary.json`
//! ([`Summary`]) and `tables.md` (the paper's Tables 6–7 layout, plus indoor/outdoor rows like Tables 9–10).
//! Writers only; the statistics are in [`super::stats`].

use super::stats::{GroupSummary, MethodGroup, Summary, fine_method_names, summarize};
use super::{EvalError, UpdateRecord};
use std::fmt::Write as _;
use std::path::Path;

/// Column names of `results.csv`.
pub const RESULTS_HEADER: &str = "session,update,iteration,scan_index,stamp_ns,gt_x,gt_y,gt_yaw,coarse_x,coarse_y,coarse_yaw,coarse_error_m,coarse_error_deg,fine_x,fine_y,fine_yaw,fine_error_m,fine_error_deg,status,indoor,truth_to_map_m,spread_m,n_eff,descriptor_ms,mcl_ms,fine_ms,match_distance,recognised,tracked,secondary";

fn status_name(s: crate::localizer::Status) -> &'static str {
    use crate::localizer::Status::*;
    match s {
        Initializing => "initializing",
        Converging => "converging",
        Tracking => "tracking",
        Lost => "lost",
        Unconfirmed => "unconfirmed",
    }
}

/// Columns appended to `results.csv` for each evaluated fine method, after `<slug>_` (the method name with `+`
/// written `_`, e.g. `fpfh_icp_error_m`).
pub const FINE_METHOD_COLUMNS: [&str; 11] = [
    "x",
    "y",
    "yaw",
    "error_m",
    "error_deg",
    "accepted",
    "rejection",
    "fitness",
    "rmse",
    "inliers",
    "ms",
];

/// A method name as a column prefix (`dlf+icp` → `dlf_icp`).
pub fn method_slug(m: &str) -> String {
    m.replace('+', "_")
}

/// The CSV text of the records (header + one row each; empty fields for absent fine poses / flags). The first
/// columns are [`RESULTS_HEADER`]; each fine method of the run appends [`FINE_METHOD_COLUMNS`].
pub fn results_csv(records: &[UpdateRecord]) -> String {
    let methods = fine_method_names(records);
    let mut s = String::from(RESULTS_HEADER);
    for m in &methods {
        for c in FINE_METHOD_COLUMNS {
            let _ = write!(s, ",{}_{c}", method_slug(m));
        }
    }
    s.push('\n');
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.4}"));
    for r in records {
        let f = r.fine;
        let _ = writeln!(
            s,
            "{},{},{},{},{},{:.4},{:.4},{:.5},{:.4},{:.4},{:.5},{:.4},{:.3},{},{},{},{},{},{},{},{:.3},{:.4},{:.2},{:.3},{:.3},{},{},{},{},{}",
            r.session,
            r.update,
            r.iteration,
            r.scan_index,
            r.stamp_ns,
            r.truth[0],
            r.truth[1],
            r.truth[2],
            r.coarse.x,
            r.coarse.y,
            r.coarse.yaw,
            r.coarse.error_m,
            r.coarse.error_deg,
            opt(f.map(|f| f.x)),
            opt(f.map(|f| f.y)),
            opt(f.map(|f| f.yaw)),
            opt(f.map(|f| f.error_m)),
            opt(f.map(|f| f.error_deg)),
            status_name(r.status),
            r.indoor.map_or("", |b| if b { "1" } else { "0" }),
            r.truth_to_map_m,
            r.spread_m,
            r.n_eff,
            r.timing.descriptor_ms,
            r.timing.mcl_ms,
            opt(r.timing.fine_ms),
            opt(r.match_distance.map(f64::from)),
            u8::from(r.recognised),
            u8::from(r.tracked),
            u8::from(r.secondary),
        );
        s.pop();
        for m in &methods {
            match r.fine_methods.iter().find(|f| &f.method == m) {
                Some(f) => {
                    let _ = write!(
                        s,
                        ",{:.4},{:.4},{:.5},{:.4},{:.3},{},{},{:.4},{:.4},{},{:.3}",
                        f.output.x,
                        f.output.y,
                        f.output.yaw,
                        f.output.error_m,
                        f.output.error_deg,
                        u8::from(f.accepted),
                        f.rejection.as_deref().unwrap_or(""),
                        f.fitness,
                        f.rmse,
                        f.inliers,
                        f.ms
                    );
                }
                None => s.push_str(&",".repeat(FINE_METHOD_COLUMNS.len())),
            }
        }
        s.push('\n');
    }
    s
}

/// The paper's name of a fine method's row (`dlf+icp` → `MCL-DLF+ICP`).
pub fn paper_name(method: &str) -> String {
    format!("MCL-{}", method.to_uppercase())
}

fn method_row(s: &mut String, drive: &str, name: &str, g: &MethodGroup) {
    let pe = |e: Option<super::stats::PoseErrors>| match e {
        Some(e) => format!(
            "{:.2} / {:.2} | {:.2} / {:.2}",
            e.position_m.median, e.position_m.mean, e.yaw_deg.median, e.yaw_deg.mean
        ),
        None => "– | –".into(),
    };
    let pos = |e: Option<super::stats::PoseErrors>| {
        e.map_or("–".into(), |e| {
            format!("{:.2} / {:.2}", e.position_m.median, e.position_m.mean)
        })
    };
    let share = |v: Option<f64>| v.map_or("–".into(), |v| format!("{:.0} %", 100.0 * v));
    let _ = writeln!(
        s,
        "| {drive} | {name} | {} | {:.0} % | {} | {} | {} | {} | {} | {:.1} / {:.1} | {:.1} / {:.1} |",
        g.updates,
        100.0 * g.accepted,
        pe(g.output),
        pos(g.on_map),
        share(g.off_map_tracking),
        pe(g.tracking),
        pos(g.accepted_only),
        g.time_ms.median,
        g.time_ms.mean,
        g.register_ms.median,
        g.register_ms.mean
    );
}

/// The fine section (the paper's Tables 6–7 with one row per method): per drive, the coarse filter (MCL) and each
/// method's output pose (fine when accepted, coarse otherwise); empty for coarse-only runs.
pub fn fine_tables_md(summary: &Summary, records: &[UpdateRecord]) -> String {
    let methods = fine_method_names(records);
    if methods.is_empty() {
        return String::new();
    }
    let mut s = String::from("\n## Fine localization (the paper's Tables 6–7)\n\n");
    s.push_str(
        "One localizer per method (the daemon's, fine stage and tracking logic included). Headline: the output \
         pose at every update (the fine pose when accepted, else the coarse one), median / mean; on the map: \
         ground truth within 5 m of a node; off-map tracking: share of off-map updates published as tracking. \
         Secondary: \"tracking\" (updates published as tracking) and \"accepted only\" (accepted fine poses). \
         MCL is the first method's coarse filter. Fine ms: one update's fine stage; the methods share one cache \
         of prepared node targets, so a node's ICP targets and local features are computed by the first method \
         that needs them (in the order listed), and a later method's column leaves that cost out.\n\n",
    );
    s.push_str("| Drive | Method | Updates | Accepted | Position m | Yaw deg | On-map position m | Off-map tracking | Tracking position m | Tracking yaw deg | Accepted-only position m | Fine ms | Match+RANSAC+ICP ms |\n");
    s.push_str("|---|---|---:|---:|---|---|---|---:|---|---|---|---:|---:|\n");
    let coarse_row = |s: &mut String, drive: &str, g: &GroupSummary, rs: &[&UpdateRecord]| {
        let tracking: Vec<&UpdateRecord> = rs
            .iter()
            .copied()
            .filter(|r| r.status == crate::localizer::Status::Tracking)
            .collect();
        let t = GroupSummary::of(tracking.iter().copied());
        let on: Vec<&UpdateRecord> = rs
            .iter()
            .copied()
            .filter(|r| r.truth_to_map_m <= super::stats::ON_MAP_RADIUS_M)
            .collect();
        let on = GroupSummary::of(on.iter().copied());
        let on_pos = on.coarse.map_or("–".into(), |e| {
            format!("{:.2} / {:.2}", e.position_m.median, e.position_m.mean)
        });
        let off = g
            .off_map_tracking
            .map_or("–".into(), |v| format!("{:.0} %", 100.0 * v));
        let _ = writeln!(
            s,
            "| {drive} | MCL | {} | – | {} | {on_pos} | {off} | {} | – | – | – |",
            g.updates,
            cell(Some(g), false),
            cell(Some(&t), false)
        );
    };
    let mut drives: Vec<(&str, &GroupSummary)> = summary
        .sessions
        .iter()
        .map(|(k, v)| (k.as_str(), &v.all))
        .collect();
    drives.push(("**Overall**", &summary.overall.all));
    for (drive, g) in drives {
        let rs: Vec<&UpdateRecord> = records
            .iter()
            .filter(|r| r.leads() && (drive == "**Overall**" || r.session == drive))
            .collect();
        coarse_row(&mut s, drive, g, &rs);
        for m in &methods {
            let Some(ms) = summary.fine_methods.get(m) else {
                continue;
            };
            let mg = if drive == "**Overall**" {
                Some(&ms.overall)
            } else {
                ms.sessions.get(drive)
            };
            if let Some(mg) = mg {
                method_row(&mut s, drive, &paper_name(m), mg);
            }
        }
    }
    s.push_str("\nRejections (overall): ");
    let parts: Vec<String> = methods
        .iter()
        .filter_map(|m| summary.fine_methods.get(m).map(|ms| (m, ms)))
        .map(|(m, ms)| {
            let r: Vec<String> = ms
                .overall
                .rejections
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            format!(
                "{} {}",
                paper_name(m),
                if r.is_empty() {
                    "none".into()
                } else {
                    r.join(", ")
                }
            )
        })
        .collect();
    s.push_str(&parts.join("; "));
    s.push_str(".\n");
    s
}

fn cell(g: Option<&GroupSummary>, fine: bool) -> String {
    let e = g.and_then(|g| if fine { g.fine } else { g.coarse });
    match e {
        Some(e) => format!(
            "{:.2} / {:.2} | {:.2} / {:.2}",
            e.position_m.median, e.position_m.mean, e.yaw_deg.median, e.yaw_deg.mean
        ),
        None => "– | –".into(),
    }
}

/// The markdown tables: per drive + Overall (coarse and, named by `fine_method`, the accepted fine poses of the
/// run's first fine method; median / mean), then the on-map and indoor/outdoor tables, each only where it differs
/// from the first table (a sentence says so otherwise).
pub fn tables_md(summary: &Summary, title: &str, fine_method: Option<&str>) -> String {
    let mut s = format!("# {title}\n\n");
    s.push_str("Errors as median / mean over every update (position in m, yaw in deg).");
    let fine = match fine_method {
        Some(m) => {
            let _ = write!(
                s,
                " \"{0} accepted\": the fine poses of {0} where it was accepted; each method's output at every \
                 update (fine where accepted, else coarse) is in the fine table below.",
                paper_name(m)
            );
            format!("{} accepted", paper_name(m))
        }
        None => "Fine".to_string(),
    };
    s.push_str("\n\n");
    let header = format!(
        "| Drive | Updates | Coarse position m | Coarse yaw deg | {fine} position m | {fine} yaw deg | < 3 m | Tracking |\n\
         |---|---:|---|---|---|---|---:|---:|\n"
    );
    s.push_str(&header);
    let row = |s: &mut String, name: &str, g: &GroupSummary| {
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {:.0} % | {:.0} % |",
            g.updates,
            cell(Some(g), false),
            cell(Some(g), true),
            100.0 * g.within_3m,
            100.0 * g.tracking
        );
    };
    for (name, ss) in &summary.sessions {
        row(&mut s, name, &ss.all);
    }
    row(&mut s, "**Overall**", &summary.overall.all);
    let radius = super::stats::ON_MAP_RADIUS_M;
    let on_map = summary.overall.on_map.as_ref().map_or(0, |g| g.updates);
    if on_map == summary.overall.all.updates {
        let _ = writeln!(
            s,
            "\nEvery update lies on the map (ground truth within {radius} m of a map node): the on-map figures \
             are those of the table above."
        );
    } else if on_map == 0 {
        let _ = writeln!(
            s,
            "\nNo update lies on the map (ground truth within {radius} m of a map node)."
        );
    } else {
        let _ = writeln!(
            s,
            "\n## On the map (ground truth within {radius} m of a map node)\n"
        );
        s.push_str(&header);
        for (name, ss) in &summary.sessions {
            if let Some(g) = &ss.on_map {
                row(&mut s, name, g);
            }
        }
        if let Some(g) = &summary.overall.on_map {
            row(&mut s, "**Overall**", g);
        }
    }
    let has_segments = summary
        .sessions
        .values()
        .any(|v| v.indoor.is_some() || v.outdoor.is_some());
    // A drive with only indoor or only outdoor updates repeats its row of the first table.
    let split = summary
        .sessions
        .values()
        .any(|v| v.indoor.is_some() && v.outdoor.is_some());
    if has_segments && !split {
        s.push_str(
            "\nEach drive is wholly indoor or wholly outdoor (segments.csv): the indoor / outdoor figures are \
             those of the table above.\n",
        );
    } else if split {
        s.push_str("\n## Indoor / outdoor (from segments.csv)\n\n");
        let _ = writeln!(
            s,
            "| Drive | Segment | Updates | Coarse position m | Coarse yaw deg | {fine} position m | {fine} yaw deg | < 3 m | Tracking |"
        );
        s.push_str("|---|---|---:|---|---|---|---|---:|---:|\n");
        let mut seg = |name: &str, label: &str, g: &Option<GroupSummary>| {
            if let Some(g) = g {
                let _ = writeln!(
                    s,
                    "| {name} | {label} | {} | {} | {} | {:.0} % | {:.0} % |",
                    g.updates,
                    cell(Some(g), false),
                    cell(Some(g), true),
                    100.0 * g.within_3m,
                    100.0 * g.tracking
                );
            }
        };
        for (name, ss) in &summary.sessions {
            seg(name, "indoor", &ss.indoor);
            seg(name, "outdoor", &ss.outdoor);
        }
        seg("**Overall**", "indoor", &summary.overall.indoor);
        seg("**Overall**", "outdoor", &summary.overall.outdoor);
    }
    let t = &summary.timing_ms;
    let _ = writeln!(
        s,
        "\nTimings per update (median / mean ms): descriptor {:.1} / {:.1}, MCL {:.2} / {:.2}.",
        t.descriptor.median, t.descriptor.mean, t.mcl.median, t.mcl.mean
    );
    s
}

fn write(path: &Path, text: &str) -> Result<(), EvalError> {
    std::fs::write(path, text).map_err(|e| EvalError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// Writes `results.csv`, `summary.json` (with `extra` merged in at the top level) and `tables.md` into `dir`
/// (created); returns the summary.
pub fn write_report(
    dir: &Path,
    records: &[UpdateRecord],
    title: &str,
    extra: serde_json::Value,
) -> Result<Summary, EvalError> {
    std::fs::create_dir_all(dir).map_err(|e| EvalError::Write {
        path: dir.to_path_buf(),
        reason: e.to_string(),
    })?;
    let summary = summarize(records);
    write(&dir.join("results.csv"), &results_csv(records))?;
    let mut json = summary_json(&summary);
    if let (Some(obj), serde_json::Value::Object(more)) = (json.as_object_mut(), extra) {
        obj.extend(more);
    }
    write(
        &dir.join("summary.json"),
        &serde_json::to_string_pretty(&json).unwrap_or_default(),
    )?;
    let methods = fine_method_names(records);
    let mut md = tables_md(&summary, title, methods.first().map(String::as_str));
    md.push_str(&fine_tables_md(&summary, records));
    write(&dir.join("tables.md"), &md)?;
    Ok(summary)
}

/// The summary as JSON (NaN statistics become null).
pub fn summary_json(summary: &Summary) -> serde_json::Value {
    serde_json::to_value(summary).unwrap_or(serde_json::Value::Null)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::tests::record;

    #[test]
    fn report_files_and_layout() {
        let dir = tempfile::tempdir().unwrap();
        let rs = vec![
            record("2025-06-15", 1.0, 10.0, Some(true)),
            record("2025-06-15", 3.0, 20.0, Some(false)),
        ];
        let s = write_report(dir.path(), &rs, "t", serde_json::json!({"map": "m"})).unwrap();
        assert_eq!(s.updates, 2);
        let csv = std::fs::read_to_string(dir.path().join("results.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        let cols = RESULTS_HEADER.split(',').count();
        assert!(lines.iter().all(|l| l.split(',').count() == cols));
        assert!(lines[1].contains(",tracking,1,"));
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("summary.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(json["overall"]["coarse"]["position_m"]["median"], 2.0);
        assert_eq!(json["overall"]["coarse"]["yaw_deg"]["mean"], 15.0);
        assert!(json["overall"]["fine"].is_null());
        assert_eq!(json["updates"], 2);
        assert_eq!(json["map"], "m");
        let md = std::fs::read_to_string(dir.path().join("tables.md")).unwrap();
        assert!(
            md.contains("| **Overall** | 2 | 2.00 / 2.00 | 15.00 / 15.00 | – | – |"),
            "{md}"
        );
        assert!(
            md.contains("| 2025-06-15 | indoor | 1 | 1.00 / 1.00 | 10.00 / 10.00"),
            "{md}"
        );
    }

    #[test]
    fn tables_that_repeat_the_first_one_are_replaced_by_a_sentence() {
        let mut rs = vec![
            record("2025-06-15", 1.0, 10.0, Some(false)),
            record("2025-06-15", 3.0, 20.0, Some(false)),
        ];
        let md = tables_md(&summarize(&rs), "t", Some("dlf+icp"));
        assert_eq!(md.matches("| **Overall** |").count(), 1, "{md}");
        assert!(md.contains("Every update lies on the map"), "{md}");
        assert!(md.contains("wholly indoor or wholly outdoor"), "{md}");
        assert!(md.contains("MCL-DLF+ICP accepted position m"), "{md}");
        assert_eq!(md.lines().filter(|l| l.starts_with("# ")).count(), 1);
        rs[1].truth_to_map_m = 50.0;
        let md = tables_md(&summarize(&rs), "t", None);
        assert!(md.contains("## On the map"), "{md}");
        assert_eq!(md.matches("| **Overall** |").count(), 2, "{md}");
    }
}
