//! The wire types have the same size, alignment and field offsets in Rust, in the C header
//! (`proto/include/mcl_dlf.h`, compiled with gcc) and in the Python ctypes mirror (`clients/python/mcl_dlf/proto.py`,
//! run through `scripts/pyenv.sh`); and the iceoryx2 type names agree.

use mcl_dlf_proto::{layouts, type_names};
use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn rust_lines() -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for l in layouts() {
        out.insert(format!("type {} {} {}", l.name, l.size, l.align));
        for (f, off) in &l.fields {
            out.insert(format!("field {} {} {}", l.name, f, off));
        }
    }
    out
}

fn lines(text: &str) -> BTreeSet<String> {
    text.lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect()
}

#[test]
fn c_header_matches_rust_layouts() {
    let dir = tempfile::tempdir().unwrap();
    let mut src = String::from(
        "#include <stdio.h>\n#include <stddef.h>\n#include \"mcl_dlf.h\"\nint main(void) {\n",
    );
    for l in layouts() {
        src += &format!(
            "printf(\"type {n} %zu %zu\\n\", sizeof({n}), _Alignof({n}));\n",
            n = l.name
        );
        for (f, _) in &l.fields {
            src += &format!(
                "printf(\"field {n} {f} %zu\\n\", offsetof({n}, {f}));\n",
                n = l.name
            );
        }
    }
    src +=
        "printf(\"prefix iox2_%08x_\\n\", mcl_dlf_shm_prefix_hash(\"/run/mcl-dlf/iceoryx2/\"));\n";
    src += "return 0;\n}\n";
    let c = dir.path().join("layout.c");
    std::fs::write(&c, src).unwrap();
    let exe = dir.path().join("layout");
    let include = Path::new(ROOT).join("proto/include");
    let status = Command::new("gcc")
        .args(["-std=c11", "-Wall", "-Werror", "-I"])
        .arg(&include)
        .arg(&c)
        .arg("-o")
        .arg(&exe)
        .status()
        .expect("gcc runs");
    assert!(status.success(), "the C header compiles");
    let out = Command::new(&exe).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.lines().any(|l| l
            == format!(
                "prefix {}",
                mcl_dlf_proto::shm_prefix("/run/mcl-dlf/iceoryx2/")
            )),
        "the C shared-memory prefix differs:\n{text}"
    );
    let c_lines: BTreeSet<String> = lines(&text)
        .into_iter()
        .filter(|l| !l.starts_with("prefix "))
        .collect();
    let rust = rust_lines();
    assert_eq!(
        c_lines.symmetric_difference(&rust).collect::<Vec<_>>(),
        Vec::<&String>::new(),
        "C and Rust layouts differ"
    );
    // The header names the same iceoryx2 type names.
    let header = std::fs::read_to_string(include.join("mcl_dlf.h")).unwrap();
    for (_, name) in type_names() {
        assert!(
            header.contains(&format!("\"{name}\"")),
            "{name} in mcl_dlf.h"
        );
    }
    assert!(header.contains(&format!(
        "MCL_DLF_PROTOCOL_VERSION {}u",
        mcl_dlf_proto::PROTOCOL_VERSION
    )));
}

#[test]
fn python_ctypes_mirror_matches_rust_layouts() {
    let py = Command::new("bash")
        .arg(Path::new(ROOT).join("scripts/pyenv.sh"))
        .output()
        .expect("pyenv.sh runs");
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let python = String::from_utf8(py.stdout).unwrap().trim().to_string();
    let code = "import json, sys; sys.path.insert(0, sys.argv[1]); from mcl_dlf import proto; \
                print('\\n'.join(proto.layout_lines())); print('names ' + json.dumps(proto.TYPE_NAMES, sort_keys=True)); \
                print('version ' + str(proto.PROTOCOL_VERSION)); \
                [print('prefix ' + r + ' ' + proto.normalized_root(r) + ' ' + proto.shm_prefix(proto.normalized_root(r))) \
                 for r in sys.argv[2:]]";
    let roots = ["/run/mcl-dlf/iceoryx2", "//tmp/./a/../b-c_d.e//", "/"];
    let out = Command::new(&python)
        .args(["-c", code])
        .arg(Path::new(ROOT).join("clients/python"))
        .args(roots)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let py_layout: BTreeSet<String> = lines(&text)
        .into_iter()
        .filter(|l| l.starts_with("type ") || l.starts_with("field "))
        .collect();
    let rust = rust_lines();
    assert_eq!(
        py_layout.symmetric_difference(&rust).collect::<Vec<_>>(),
        Vec::<&String>::new(),
        "Python and Rust layouts differ"
    );
    let names_line = text.lines().find(|l| l.starts_with("names ")).unwrap();
    let names: std::collections::BTreeMap<String, String> =
        serde_json::from_str(&names_line["names ".len()..]).unwrap();
    for (ty, name) in type_names() {
        assert_eq!(names.get(ty).map(String::as_str), Some(name), "{ty}");
    }
    assert!(text.contains(&format!("version {}", mcl_dlf_proto::PROTOCOL_VERSION)));
    // The shared-memory prefix a client derives from the daemon's resource folder: the same in both.
    for root in roots {
        let normalized = mcl_dlf_proto::normalized_root(root).unwrap();
        let want = format!(
            "prefix {root} {normalized} {}",
            mcl_dlf_proto::shm_prefix(&normalized)
        );
        assert!(text.lines().any(|l| l == want), "{want:?} not in\n{text}");
    }
}

/// Every error code has its value in the C header and its name at that index of the Python mirror's list.
#[test]
fn error_codes_match_in_c_and_python() {
    let include = Path::new(ROOT).join("proto/include/mcl_dlf.h");
    let header = std::fs::read_to_string(include).unwrap();
    let python =
        std::fs::read_to_string(Path::new(ROOT).join("clients/python/mcl_dlf/proto.py")).unwrap();
    let list = python
        .split("ERROR_CODES = [")
        .nth(1)
        .and_then(|rest| rest.split(']').next())
        .expect("ERROR_CODES in proto.py");
    let names: Vec<&str> = list
        .split(',')
        .map(|n| n.trim().trim_matches('"'))
        .filter(|n| !n.is_empty())
        .collect();
    let mut v = 0;
    while let Some(code) = mcl_dlf_proto::ErrorCode::from_u32(v) {
        let name = code.as_str();
        let c_name = format!("MCL_DLF_{} = {v}", name.to_uppercase());
        assert!(header.contains(&c_name), "{c_name} in mcl_dlf.h");
        assert_eq!(names.get(v as usize), Some(&name), "ERROR_CODES[{v}]");
        v += 1;
    }
    assert_eq!(names.len(), v as usize, "proto.py lists no unknown codes");
}
