//! A remote robot's bytes as the daemon's messages, or the error code the same fault gets over iceoryx2: another
//! protocol version is `protocol_version_mismatch`, a cut-off or overlong message `malformed_message`, a scan of
//! more points than `ipc.max_points` `too_many_points`. Pure; what the decoded message then must pass is the
//! same check as a local one ([`crate::service::wire`]).

use mcl_dlf_proto::{
    CodecError, ControlRequest, ErrorCode, FrameError, LidarPoint, Odometry, ScanHeader,
    decode_points, from_bytes, split_message,
};

fn frame_code(e: FrameError) -> ErrorCode {
    match e {
        FrameError::Version { .. } => ErrorCode::ProtocolVersionMismatch,
        FrameError::Empty { .. } | FrameError::Length { .. } => ErrorCode::MalformedMessage,
    }
}

/// A scan: its header's bytes, then the points as a `scan_codec` payload of at most `max_points`.
pub(crate) fn decode_scan(
    bytes: &[u8],
    max_points: usize,
) -> Result<(ScanHeader, Vec<LidarPoint>), ErrorCode> {
    let (header, payload) = split_message::<ScanHeader>(bytes).map_err(frame_code)?;
    let points = decode_points(payload, max_points).map_err(|e| match e {
        CodecError::TooManyPoints { .. } => ErrorCode::TooManyPoints,
        _ => ErrorCode::MalformedMessage,
    })?;
    Ok((header, points))
}

/// An odometry message.
pub(crate) fn decode_odometry(bytes: &[u8]) -> Result<Odometry, ErrorCode> {
    from_bytes(bytes).map_err(frame_code)
}

/// A control request.
pub(crate) fn decode_request(bytes: &[u8]) -> Result<ControlRequest, ErrorCode> {
    from_bytes(bytes).map_err(frame_code)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcl_dlf_proto::{
        Header, PointEncoding, RequestKind, RobotId, WirePose, encode_points, to_bytes,
    };

    fn scan_bytes(points: &[LidarPoint]) -> Vec<u8> {
        let header = ScanHeader {
            header: Header::new(RobotId::new("r").unwrap(), 1, 5),
            sensor_pose: WirePose::IDENTITY,
        };
        let mut bytes = to_bytes(&header).to_vec();
        bytes.extend(encode_points(points, PointEncoding::F32, true).unwrap());
        bytes
    }

    #[test]
    fn faults_get_the_codes_they_get_over_iceoryx2() {
        let points: Vec<LidarPoint> = (0..50)
            .map(|i| LidarPoint {
                x: i as f32,
                y: 1.0,
                z: 0.5,
                intensity: 3.0,
            })
            .collect();
        let bytes = scan_bytes(&points);
        let (h, p) = decode_scan(&bytes, 100).unwrap();
        assert_eq!((h.header.seq, p), (1, points.clone()));
        assert_eq!(decode_scan(&bytes, 10), Err(ErrorCode::TooManyPoints));
        assert_eq!(
            decode_scan(&bytes[..bytes.len() - 3], 100),
            Err(ErrorCode::MalformedMessage)
        );
        assert_eq!(
            decode_scan(&bytes[..50], 100),
            Err(ErrorCode::MalformedMessage)
        );
        let mut old = bytes.clone();
        old[..4].copy_from_slice(&3u32.to_ne_bytes());
        assert_eq!(
            decode_scan(&old, 100),
            Err(ErrorCode::ProtocolVersionMismatch)
        );
        let odo = Odometry::new(
            Header::new(RobotId::new("r").unwrap(), 2, 9),
            WirePose::IDENTITY,
        );
        assert_eq!(decode_odometry(to_bytes(&odo)), Ok(odo));
        assert_eq!(
            decode_odometry(&to_bytes(&odo)[..100]),
            Err(ErrorCode::MalformedMessage)
        );
        let req = ControlRequest::new(RequestKind::Status, RobotId::new("r").unwrap(), 1);
        assert_eq!(decode_request(to_bytes(&req)), Ok(req));
        assert_eq!(decode_request(&[1, 2]), Err(ErrorCode::MalformedMessage));
    }
}
