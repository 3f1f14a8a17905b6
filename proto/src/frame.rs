//! The wire types as bytes, for transports that copy (zenoh) rather than share memory (iceoryx2).
//!
//! A message goes out as exactly its `#[repr(C)]` bytes in the host's byte order (little-endian on every
//! platform the daemon supports), the same layout the C header and the Python client declare. A scan is its
//! [`ScanHeader`]'s bytes followed by a [`crate::scan_codec`] payload of its points.
//!
//! Every message type begins with its `protocol_version` (a [`crate::Header`] is the first field of a scan and an
//! odometry message), so a reader checks the version before the length: a peer of another version whose types
//! have another size is told [`FrameError::Version`], not "truncated".

use crate::{
    ControlRequest, ControlResponse, LidarPoint, Odometry, PROTOCOL_VERSION, PoseEstimate,
    RobotStatus, ScanHeader,
};

/// A wire type that may travel as its bytes: `#[repr(C)]`, no padding between or after its fields (checked by
/// the `layouts_have_no_padding` test), and every field a plain number or byte array, so that every bit pattern
/// is a value (enums travel as `u32`).
///
/// # Safety
/// Implement only for types that meet all three conditions.
pub unsafe trait Plain: Copy + 'static {
    /// Whether the type's first four bytes are its `protocol_version`, checked before its length on reading. A
    /// type without one ([`RobotStatus`], which travels inside a versioned [`ControlResponse`], or as a status
    /// sample whose attachment names the version) is read by its length alone.
    const VERSIONED: bool = true;
}

// SAFETY: each is repr(C) of integer, float and byte-array fields only, with no padding (tested below).
unsafe impl Plain for ScanHeader {}
// SAFETY: as above.
unsafe impl Plain for Odometry {}
// SAFETY: as above.
unsafe impl Plain for PoseEstimate {}
// SAFETY: as above.
unsafe impl Plain for ControlRequest {}
// SAFETY: as above.
unsafe impl Plain for ControlResponse {}
// SAFETY: as above.
unsafe impl Plain for LidarPoint {
    const VERSIONED: bool = false;
}
// SAFETY: as above.
unsafe impl Plain for RobotStatus {
    const VERSIONED: bool = false;
}

/// Why bytes are not a message of this protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// Fewer than the four bytes of the protocol version.
    Empty {
        /// Bytes there were.
        len: usize,
    },
    /// The message is of another protocol version.
    Version {
        /// The version it carries.
        found: u32,
    },
    /// The length is not the type's size (cut off, or followed by bytes that belong to nothing).
    Length {
        /// Bytes expected.
        expected: usize,
        /// Bytes there were.
        found: usize,
    },
}

impl core::fmt::Display for FrameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Empty { len } => write!(f, "{len} bytes: too short for a protocol version"),
            Self::Version { found } => write!(
                f,
                "protocol version {found}, this side speaks {PROTOCOL_VERSION}"
            ),
            Self::Length { expected, found } => {
                write!(f, "{found} bytes where the message has {expected}")
            }
        }
    }
}

impl std::error::Error for FrameError {}

/// The bytes of `value`, as they go on the wire.
pub fn to_bytes<T: Plain>(value: &T) -> &[u8] {
    // SAFETY: `T: Plain` has no padding, so all `size_of::<T>()` bytes behind the reference are initialised.
    unsafe { core::slice::from_raw_parts((value as *const T).cast::<u8>(), size_of::<T>()) }
}

/// The protocol version the first four bytes carry.
fn version_of(bytes: &[u8]) -> Result<u32, FrameError> {
    match bytes.first_chunk::<4>() {
        Some(v) => Ok(u32::from_ne_bytes(*v)),
        None => Err(FrameError::Empty { len: bytes.len() }),
    }
}

/// Reads a `T` from the front of `bytes` (any alignment) after checking the version (of a versioned type);
/// returns it and the rest.
pub fn split_message<T: Plain>(bytes: &[u8]) -> Result<(T, &[u8]), FrameError> {
    if T::VERSIONED {
        let found = version_of(bytes)?;
        if found != PROTOCOL_VERSION {
            return Err(FrameError::Version { found });
        }
    }
    if bytes.len() < size_of::<T>() {
        return Err(FrameError::Length {
            expected: size_of::<T>(),
            found: bytes.len(),
        });
    }
    let (head, rest) = bytes.split_at(size_of::<T>());
    // SAFETY: `head` holds exactly size_of::<T>() bytes, every bit pattern is a `T` (`Plain`), and the read
    // does not assume alignment.
    let value = unsafe { core::ptr::read_unaligned(head.as_ptr().cast::<T>()) };
    Ok((value, rest))
}

/// Reads a message that is exactly a `T`: the version, then the length.
pub fn from_bytes<T: Plain>(bytes: &[u8]) -> Result<T, FrameError> {
    let (value, rest) = split_message::<T>(bytes)?;
    if !rest.is_empty() {
        return Err(FrameError::Length {
            expected: size_of::<T>(),
            found: bytes.len(),
        });
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Header, RequestKind, RobotId, WirePose};

    #[test]
    fn layouts_have_no_padding() {
        // Each field's offset plus its size is the next field's offset, and the last one ends the type.
        for l in crate::layouts() {
            let ends: usize = l.field_sizes.iter().sum();
            assert_eq!(ends, l.size, "{}: padding", l.name);
            let mut at = 0;
            for ((name, offset), size) in l.fields.iter().zip(&l.field_sizes) {
                assert_eq!(*offset, at, "{}.{name}: a gap before it", l.name);
                at += size;
            }
        }
    }

    #[test]
    fn messages_round_trip_through_their_bytes_at_any_alignment() {
        let id = RobotId::new("r7").unwrap();
        let mut odom = Odometry::new(Header::new(id, 9, 123).with_token(77), WirePose::IDENTITY);
        odom.twist[2] = 0.5;
        let bytes = to_bytes(&odom).to_vec();
        assert_eq!(bytes.len(), size_of::<Odometry>());
        assert_eq!(from_bytes::<Odometry>(&bytes), Ok(odom));
        // Shifted by one byte: read_unaligned does not care.
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(&bytes);
        assert_eq!(from_bytes::<Odometry>(&shifted[1..]), Ok(odom));
        let req = ControlRequest::new(RequestKind::Status, id, 5);
        assert_eq!(from_bytes::<ControlRequest>(to_bytes(&req)), Ok(req));
    }

    #[test]
    fn the_version_is_checked_before_the_length_and_every_cut_is_an_error() {
        let req = ControlRequest::new(RequestKind::Register, RobotId::new("a").unwrap(), 1);
        let bytes = to_bytes(&req).to_vec();
        for cut in 0..bytes.len() {
            let e = from_bytes::<ControlRequest>(&bytes[..cut]).unwrap_err();
            if cut < 4 {
                assert_eq!(e, FrameError::Empty { len: cut });
            } else {
                assert_eq!(
                    e,
                    FrameError::Length {
                        expected: bytes.len(),
                        found: cut
                    }
                );
            }
        }
        let mut long = bytes.clone();
        long.push(0);
        assert!(matches!(
            from_bytes::<ControlRequest>(&long),
            Err(FrameError::Length { .. })
        ));
        // Another version, also shorter: the version is what is reported.
        let mut old = bytes[..40].to_vec();
        old[..4].copy_from_slice(&3u32.to_ne_bytes());
        assert_eq!(
            from_bytes::<ControlRequest>(&old),
            Err(FrameError::Version { found: 3 })
        );
        // A scan's header with its payload behind it.
        let mut scan = to_bytes(&ScanHeader::default()).to_vec();
        scan.extend_from_slice(b"MDLS");
        let (h, rest) = split_message::<ScanHeader>(&scan).unwrap();
        assert_eq!(h, ScanHeader::default());
        assert_eq!(rest, b"MDLS");
    }
}
