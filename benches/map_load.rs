//! Map file benchmark on a synthetic NCLT-sized map (36,000 nodes, 512-d descriptors, 2,000 points per node):
//! write, open by memory map (validation + node table + descriptor copy), `nodes_for_mcl` (k-d tree), and decoding
//! one node cloud. `cargo bench --bench map_load [-- --nodes N --dim D --points P --repeat R]`; prints a Markdown
//! table of medians. Never used in pass/fail tests.

use mcl_dlf::map::format::write_map;
use mcl_dlf::map::{Map, MapData, MapMeta, MapNode, Preprocess};
use mcl_dlf::net::descriptor::DescriptorKind;
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn median_ms(repeat: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..repeat.max(1))
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let (n, dim, pts, repeat) = (
        arg("--nodes", 36_000),
        arg("--dim", 512),
        arg("--points", 2_000),
        arg("--repeat", 5),
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let nodes: Vec<MapNode> = (0..n)
        .map(|i| MapNode {
            x: (i % 600) as f64,
            y: (i / 600) as f64 * 3.0,
            z: 0.0,
            yaw: rng.random_range(-3.0..3.0),
            roll: 0.0,
            pitch: 0.0,
            drive: (i % 4) as u32,
            stamp_ns: i as i64,
        })
        .collect();
    let data = MapData {
        meta: MapMeta {
            weights_id: "bench".into(),
            descriptor_kind: DescriptorKind::Minkunext,
            spacing: 1.0,
            preprocess: Preprocess::default(),
            drives: (0..4).map(|d| format!("d{d}")).collect(),
            fine_calibration: None,
        },
        nodes,
        descriptor_dim: dim,
        descriptors: (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect(),
        cloud_offsets: (0..=n).map(|i| (i * pts) as u64).collect(),
        cloud_points: (0..n * pts * 3)
            .map(|_| rng.random_range(-8000..8000))
            .collect(),
    };
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("bench.map.safetensors");
    let write = median_ms(1, || write_map(&path, &data).expect("write"));
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let open = median_ms(repeat, || {
        Map::open(&path).expect("open");
    });
    let map = Map::open(&path).expect("open");
    let mcl = median_ms(repeat, || {
        map.nodes_for_mcl().expect("nodes");
    });
    let mut k = 0;
    let cloud = median_ms(repeat * 20, || {
        k = (k + 7919) % n;
        map.node_cloud(k).expect("cloud");
    });
    println!(
        "map: {n} nodes, {dim}-d descriptors, {pts} points/node, {:.0} MB",
        bytes as f64 / 1e6
    );
    println!("| step | median ms |\n|---|---:|");
    println!("| write | {write:.1} |\n| open (mmap + validate) | {open:.1} |");
    println!("| nodes_for_mcl | {mcl:.1} |\n| node_cloud (one node) | {cloud:.3} |");
}
