//! Where a robot's pose estimates go: its iceoryx2 pose service, zenoh, or both. The robot's worker and the IPC
//! thread publish through it; it does nothing else.

use super::Svc;
use super::fleet::link::PosePublisher;
use iceoryx2::port::publisher::Publisher;
use mcl_dlf_proto::PoseEstimate;

/// Where a robot's pose estimates go: its iceoryx2 pose service (a local robot), zenoh (a remote robot, and
/// every robot of a daemon in a fleet), or both.
pub(crate) struct PoseOutputs {
    local: Option<Publisher<Svc, PoseEstimate, ()>>,
    remote: Option<PosePublisher>,
}

impl PoseOutputs {
    /// The outputs of a robot: `local` for one on this host, `remote` when the daemon has zenoh.
    pub(crate) fn new(
        local: Option<Publisher<Svc, PoseEstimate, ()>>,
        remote: Option<PosePublisher>,
    ) -> Self {
        Self { local, remote }
    }

    /// Publishes `est` on every output; the first failure, described.
    pub(crate) fn send(&self, est: PoseEstimate) -> Result<(), String> {
        let mut failed = None;
        if let Some(p) = &self.local
            && let Err(e) = p.send_copy(est)
        {
            failed = Some(format!("iceoryx2: {e:?}"));
        }
        if let Some(p) = &self.remote
            && let Err(e) = p.send(&est)
        {
            failed.get_or_insert(format!("zenoh: {e}"));
        }
        failed.map_or(Ok(()), Err)
    }
}
