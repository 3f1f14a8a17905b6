//! `velodyne_hits.bin` through the file path (memory-mapped): packets built from the real NCLT scan's records, with
//! corruption in the middle; the good packets are still read and the skipped bytes counted.

use mcl_dlf::cloud::nclt::{HITS_HEADER_BYTES, encode_velodyne_hits, read_velodyne_hits};
use mcl_dlf::cloud::{CloudFormat, read_cloud};
use std::path::Path;

#[test]
fn hits_file_with_a_corrupt_packet() {
    let scan = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data/samples/nclt/2012-01-15/velodyne_sync/1326652795280148.bin"
    );
    let cloud = read_cloud(Path::new(scan), None).unwrap().cloud;
    // 384-hit packets, as the HDL-32E sends them.
    let packets: Vec<(u64, _)> = (0..cloud.len() / 384)
        .map(|k| {
            let idx: Vec<usize> = (k * 384..(k + 1) * 384).collect();
            (1_326_652_795_000_000 + k as u64 * 553, cloud.select(&idx))
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("velodyne_hits.bin");
    let mut bytes = encode_velodyne_hits(&packets, &path).unwrap();
    let packet_bytes = HITS_HEADER_BYTES + 384 * 8;
    // Overwrite the magic of packet 10 and cut the last packet short.
    bytes[10 * packet_bytes..10 * packet_bytes + 2].copy_from_slice(&[0, 0]);
    bytes.truncate(bytes.len() - 100);
    std::fs::write(&path, &bytes).unwrap();
    let read = read_velodyne_hits(&path).unwrap();
    assert_eq!(read.packets.len(), packets.len() - 2);
    assert_eq!(read.bad_packets.len(), 2, "{:?}", read.bad_packets);
    assert_eq!(read.skipped_bytes, packet_bytes + (packet_bytes - 100));
    assert_eq!(read.packets[10].utime, packets[11].0);
    assert_eq!(read.packets[10].cloud, packets[11].1);
    let r = read_cloud(&path, None).unwrap();
    assert_eq!(r.format, CloudFormat::NcltHits);
    assert_eq!(r.cloud.len(), (packets.len() - 2) * 384);
    assert_eq!(r.skipped_bytes, read.skipped_bytes);
    // Nothing valid at all is an error naming the file.
    std::fs::write(&path, vec![7u8; 4096]).unwrap();
    let e = read_velodyne_hits(&path).unwrap_err().to_string();
    assert!(
        e.contains("velodyne_hits.bin") && e.contains("no valid"),
        "{e}"
    );
}
