//! `mcl-dlf serve --config` and `mcl-dlf eval --config` stop with a non-zero exit status and a message naming the
//! key: an unknown key in any section (a typo in `[localizer.mcl]` included), or a value out of its range (with
//! the allowed range). Nothing else is started: the config is read first.

use std::path::Path;
use std::process::Command;

fn run(args: &[&str], config: &Path) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_mcl-dlf"))
        .args(args)
        .arg("--config")
        .arg(config)
        .output()
        .expect("mcl-dlf runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn serve_and_eval_refuse_unknown_keys_and_out_of_range_values_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("bad.toml");
    let serve = [
        "serve",
        "--map",
        "/nonexistent/map",
        "--state-dir",
        "/nonexistent/state",
    ];
    let eval = [
        "eval",
        "--map",
        "/nonexistent/map.safetensors",
        "--dataset",
        "/nonexistent",
        "--sessions",
        "x",
        "--out",
        "/nonexistent/out",
    ];
    let cases: [(&str, &[&str]); 5] = [
        (
            "[localizer.mcl]\nparticles_per_nod = 4\n",
            &["localizer.mcl.particles_per_nod"],
        ),
        ("[localizer]\nmax_sped = 3.0\n", &["max_sped"]),
        ("[ipc]\nmax_point = 10\n", &["max_point"]),
        (
            "[localizer.mcl]\nconverged_weight = 1.5\n",
            &["localizer.mcl.converged_weight", "0 to 1"],
        ),
        (
            "[localizer]\nlost_after_updates = 0\n",
            &["localizer.lost_after_updates", ">= 1"],
        ),
    ];
    for (text, needles) in cases {
        std::fs::write(&config, text).unwrap();
        for args in [&serve[..], &eval[..]] {
            let (ok, err) = run(args, &config);
            assert!(!ok, "{} accepted {text:?}", args[0]);
            for n in needles {
                assert!(err.contains(n), "{} {text:?}: {err}", args[0]);
            }
        }
    }
}
