/* mcl-dlf wire protocol, C mirror of the Rust crate `mcl-dlf-proto` (proto/src/lib.rs).
 *
 * Layouts must match the Rust #[repr(C)] types byte for byte; tests/proto_layout.rs compiles a program against
 * this header and compares every size and field offset with the Rust side. Peers in C/C++ register these types with
 * iceoryx2 under the type names given by MCL_DLF_TYPE_NAME_* (iceoryx2 matches services by name, messaging pattern
 * and payload / user-header type name).
 *
 * Conventions: metres, radians, nanosecond stamps, quaternion (x, y, z, w), covariance row-major 6x6 over
 * (x, y, z, roll, pitch, yaw). Enumerations travel as uint32_t.
 */
#ifndef MCL_DLF_H
#define MCL_DLF_H

#include <stdint.h>

#define MCL_DLF_PROTOCOL_VERSION 4u
#define MCL_DLF_ROBOT_ID_LEN 32
#define MCL_DLF_ID_STRING_LEN 64
#define MCL_DLF_MAX_STATUS_ROBOTS 16

#define MCL_DLF_CONTROL_SERVICE "mcl-dlf/control"
#define MCL_DLF_WAKE_EVENT_SERVICE "mcl-dlf/wake"
/* robot services: "mcl-dlf/robot/<id>/scan", ".../odom", ".../pose" */
#define MCL_DLF_WAKE_CONTROL 1u
#define MCL_DLF_WAKE_SCAN 2u
#define MCL_DLF_WAKE_ODOMETRY 3u

/* The daemon's iceoryx2 resource folder (its [ipc] root_path), as clients take it from their environment. A peer
 * that uses a named folder sets it as iceoryx2's root path, normalised with one trailing '/', and the
 * shared-memory prefix "iox2_%08x_" of mcl_dlf_shm_prefix_hash(that folder). Unset: iceoryx2's own config. */
#define MCL_DLF_IPC_ROOT_ENV "MCL_DLF_IPC_ROOT"

/* 32-bit FNV-1a of the normalised folder (mcl_dlf_proto::shm_prefix). */
static inline uint32_t mcl_dlf_shm_prefix_hash(const char *normalized_root) {
    uint32_t h = 2166136261u;
    for (const unsigned char *p = (const unsigned char *)normalized_root; *p; ++p) {
        h = (h ^ *p) * 16777619u;
    }
    return h;
}

#define MCL_DLF_TYPE_NAME_LIDAR_POINT "mcl_dlf::LidarPoint::v1"
#define MCL_DLF_TYPE_NAME_SCAN_HEADER "mcl_dlf::ScanHeader::v2"
#define MCL_DLF_TYPE_NAME_ODOMETRY "mcl_dlf::Odometry::v2"
#define MCL_DLF_TYPE_NAME_POSE_ESTIMATE "mcl_dlf::PoseEstimate::v2"
#define MCL_DLF_TYPE_NAME_CONTROL_REQUEST "mcl_dlf::ControlRequest::v2"
#define MCL_DLF_TYPE_NAME_CONTROL_RESPONSE "mcl_dlf::ControlResponse::v3"

#define MCL_DLF_ODOM_HAS_TWIST 1u
#define MCL_DLF_ODOM_HAS_COVARIANCE 2u

enum mcl_dlf_status {
    MCL_DLF_STATUS_INITIALIZING = 1,
    MCL_DLF_STATUS_CONVERGING = 2,
    MCL_DLF_STATUS_TRACKING = 3,
    MCL_DLF_STATUS_LOST = 4,
    MCL_DLF_STATUS_UNCONFIRMED = 5
};

enum mcl_dlf_pose_source {
    MCL_DLF_SOURCE_ODOMETRY = 1,
    MCL_DLF_SOURCE_COARSE = 2,
    MCL_DLF_SOURCE_FINE = 3,
    MCL_DLF_SOURCE_REJECTION = 4,
    MCL_DLF_SOURCE_TRACKED = 5
};

enum mcl_dlf_fine_method {
    MCL_DLF_FINE_NONE = 0,
    MCL_DLF_FINE_ICP = 1,
    MCL_DLF_FINE_FPFH = 2,
    MCL_DLF_FINE_FPFH_ICP = 3,
    MCL_DLF_FINE_DLF = 4,
    MCL_DLF_FINE_DLF_ICP = 5
};

enum mcl_dlf_fine_result {
    MCL_DLF_FINE_NOT_RUN = 0,
    MCL_DLF_FINE_ACCEPTED = 1,
    MCL_DLF_FINE_REJECTED = 2
};

enum mcl_dlf_error_code {
    MCL_DLF_OK = 0,
    MCL_DLF_PROTOCOL_VERSION_MISMATCH = 1,
    MCL_DLF_UNKNOWN_ROBOT = 2,
    MCL_DLF_INVALID_ROBOT_ID = 3,
    MCL_DLF_UNKNOWN_REQUEST = 4,
    MCL_DLF_ROBOT_EXISTS = 5,
    MCL_DLF_TOO_MANY_ROBOTS = 6,
    MCL_DLF_EMPTY_SCAN = 7,
    MCL_DLF_TOO_MANY_POINTS = 8,
    MCL_DLF_NON_FINITE_POINT = 9,
    MCL_DLF_INVALID_POSE = 10,
    MCL_DLF_TIMESTAMP_BACKWARDS = 11,
    MCL_DLF_DUPLICATE_SEQ = 12,
    MCL_DLF_ODOMETRY_JUMP = 13,
    MCL_DLF_ROBOT_MISMATCH = 14,
    MCL_DLF_MALFORMED_MESSAGE = 15,
    MCL_DLF_INVALID_ARGUMENT = 16,
    MCL_DLF_INTERNAL = 17,
    MCL_DLF_WRONG_SESSION_TOKEN = 18,
    MCL_DLF_SESSION_HELD = 19,
    MCL_DLF_SCAN_DROPPED = 20,
    MCL_DLF_MEMORY_LIMIT = 21
};

enum mcl_dlf_request_kind {
    MCL_DLF_REQUEST_REGISTER = 1,
    MCL_DLF_REQUEST_UNREGISTER = 2,
    MCL_DLF_REQUEST_RESET_GLOBAL = 3,
    MCL_DLF_REQUEST_SET_POSE_HINT = 4,
    MCL_DLF_REQUEST_STATUS = 5
};

typedef struct RobotId {
    uint8_t bytes[MCL_DLF_ROBOT_ID_LEN];
} RobotId;

typedef struct WirePose {
    double position[3];
    double orientation[4];
} WirePose;

typedef struct LidarPoint {
    float x;
    float y;
    float z;
    float intensity;
} LidarPoint;

typedef struct Header {
    uint32_t protocol_version;
    uint32_t reserved;
    RobotId robot_id;
    uint64_t seq;
    int64_t stamp_ns;
    uint64_t session_token; /* from the Register response; every message carries it */
} Header;

typedef struct ScanHeader {
    Header header;
    WirePose sensor_pose;
} ScanHeader;

typedef struct Odometry {
    Header header;
    uint32_t flags;
    uint32_t reserved;
    WirePose pose;
    double twist[6];
    double covariance[36];
} Odometry;

typedef struct WireQuality {
    double particle_spread_m;
    double global_spread_m;
    double cluster_weight;
    double n_eff;
    double fitness;
    double inlier_rmse_m;
    uint32_t inliers;
    uint32_t nearest_node;
    uint32_t fine_method; /* enum mcl_dlf_fine_method */
    uint32_t fine_result; /* enum mcl_dlf_fine_result */
} WireQuality;

typedef struct PoseEstimate {
    uint32_t protocol_version;
    uint32_t status;
    uint32_t source;
    uint32_t error;
    RobotId robot_id;
    uint64_t seq;
    uint64_t input_seq;
    int64_t stamp_ns;
    int64_t fix_stamp_ns;
    WirePose pose;
    double covariance[36];
    WireQuality quality;
} PoseEstimate;

typedef struct ControlRequest {
    uint32_t protocol_version;
    uint32_t kind;
    RobotId robot_id;
    uint64_t request_id;
    WirePose pose;
    double sigma_xy;
    double sigma_yaw;
    uint64_t session_token;
} ControlRequest;

typedef struct RobotStatus {
    RobotId robot_id;
    uint32_t status;
    uint32_t last_error;
    uint64_t updates;
    uint64_t scans_received;
    uint64_t scans_dropped;
    uint64_t scans_rejected;
    uint64_t odometry_received;
    uint64_t odometry_rejected;
    uint64_t poses_published;
    int64_t last_fix_stamp_ns;
    WirePose pose;
    uint64_t scans_processed;
} RobotStatus;

typedef struct ControlResponse {
    uint32_t protocol_version;
    uint32_t kind;
    uint32_t error;
    uint32_t robot_count;
    uint64_t request_id;
    uint64_t robots_total;
    uint64_t requests_served;
    uint64_t inputs_rejected;
    uint64_t session_token;
    uint8_t map_id[MCL_DLF_ID_STRING_LEN];
    uint8_t weights_id[MCL_DLF_ID_STRING_LEN];
    RobotStatus robots[MCL_DLF_MAX_STATUS_ROBOTS];
} ControlResponse;

#endif /* MCL_DLF_H */
