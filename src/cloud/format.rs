//! One entry point for point files: [`CloudFormat`] (chosen from the name, or given explicitly as `--format`),
//! [`read_cloud`] returning a [`ReadReport`] (the cloud with NaN/Inf points dropped and counted) and
//! [`write_cloud`].
//!
//! This module only dispatches to the per-format modules; it applies no frame conversion (NCLT's REP-103 flip
//! belongs to the dataset layer) and no filtering beyond dropping non-finite points.

use super::{CloudError, PointCloud, kitti, nclt, pcd, ply};
use std::path::Path;
use std::str::FromStr;

/// A point-file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum CloudFormat {
    /// NCLT `velodyne_sync/<utime>.bin` (u16 packed, 8 bytes a point).
    Nclt,
    /// NCLT `velodyne_hits.bin` packet stream (read as all hits of all packets).
    NcltHits,
    /// KITTI `.bin` (float32 x, y, z, reflectance).
    Kitti,
    /// Plain float32 x, y, z.
    Xyz32,
    /// PCL PCD (written binary).
    Pcd,
    /// PLY (written binary little-endian).
    Ply,
}

impl CloudFormat {
    /// Every format, in the order `--format` lists them.
    pub const ALL: [CloudFormat; 6] = [
        CloudFormat::Nclt,
        CloudFormat::NcltHits,
        CloudFormat::Kitti,
        CloudFormat::Xyz32,
        CloudFormat::Pcd,
        CloudFormat::Ply,
    ];

    /// The name used by `--format` and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            CloudFormat::Nclt => "nclt",
            CloudFormat::NcltHits => "nclt-hits",
            CloudFormat::Kitti => "kitti",
            CloudFormat::Xyz32 => "xyz32",
            CloudFormat::Pcd => "pcd",
            CloudFormat::Ply => "ply",
        }
    }

    /// Chooses the format from the file name alone. `.pcd`, `.ply` and `.xyz32` are unambiguous; a `.bin` file is
    /// NCLT when it is `velodyne_hits.bin`, lies in `velodyne_sync/` or has a 16-digit microsecond stem, KITTI when it
    /// lies in `velodyne/` or has a 6-digit frame stem; other `.bin` files are not guessed here (see
    /// [`CloudFormat::detect`]).
    pub fn from_name(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let parent = path
            .parent()
            .and_then(|p| p.file_name())
            .and_then(|s| s.to_str())
            .unwrap_or("");
        let digits = |n: usize| stem.len() == n && stem.bytes().all(|b| b.is_ascii_digit());
        match ext.as_str() {
            "pcd" => Some(CloudFormat::Pcd),
            "ply" => Some(CloudFormat::Ply),
            "xyz32" => Some(CloudFormat::Xyz32),
            "bin" if stem == "velodyne_hits" => Some(CloudFormat::NcltHits),
            "bin" if parent == "velodyne_sync" || digits(16) => Some(CloudFormat::Nclt),
            "bin" if parent == "velodyne" || digits(6) => Some(CloudFormat::Kitti),
            _ => None,
        }
    }

    /// [`CloudFormat::from_name`], then for a remaining `.bin` the file size: a multiple of 16 bytes is taken as
    /// KITTI, else a multiple of 12 as `xyz32` (pass the format explicitly when that guess is wrong).
    pub fn detect(path: &Path) -> Result<Self, CloudError> {
        let meta = std::fs::metadata(path).map_err(|e| CloudError::io(path, e))?;
        if meta.is_dir() {
            return Err(CloudError::IsDirectory {
                path: path.to_path_buf(),
            });
        }
        if let Some(f) = Self::from_name(path) {
            return Ok(f);
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_string();
        if ext.eq_ignore_ascii_case("bin") {
            let len = meta.len();
            if len % 16 == 0 {
                return Ok(CloudFormat::Kitti);
            }
            if len % 12 == 0 {
                return Ok(CloudFormat::Xyz32);
            }
            return Err(CloudError::BinSize {
                path: path.to_path_buf(),
                len,
            });
        }
        Err(CloudError::UnknownFormat {
            path: path.to_path_buf(),
            ext,
        })
    }
}

impl std::fmt::Display for CloudFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for CloudFormat {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.to_ascii_lowercase();
        let alias = match s.as_str() {
            "velodyne_sync" | "nclt-sync" => "nclt",
            "velodyne_hits" | "hits" => "nclt-hits",
            "xyz" => "xyz32",
            other => other,
        };
        Self::ALL
            .into_iter()
            .find(|f| f.name() == alias)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|f| f.name()).collect();
                format!("unknown format {s:?}; expected one of {}", names.join(", "))
            })
    }
}

/// A cloud read from a file, with what was dropped on the way.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadReport {
    /// The finite points (attributes carried along).
    pub cloud: PointCloud,
    /// The format it was read as.
    pub format: CloudFormat,
    /// Points dropped for a NaN or infinite coordinate.
    pub non_finite_dropped: usize,
    /// Bytes skipped while resynchronising a `velodyne_hits.bin` stream (0 for other formats).
    pub skipped_bytes: usize,
}

/// Reads a point file as `format`, or as [`CloudFormat::detect`] finds it. NaN/Inf points are dropped and
/// counted; a 0-byte file is [`CloudError::Empty`] (a scan with no points is a broken scan).
pub fn read_cloud(path: &Path, format: Option<CloudFormat>) -> Result<ReadReport, CloudError> {
    let format = match format {
        Some(f) => f,
        None => CloudFormat::detect(path)?,
    };
    let meta = std::fs::metadata(path).map_err(|e| CloudError::io(path, e))?;
    if meta.is_dir() {
        return Err(CloudError::IsDirectory {
            path: path.to_path_buf(),
        });
    }
    if meta.len() == 0 {
        return Err(CloudError::Empty {
            path: path.to_path_buf(),
        });
    }
    let mut skipped_bytes = 0;
    let raw = match format {
        CloudFormat::Nclt => nclt::read_velodyne_sync(path)?,
        CloudFormat::NcltHits => {
            let hits = nclt::read_velodyne_hits(path)?;
            skipped_bytes = hits.skipped_bytes;
            let mut all = PointCloud {
                points: Vec::with_capacity(hits.total_hits()),
                intensity: Some(Vec::new()),
                ring: Some(Vec::new()),
            };
            for p in hits.packets {
                all.points.extend(p.cloud.points);
                if let (Some(a), Some(b)) = (all.intensity.as_mut(), p.cloud.intensity) {
                    a.extend(b);
                }
                if let (Some(a), Some(b)) = (all.ring.as_mut(), p.cloud.ring) {
                    a.extend(b);
                }
            }
            all
        }
        CloudFormat::Kitti => kitti::read_kitti_bin(path)?,
        CloudFormat::Xyz32 => kitti::read_xyz32(path)?,
        CloudFormat::Pcd => pcd::read_pcd(path)?,
        CloudFormat::Ply => ply::read_ply(path)?,
    };
    let (cloud, non_finite_dropped) = if raw.points.iter().all(|p| p.iter().all(|v| v.is_finite()))
    {
        (raw, 0)
    } else {
        raw.without_non_finite()
    };
    Ok(ReadReport {
        cloud,
        format,
        non_finite_dropped,
        skipped_bytes,
    })
}

/// Writes a cloud as `format`, or as the file name says ([`CloudFormat::from_name`]; a `.bin` with no NCLT or
/// KITTI naming is an [`CloudError::UnknownFormat`] — pass the format).
pub fn write_cloud(
    path: &Path,
    cloud: &PointCloud,
    format: Option<CloudFormat>,
) -> Result<(), CloudError> {
    let format = format
        .or_else(|| CloudFormat::from_name(path))
        .ok_or_else(|| CloudError::UnknownFormat {
            path: path.to_path_buf(),
            ext: path
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("")
                .to_string(),
        })?;
    match format {
        CloudFormat::Nclt => nclt::write_velodyne_sync(path, cloud),
        CloudFormat::NcltHits => {
            let bytes = nclt::encode_velodyne_hits(&[(0, cloud.clone())], path)?;
            std::fs::write(path, bytes).map_err(|e| CloudError::io(path, e))
        }
        CloudFormat::Kitti => kitti::write_kitti_bin(path, cloud),
        CloudFormat::Xyz32 => kitti::write_xyz32(path, cloud),
        CloudFormat::Pcd => pcd::write_pcd(path, cloud, pcd::PcdEncoding::Binary),
        CloudFormat::Ply => ply::write_ply(path, cloud, false),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn names_and_parsing() {
        let f = |s: &str| CloudFormat::from_name(Path::new(s));
        assert_eq!(
            f("/a/velodyne_sync/1326652795280148.bin"),
            Some(CloudFormat::Nclt)
        );
        assert_eq!(
            f("/a/2012-01-15/velodyne_hits.bin"),
            Some(CloudFormat::NcltHits)
        );
        assert_eq!(f("/s/00/velodyne/000094.bin"), Some(CloudFormat::Kitti));
        assert_eq!(f("x.PCD"), Some(CloudFormat::Pcd));
        assert_eq!(f("x.ply"), Some(CloudFormat::Ply));
        assert_eq!(f("points.bin"), None);
        assert_eq!(f("scan.las"), None);
        for fmt in CloudFormat::ALL {
            assert_eq!(fmt.name().parse::<CloudFormat>(), Ok(fmt));
        }
        assert!("las".parse::<CloudFormat>().unwrap_err().contains("xyz32"));
    }

    #[test]
    fn read_write_dispatch_drops_non_finite() {
        let dir = tempfile::tempdir().unwrap();
        let c = PointCloud::from_points(vec![
            Point3::new(1.0, 2.0, 3.0),
            Point3::new(f32::NAN, 0.0, 0.0),
            Point3::new(0.0, f32::NEG_INFINITY, 0.0),
            Point3::new(4.0, 5.0, 6.0),
        ]);
        for name in ["a.pcd", "a.ply", "a.xyz32"] {
            let p = dir.path().join(name);
            write_cloud(&p, &c, None).unwrap();
            let r = read_cloud(&p, None).unwrap();
            assert_eq!(r.non_finite_dropped, 2, "{name}");
            assert_eq!(r.cloud.len(), 2);
        }
        let p = dir.path().join("scan.las");
        let e = read_cloud(&p, None).unwrap_err();
        assert!(matches!(e, CloudError::Io { .. }), "{e}");
        assert!(e.to_string().ends_with("scan.las: not found"), "{e}");
        std::fs::write(&p, b"LASF").unwrap();
        let e = read_cloud(&p, None).unwrap_err();
        assert!(matches!(e, CloudError::UnknownFormat { .. }));
        assert!(e.to_string().contains("scan.las"));
        let e = read_cloud(dir.path(), None).unwrap_err();
        assert!(matches!(e, CloudError::IsDirectory { .. }), "{e}");
        assert!(
            e.to_string().ends_with("is a directory, not a scan file"),
            "{e}"
        );
        assert!(write_cloud(&dir.path().join("x.bin"), &c, None).is_err());
        // Size-based guess for an unnamed .bin.
        let p = dir.path().join("points.bin");
        write_cloud(&p, &c.select(&[0, 3, 0]), Some(CloudFormat::Xyz32)).unwrap();
        assert_eq!(CloudFormat::detect(&p).unwrap(), CloudFormat::Xyz32);
        let empty = dir.path().join("000001.bin");
        std::fs::write(&empty, b"").unwrap();
        let e = read_cloud(&empty, None).unwrap_err();
        assert!(matches!(e, CloudError::Empty { .. }) && e.to_string().contains("000001.bin"));
    }
}
