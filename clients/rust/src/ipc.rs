//! The iceoryx2 transport: a robot on the daemon's own host, its scans written straight into loaned shared
//! memory, every message followed by a notification on the daemon's wake-up event.

use crate::{ClientError, INITIAL_SCAN_CAPACITY};
use iceoryx2::port::client::Client as RrClient;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use mcl_dlf_proto::{
    CONTROL_SERVICE, ControlRequest, ControlResponse, LidarPoint, Odometry, PoseEstimate, RobotId,
    ScanHeader, Topic, WAKE_CONTROL, WAKE_EVENT_SERVICE, WAKE_ODOMETRY, WAKE_SCAN,
    robot_service_name,
};
use std::time::{Duration, Instant};

/// The iceoryx2 service flavour of the client (single-threaded ports).
pub type ClientService = ipc::Service;

pub(crate) fn ipc_err(what: impl Into<String>, e: impl std::fmt::Debug) -> ClientError {
    ClientError::Ipc {
        what: what.into(),
        reason: format!("{e:?}"),
    }
}

fn service_name(name: &str) -> Result<ServiceName, ClientError> {
    ServiceName::new(name).map_err(|e| ipc_err(format!("service name {name:?}"), e))
}

struct RobotPorts {
    scan: Publisher<ClientService, [LidarPoint], ScanHeader>,
    odom: Publisher<ClientService, Odometry, ()>,
    pose: Subscriber<ClientService, PoseEstimate, ()>,
}

/// The daemon's control and wake-up services, and the robot's services once opened.
pub(crate) struct IpcTransport {
    node: Node<ClientService>,
    control: RrClient<ClientService, ControlRequest, (), ControlResponse, ()>,
    wake: Notifier<ClientService>,
    ports: Option<RobotPorts>,
}

impl IpcTransport {
    /// Opens the daemon's services in the resource folder `root` (`None`: iceoryx2's own config).
    pub(crate) fn connect(root: Option<&str>) -> Result<Self, ClientError> {
        let config = mcl_dlf_proto::ipc_config(Config::global_config(), root)?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ClientService>()
            .map_err(|e| ipc_err("creating the node", e))?;
        let unreachable = |service: &str, e: &dyn std::fmt::Debug| {
            ClientError::DaemonUnreachable(format!(
                "{service} (iceoryx2 resources under {}): {e:?}",
                config.global.root_path()
            ))
        };
        let wake = node
            .service_builder(&service_name(WAKE_EVENT_SERVICE)?)
            .event()
            .open()
            .map_err(|e| unreachable(WAKE_EVENT_SERVICE, &e))?;
        let wake = wake
            .notifier_builder()
            .create()
            .map_err(|e| ipc_err("wake-up notifier", e))?;
        let control = node
            .service_builder(&service_name(CONTROL_SERVICE)?)
            .request_response::<ControlRequest, ControlResponse>()
            .open()
            .map_err(|e| unreachable(CONTROL_SERVICE, &e))?;
        let control = control
            .client_builder()
            .create()
            .map_err(|e| ipc_err("control client", e))?;
        Ok(Self {
            node,
            control,
            wake,
            ports: None,
        })
    }

    fn notify(&self, id: usize) -> Result<(), ClientError> {
        self.wake
            .notify_with_custom_event_id(EventId::new(id))
            .map(|_| ())
            .map_err(|e| ipc_err("notifying the daemon", e))
    }

    /// Sends `req` and waits up to `timeout` for its answer.
    pub(crate) fn request(
        &self,
        req: ControlRequest,
        timeout: Duration,
    ) -> Result<ControlResponse, ClientError> {
        let pending = self
            .control
            .send_copy(req)
            .map_err(|e| ipc_err("sending a control request", e))?;
        self.notify(WAKE_CONTROL)?;
        let t0 = Instant::now();
        loop {
            match pending.receive() {
                Ok(Some(r)) => return Ok(*r.payload()),
                Ok(None) => {}
                Err(e) => return Err(ipc_err("receiving a control response", e)),
            }
            if t0.elapsed() > timeout {
                return Err(ClientError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    }

    /// Opens `robot`'s services (they exist once the daemon registered it).
    pub(crate) fn open_ports(&mut self, robot: &RobotId) -> Result<(), ClientError> {
        if self.ports.is_some() {
            return Ok(());
        }
        let not_registered = |e: &dyn std::fmt::Debug| {
            let _ = e;
            ClientError::NotRegistered(robot.as_str().to_string())
        };
        let name = |t| service_name(&robot_service_name(robot, t));
        let scan = self
            .node
            .service_builder(&name(Topic::Scan)?)
            .publish_subscribe::<[LidarPoint]>()
            .user_header::<ScanHeader>()
            .open()
            .map_err(|e| not_registered(&e))?;
        let odom = self
            .node
            .service_builder(&name(Topic::Odom)?)
            .publish_subscribe::<Odometry>()
            .open()
            .map_err(|e| not_registered(&e))?;
        let pose = self
            .node
            .service_builder(&name(Topic::Pose)?)
            .publish_subscribe::<PoseEstimate>()
            .open()
            .map_err(|e| not_registered(&e))?;
        self.ports = Some(RobotPorts {
            scan: scan
                .publisher_builder()
                .initial_max_slice_len(INITIAL_SCAN_CAPACITY)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(|e| ipc_err("scan publisher", e))?,
            odom: odom
                .publisher_builder()
                .create()
                .map_err(|e| ipc_err("odometry publisher", e))?,
            pose: pose
                .subscriber_builder()
                .create()
                .map_err(|e| ipc_err("pose subscriber", e))?,
        });
        Ok(())
    }

    /// Closes the robot's services on this side.
    pub(crate) fn close_ports(&mut self) {
        self.ports = None;
    }

    fn ports(&self, robot: &RobotId) -> Result<&RobotPorts, ClientError> {
        crate::opened(&self.ports, robot)
    }

    /// Writes a scan of `n` points straight into a loaned sample and sends it.
    pub(crate) fn publish_scan(
        &self,
        robot: &RobotId,
        header: ScanHeader,
        n: usize,
        fill: impl FnMut(usize) -> LidarPoint,
    ) -> Result<(), ClientError> {
        let ports = self.ports(robot)?;
        let mut sample = ports
            .scan
            .loan_slice_uninit(n)
            .map_err(|e| ipc_err(format!("loaning a scan of {n} points"), e))?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_fn(fill);
        sample.send().map_err(|e| ipc_err("sending a scan", e))?;
        self.notify(WAKE_SCAN)
    }

    /// Sends an odometry message.
    pub(crate) fn publish_odometry(
        &self,
        robot: &RobotId,
        msg: &Odometry,
    ) -> Result<(), ClientError> {
        self.ports(robot)?
            .odom
            .send_copy(*msg)
            .map_err(|e| ipc_err("sending odometry", e))?;
        self.notify(WAKE_ODOMETRY)
    }

    /// Appends every pose estimate received to `out`.
    pub(crate) fn receive_poses(
        &self,
        robot: &RobotId,
        out: &mut Vec<PoseEstimate>,
    ) -> Result<(), ClientError> {
        let ports = self.ports(robot)?;
        loop {
            match ports.pose.receive() {
                Ok(Some(s)) => out.push(*s.payload()),
                Ok(None) => return Ok(()),
                Err(e) => return Err(ipc_err("receiving poses", e)),
            }
        }
    }
}
