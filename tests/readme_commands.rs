//! The README's code blocks run as written in a fresh clone: `scripts/readme-commands.sh` clones the committed
//! tree, replaces `cargo run --release --` by this build's binary and runs every block that takes seconds (the
//! slow ones, a full demo world or training, are listed as skipped).

use std::process::Command;

#[test]
fn the_readme_commands_run_in_a_fresh_clone() {
    let root = env!("CARGO_MANIFEST_DIR");
    let out = Command::new("bash")
        .arg(format!("{root}/scripts/readme-commands.sh"))
        .env("MCL_DLF_BIN", env!("CARGO_BIN_EXE_mcl-dlf"))
        .output()
        .expect("bash runs the script");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n--- stderr ---\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let last = stdout.lines().last().unwrap_or_default();
    let passed: usize = last
        .split(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(last.contains(" 0 failed"), "{stdout}");
    // inspect, weights + describe, register, the daemon with a replay client, the simulator preview.
    assert!(passed >= 5, "only {passed} README blocks ran:\n{stdout}");
}
