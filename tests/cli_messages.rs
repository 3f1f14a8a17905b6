//! The messages a new user meets, as the binaries print them: one cause, stated once, naming the file, no debug
//! dumps, no colour codes in a log; the help texts and summaries that issue 18 found inconsistent.

use std::path::Path;
use std::process::{Command, Output};

const SAMPLES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/data/samples");
const BIN: &str = env!("CARGO_BIN_EXE_mcl-dlf");
const REPLAY: &str = env!("CARGO_BIN_EXE_mcl-dlf-replay");

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// The failed run's stderr, checked for the things no message may hold.
fn error_of(out: &Output) -> String {
    assert!(
        !out.status.success(),
        "expected a failure: {}",
        text(&out.stdout)
    );
    let err = text(&out.stderr);
    for bad in ["panicked", "ParseError", "{ ", "\u{1b}["] {
        assert!(!err.contains(bad), "{bad:?} in {err:?}");
    }
    err
}

/// The error line (the last line of stderr).
fn last_line(err: &str) -> &str {
    err.lines().last().unwrap_or("")
}

/// A two-scan NCLT session (the real sample scan twice, 0.5 s apart, ground truth and 100 Hz odometry along a
/// straight line) under `root`; returns the date.
fn nclt_session(root: &Path) -> &'static str {
    let date = "2012-01-15";
    let d = root.join(date);
    std::fs::create_dir_all(d.join("velodyne_sync")).unwrap();
    let scan = format!("{SAMPLES}/nclt/2012-01-15/velodyne_sync/1326652795280148.bin");
    let t0: i64 = 1_326_652_795_000_000;
    for k in 0..2 {
        let utime = t0 + 200_000 + k * 500_000;
        std::fs::copy(&scan, d.join("velodyne_sync").join(format!("{utime}.bin"))).unwrap();
    }
    let mut rows = String::new();
    for i in 0..=100 {
        let t = t0 + i * 10_000;
        rows += &format!("{t},{},0,0,0,0,0\n", i as f64 * 0.02);
    }
    std::fs::write(d.join(format!("groundtruth_{date}.csv")), &rows).unwrap();
    std::fs::write(d.join("odometry_mu_100hz.csv"), &rows).unwrap();
    date
}

#[test]
fn a_missing_file_is_not_found_once() {
    for args in [
        &["inspect", "/nonexistent/scan.bin"][..],
        &["register", "/nonexistent/a.bin", "/nonexistent/b.bin"][..],
        &["map", "info", "/nonexistent/x.map"][..],
        &["inspect", "/nonexistent/folder/"][..],
    ] {
        let err = error_of(&run(args));
        let line = last_line(&err);
        assert!(line.starts_with("error: "), "{args:?}: {err}");
        assert!(line.contains("/nonexistent/"), "{args:?}: {line}");
        assert_eq!(
            line.matches("not found").count(),
            1,
            "{args:?}: the cause once, in {line:?}"
        );
        assert!(!line.contains("os error"), "{args:?}: {line}");
    }
}

#[test]
fn a_folder_a_truncated_bin_and_a_text_ply_say_what_they_are() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let target = format!("{SAMPLES}/small_gicp/target.ply");
    let err = error_of(&run(&["register", d.to_str().unwrap(), &target]));
    assert!(
        last_line(&err).ends_with(&format!("{}: is a directory, not a scan file", d.display())),
        "{err}"
    );
    let odd = d.join("points.bin");
    std::fs::write(&odd, [0u8; 100]).unwrap();
    let err = error_of(&run(&["inspect", odd.to_str().unwrap()]));
    assert!(
        last_line(&err).ends_with(
            "points.bin: file of 100 bytes is not a multiple of 16 (kitti) or 12 (xyz32); pass --format"
        ),
        "{err}"
    );
    let ply = d.join("notes.ply");
    std::fs::write(&ply, "these are my notes\nnot a point cloud\n").unwrap();
    let err = error_of(&run(&["inspect", ply.to_str().unwrap()]));
    assert!(
        last_line(&err).ends_with("notes.ply: not a PLY file: its first line is not \"ply\""),
        "{err}"
    );
}

#[test]
fn an_unusable_state_dir_stops_serve_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("state");
    std::fs::write(&file, b"a file, not a folder").unwrap();
    // `output()` returns only once serve has exited: a daemon that did not stop at start would hang here.
    let out = Command::new(BIN)
        .args(["serve", "--state-dir"])
        .arg(&file)
        .args(["--map", "/nonexistent.map"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let err = error_of(&out);
    let line = last_line(&err);
    assert!(line.contains("the state directory cannot be used"), "{err}");
    assert!(line.contains(&file.display().to_string()), "{err}");
    assert!(line.contains("--state-dir"), "{err}");
    // Refused before the map is read: the missing map is not what it reports.
    assert!(!line.contains("nonexistent.map"), "{err}");
}

#[test]
fn iceoryx2_speaks_through_our_log_without_colour_or_its_config_warning() {
    // No daemon runs under this root: the replay client gives up, saying so in our words.
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("config");
    std::fs::create_dir(&cfg).unwrap();
    let root = dir.path().join("iox2-root");
    std::fs::write(
        cfg.join("iceoryx2.toml"),
        format!("[global]\nroot-path = \"{}/\"\n", root.display()),
    )
    .unwrap();
    let date = nclt_session(&dir.path().join("drive"));
    let drive = dir.path().join("drive");
    let out = Command::new(REPLAY)
        .current_dir(dir.path())
        .arg("--dataset")
        .arg(&drive)
        .args(["--session", date])
        .args(["--robot", "r1", "--wait-daemon-s", "0", "--out"])
        .arg(dir.path().join("out"))
        .env("RUST_LOG", "debug")
        .output()
        .unwrap();
    let err = error_of(&out);
    assert!(!err.contains("No config file was loaded"), "{err}");
    assert!(err.contains("daemon"), "{err}");
    // With no project config either, our own line names what is in use.
    let dir2 = tempfile::tempdir().unwrap();
    let out = Command::new(REPLAY)
        .current_dir(dir2.path())
        .arg("--dataset")
        .arg(&drive)
        .args(["--session", date])
        .args(["--robot", "r1", "--wait-daemon-s", "0", "--out"])
        .arg(dir2.path().join("out"))
        .env("RUST_LOG", "debug")
        .output()
        .unwrap();
    let err = error_of(&out);
    assert!(!err.contains("No config file was loaded"), "{err}");
    assert!(err.contains("iceoryx2 config"), "{err}");
}

/// Runs `mcl-dlf-replay` as the `nobody` user against an iceoryx2 root that belongs to root with mode 0750, the
/// state a root run leaves behind. Needs root (to stage it) and `setpriv`; skipped otherwise.
#[test]
fn a_root_owned_iceoryx2_folder_is_explained_to_another_user() {
    // SAFETY: geteuid(2) has no preconditions.
    let is_root = unsafe { libc::geteuid() } == 0;
    if !is_root || !Path::new("/usr/bin/setpriv").exists() {
        eprintln!("skipped: needs root and setpriv");
        return;
    }
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let cfg = dir.path().join("config");
    std::fs::create_dir(&cfg).unwrap();
    let root = dir.path().join("iox2");
    std::fs::create_dir(&root).unwrap();
    std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o750)).unwrap();
    std::fs::write(
        cfg.join("iceoryx2.toml"),
        format!("[global]\nroot-path = \"{}/\"\n", root.display()),
    )
    .unwrap();
    for p in [dir.path().join("config"), cfg.join("iceoryx2.toml")] {
        let mode = if p.is_dir() { 0o755 } else { 0o644 };
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
    }
    let drive = dir.path().join("drive");
    let date = nclt_session(&drive);
    for e in walk(&drive) {
        let mode = if e.is_dir() { 0o755 } else { 0o644 };
        std::fs::set_permissions(&e, std::fs::Permissions::from_mode(mode)).unwrap();
    }
    let out = Command::new("/usr/bin/setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", REPLAY])
        .current_dir(dir.path())
        .arg("--dataset")
        .arg(&drive)
        .args(["--session", date])
        .args([
            "--robot",
            "r1",
            "--wait-daemon-s",
            "0",
            "--out",
            "/tmp/nobody-replay-out",
        ])
        .env("HOME", "/nonexistent")
        .output()
        .unwrap();
    if text(&out.stderr).contains("permission denied") && !text(&out.stderr).contains("iceoryx2") {
        eprintln!(
            "skipped: nobody cannot reach the test folder here: {}",
            text(&out.stderr)
        );
        return;
    }
    let err = error_of(&out);
    let line = last_line(&err);
    assert!(line.contains(&root.display().to_string()), "{err}");
    assert!(
        line.contains("belongs to root") && line.contains("mode 0750"),
        "{err}"
    );
    assert!(
        line.contains("uid 65534") && line.contains("rm -rf"),
        "{err}"
    );
}

#[test]
fn help_texts_name_every_subcommand_method_and_table() {
    let out = run(&["--help"]);
    let help = text(&out.stdout);
    let register = help
        .lines()
        .find(|l| l.trim_start().starts_with("register"))
        .unwrap();
    assert!(
        register.contains("dlf") && register.contains("dlf+icp"),
        "{register}"
    );
    let weights = help
        .lines()
        .find(|l| l.trim_start().starts_with("weights"))
        .unwrap();
    assert!(weights.contains("import"), "{weights}");
    let eval = text(&run(&["eval", "--help"]).stdout);
    assert!(eval.contains("[localizer.fine]"), "{eval}");
    assert!(!eval.contains("config's [fine] table"), "{eval}");
}

#[test]
fn inspect_names_the_frame_dates_stamps_and_counts() {
    let scan = format!("{SAMPLES}/nclt/2012-01-15/velodyne_sync/1326652795280148.bin");
    let out = run(&["inspect", &scan]);
    let t = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        t.contains("frame     the file's own axes: NCLT sensor frame, x forward, y right, z down"),
        "{t}"
    );
    // A root with two dates, each holding one scan: described date by date.
    let dir = tempfile::tempdir().unwrap();
    for d in ["2012-01-15", "2012-02-04"] {
        let v = dir.path().join(d).join("velodyne_sync");
        std::fs::create_dir_all(&v).unwrap();
        std::fs::copy(&scan, v.join("1326652795280148.bin")).unwrap();
    }
    let out = run(&["inspect", dir.path().to_str().unwrap()]);
    let t = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        t.contains("NCLT root with 2 dates: 2012-01-15, 2012-02-04"),
        "{t}"
    );
    assert_eq!(t.matches("nclt session").count(), 2, "{t}");
    assert!(t.contains("1 scan (") && !t.contains("1 scans"), "{t}");
    assert!(t.contains("2012-01-15 18:39:55.280 UTC"), "{t}");
    assert!(
        t.contains("frame     REP-103: x forward, y left, z up"),
        "{t}"
    );
    let out = run(&["inspect", "--json", dir.path().to_str().unwrap()]);
    let v: serde_json::Value = serde_json::from_str(text(&out.stdout).trim()).unwrap();
    assert_eq!(v["sessions"].as_array().map(Vec::len), Some(2), "{v}");
}

#[test]
fn replay_dump_says_what_it_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let date = nclt_session(&dir.path().join("drive"));
    let out = Command::new(BIN)
        .args(["replay", "--dataset"])
        .arg(dir.path().join("drive"))
        .args(["--session", date, "--robot", "r1", "--dump", "--out"])
        .arg(dir.path().join("dump"))
        .output()
        .unwrap();
    let t = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        t.starts_with("dumped ") && t.contains("scans") && t.contains("odometry"),
        "{t}"
    );
    assert!(t.starts_with("dumped 2 scans"), "{t}");
    assert!(dir.path().join("dump/scans.csv").is_file());
}

#[test]
fn outputs_go_into_folders_that_do_not_exist_yet() {
    // A fresh clone has no out/: the README's `--out out/scan.png` and `--out out/tiny.safetensors` must work.
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("out/a/scan.png");
    let out = run(&[
        "simulate",
        "--preview",
        "--world",
        "tiny",
        "--month",
        "1",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    let w = dir.path().join("out/b/tiny.safetensors");
    let out = run(&[
        "weights",
        "init",
        "--config",
        "tiny",
        "--seed",
        "7",
        "--out",
        w.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(w.is_file());
    // A folder that cannot be made is said so, naming it.
    let blocker = dir.path().join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let bad = blocker.join("scan.png");
    let err = error_of(&run(&[
        "simulate",
        "--preview",
        "--world",
        "tiny",
        "--out",
        bad.to_str().unwrap(),
    ]));
    assert!(
        last_line(&err).contains(&format!(
            "{}: cannot create the folder for",
            blocker.display()
        )),
        "{err}"
    );
}

/// Every path under `dir`, itself included.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![dir.to_path_buf()];
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            if e.path().is_dir() {
                out.extend(walk(&e.path()));
            } else {
                out.push(e.path());
            }
        }
    }
    out
}
