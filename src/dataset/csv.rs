//! Stamped numeric CSV rows (NCLT ground truth / odometry / segments, UMH `data.csv`) and their conversion to a
//! [`Trajectory`].
//!
//! Policy, the same for every file: blank lines and `#` comment lines are skipped, and so is a first line that is
//! not numeric (a header); a row with too few columns or a value that does not parse is an error naming the file
//! and line (a broken file should be noticed, not thinned silently); a row with a NaN or infinite value is dropped
//! and counted (NCLT ground truth has such rows). The first column is an integer stamp, parsed exactly as i64
//! (nanosecond stamps do not fit an f64); a decimal stamp such as `1.5e9` is accepted only when it is integral.
//! Nothing here knows a dataset's column meaning.

use super::DatasetError;
use crate::geometry::{Pose, StampNs, Trajectory};
use std::path::Path;

/// Rows read from a stamped CSV.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StampedRows {
    /// `(line number (1-based), stamp, values after the stamp)` of each kept row, in file order.
    pub rows: Vec<(usize, i64, Vec<f64>)>,
    /// Rows dropped for a NaN or infinite value.
    pub non_finite_dropped: usize,
}

fn parse_stamp(s: &str) -> Option<i64> {
    if let Ok(v) = s.parse::<i64>() {
        return Some(v);
    }
    let f = s.parse::<f64>().ok()?;
    (f.is_finite() && f.fract() == 0.0 && f.abs() < 9.0e15).then_some(f as i64)
}

/// Reads a stamped CSV whose rows have at least `1 + min_values` columns (extra columns are ignored).
pub fn read_stamped_csv(path: &Path, min_values: usize) -> Result<StampedRows, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    parse_stamped_csv(&text, min_values, path)
}

/// Parses the text of a stamped CSV (`path` is only used in errors); see the module documentation.
pub fn parse_stamped_csv(
    text: &str,
    min_values: usize,
    path: &Path,
) -> Result<StampedRows, DatasetError> {
    let mut out = StampedRows::default();
    let mut first_content = true;
    for (i, line) in text.lines().enumerate() {
        let lineno = i + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        let is_first = std::mem::replace(&mut first_content, false);
        let Some(stamp) = parse_stamp(cols[0]) else {
            if is_first && cols[0].parse::<f64>().is_err() {
                continue; // header row
            }
            return Err(DatasetError::malformed(
                path,
                lineno,
                format!("stamp {:?} is not an integer", cols[0]),
            ));
        };
        if cols.len() < 1 + min_values {
            return Err(DatasetError::malformed(
                path,
                lineno,
                format!(
                    "{} columns, expected at least {}",
                    cols.len(),
                    1 + min_values
                ),
            ));
        }
        let mut values = Vec::with_capacity(cols.len() - 1);
        for (c, s) in cols[1..].iter().enumerate() {
            let v = s.parse::<f64>().map_err(|_| {
                DatasetError::malformed(
                    path,
                    lineno,
                    format!("column {}: {s:?} is not a number", c + 2),
                )
            })?;
            values.push(v);
        }
        if values[..min_values].iter().any(|v| !v.is_finite()) {
            out.non_finite_dropped += 1;
            continue;
        }
        out.rows.push((lineno, stamp, values));
    }
    Ok(out)
}

/// Builds a trajectory from rows: `to_pose(values)` makes each pose (an error there names the row's line), rows are
/// sorted by stamp and rows repeating a stamp are dropped. Returns the trajectory and the number dropped.
pub fn trajectory_from_rows(
    rows: &StampedRows,
    stamp_scale: i64,
    path: &Path,
    to_pose: impl Fn(&[f64]) -> Result<Pose, crate::geometry::GeometryError>,
) -> Result<(Trajectory, usize), DatasetError> {
    let mut items: Vec<(StampNs, Pose)> = Vec::with_capacity(rows.rows.len());
    for (line, stamp, values) in &rows.rows {
        let pose = to_pose(values).map_err(|source| DatasetError::BadPose {
            path: path.to_path_buf(),
            line: *line,
            source,
        })?;
        let t = stamp.checked_mul(stamp_scale).ok_or_else(|| {
            DatasetError::malformed(path, *line, format!("stamp {stamp} overflows nanoseconds"))
        })?;
        items.push((t, pose));
    }
    items.sort_by_key(|(t, _)| *t);
    let before = items.len();
    items.dedup_by_key(|(t, _)| *t);
    let dropped = before - items.len();
    let (stamps, poses) = items.into_iter().unzip();
    let traj = Trajectory::new(stamps, poses).map_err(|source| DatasetError::BadPose {
        path: path.to_path_buf(),
        line: 0,
        source,
    })?;
    Ok((traj, dropped))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xy_yaw;

    #[test]
    fn header_comments_nan_and_errors() {
        let p = Path::new("/g/groundtruth.csv");
        let text = "#timestamp [ns],x,y\n\n1670422966055838464,1.0,2.0\n5,nan,1\n7,3,4,99\n";
        let r = parse_stamped_csv(text, 2, p).unwrap();
        assert_eq!(r.rows.len(), 2);
        assert_eq!(r.rows[0].1, 1_670_422_966_055_838_464);
        assert_eq!(r.non_finite_dropped, 1);
        let r = parse_stamped_csv("utime,x\n1,2\n", 1, p).unwrap();
        assert_eq!(r.rows.len(), 1);
        let e = parse_stamped_csv("1,2,3\n2,abc,3\n", 2, p).unwrap_err();
        assert!(e.to_string().contains("/g/groundtruth.csv:2") && e.to_string().contains("abc"));
        let e = parse_stamped_csv("1,2,3\n2,3\n", 2, p).unwrap_err();
        assert!(e.to_string().contains(":2: 2 columns"));
        let e = parse_stamped_csv("1,2\nfoo,3\n", 1, p).unwrap_err();
        assert!(e.to_string().contains(":2:"));
    }

    #[test]
    fn trajectory_sorted_and_deduplicated() {
        let p = Path::new("t.csv");
        let r = parse_stamped_csv("3,3\n1,1\n3,4\n2,2\n", 1, p).unwrap();
        let (t, dropped) =
            trajectory_from_rows(&r, 1000, p, |v| Ok(pose_from_xy_yaw(v[0], 0.0, 0.0))).unwrap();
        assert_eq!(dropped, 1);
        assert_eq!(t.stamps(), &[1000, 2000, 3000]);
    }
}
