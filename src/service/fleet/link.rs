//! The daemon's zenoh session: the fleet's key space as seen from the IPC thread.
//!
//! zenoh delivers samples and queries on its own threads. Each callback here only copies what arrived into a
//! bounded [`Mailbox`] and wakes the IPC thread (the same wake-up event the iceoryx2 clients notify), which
//! takes the mailboxes' contents on its next round and decides there. Nothing here decides or localizes.

use super::config::ZenohConfig;
use super::ownership::{DaemonId, Event};
use super::session::{read_status, zenoh_config};
use mcl_dlf_proto::fleet_keys::{
    RemoteTopic, control_key, daemon_key, every_daemon_key, every_owner_key, every_robot_key,
    owner_key, parse_daemon_key, parse_owner_key, robot_key, status_attachment,
};
use mcl_dlf_proto::{
    ControlResponse, PoseEstimate, RobotId, RobotStatus, SCAN_CODEC_HEADER_LEN, ScanHeader,
    to_bytes,
};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::sample::{Sample, SampleKind};

/// Most control queries waiting for the IPC thread (more are refused at once).
const MAX_QUERIES: usize = 256;
/// Most fleet events waiting for the IPC thread (tokens and statuses; the oldest give way).
const MAX_EVENTS: usize = 65_536;
/// Slots of a remote robot's scan mailbox (as the iceoryx2 subscriber's).
const SCAN_SLOTS: usize = 2;

/// Why the zenoh transport could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    /// A `[zenoh]` value zenoh's own config refused.
    #[error("zenoh config {key}: {source}")]
    Config {
        /// zenoh's config key.
        key: &'static str,
        /// zenoh's error.
        #[source]
        source: zenoh::Error,
    },
    /// The session could not be opened (an endpoint that cannot be listened on, say).
    #[error("opening the zenoh session: {0}")]
    Open(#[source] zenoh::Error),
    /// A publisher, subscriber, queryable or token could not be declared.
    #[error("zenoh: declaring {what}: {source}")]
    Declare {
        /// What.
        what: String,
        /// zenoh's error.
        #[source]
        source: zenoh::Error,
    },
}

fn declare(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> FleetError {
    let what = what.into();
    move |source| FleetError::Declare { what, source }
}

/// Wakes the IPC thread.
pub(crate) type Wake = Arc<dyn Fn() + Send + Sync>;

/// A bounded queue from zenoh's threads to the IPC thread: when full, the oldest item gives way.
#[derive(Debug)]
pub(crate) struct Mailbox<T> {
    items: Mutex<VecDeque<T>>,
    capacity: usize,
}

impl<T> Mailbox<T> {
    pub(crate) fn new(capacity: usize) -> Self {
        Self {
            items: Mutex::new(VecDeque::with_capacity(capacity.min(64))),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<T>> {
        self.items.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Adds `item`, pushing the oldest out when full (as an iceoryx2 subscriber's buffer does).
    pub(crate) fn push(&self, item: T) {
        let mut items = self.lock();
        if items.len() >= self.capacity {
            items.pop_front();
        }
        items.push_back(item);
    }

    /// Adds `item` unless full; returns it back when full.
    fn try_push(&self, item: T) -> Result<(), T> {
        let mut items = self.lock();
        if items.len() >= self.capacity {
            return Err(item);
        }
        items.push_back(item);
        Ok(())
    }

    /// The oldest item.
    pub(crate) fn pop(&self) -> Option<T> {
        self.lock().pop_front()
    }

    /// Everything waiting, oldest first.
    pub(crate) fn take_all(&self) -> Vec<T> {
        self.lock().drain(..).collect()
    }
}

/// A message of a remote robot as it arrived.
#[derive(Debug)]
pub(crate) enum Arrived {
    /// Its bytes.
    Bytes(Vec<u8>),
    /// Refused unread: more bytes than the largest scan the daemon accepts.
    Oversized,
}

/// The daemon's zenoh session and its fleet-wide declarations.
pub(crate) struct FleetLink {
    session: zenoh::Session,
    prefix: String,
    me: DaemonId,
    wake: Wake,
    events: Arc<Mailbox<Event>>,
    queries: Arc<Mailbox<Query>>,
    _daemon_token: LivelinessToken,
    _daemons: Subscriber<()>,
    _owners: Subscriber<()>,
    _statuses: Subscriber<()>,
    _control: Queryable<()>,
}

impl std::fmt::Debug for FleetLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FleetLink")
            .field("me", &self.me)
            .field("prefix", &self.prefix)
            .finish()
    }
}

impl FleetLink {
    /// Opens the session of `cfg`, declares this daemon's token, and listens for the fleet's tokens, statuses
    /// and control queries, each handed to the IPC thread through a mailbox and `wake`.
    pub(crate) fn open(cfg: &ZenohConfig, wake: Wake) -> Result<Self, FleetError> {
        let config = zenoh_config(cfg.mode, &cfg.listen, &cfg.connect, cfg.multicast_scouting)?;
        let session = zenoh::open(config).wait().map_err(FleetError::Open)?;
        let me: DaemonId = session.zid().to_string();
        let prefix = cfg.prefix.clone();
        let events = Arc::new(Mailbox::new(MAX_EVENTS));
        let queries = Arc::new(Mailbox::new(MAX_QUERIES));
        let daemon_token = session
            .liveliness()
            .declare_token(daemon_key(&prefix, &me))
            .wait()
            .map_err(declare("the daemon's liveliness token"))?;
        let on_daemon = {
            let (events, wake, prefix) = (events.clone(), wake.clone(), prefix.clone());
            move |s: Sample| {
                let Some(d) = parse_daemon_key(&prefix, s.key_expr().as_str()) else {
                    return;
                };
                events.push(match s.kind() {
                    SampleKind::Put => Event::DaemonUp(d.to_string()),
                    SampleKind::Delete => Event::DaemonDown(d.to_string()),
                });
                wake();
            }
        };
        let daemons = session
            .liveliness()
            .declare_subscriber(every_daemon_key(&prefix))
            .history(true)
            .callback(on_daemon)
            .wait()
            .map_err(declare("the daemons' token subscriber"))?;
        let on_owner = {
            let (events, wake, prefix) = (events.clone(), wake.clone(), prefix.clone());
            move |s: Sample| {
                let Some((robot, d)) = parse_owner_key(&prefix, s.key_expr().as_str()) else {
                    return;
                };
                events.push(match s.kind() {
                    SampleKind::Put => Event::OwnerUp(robot, d.to_string()),
                    SampleKind::Delete => Event::OwnerDown(robot, d.to_string()),
                });
                wake();
            }
        };
        let owners = session
            .liveliness()
            .declare_subscriber(every_owner_key(&prefix))
            .history(true)
            .callback(on_owner)
            .wait()
            .map_err(declare("the owners' token subscriber"))?;
        let on_status = {
            let (events, wake, prefix) = (events.clone(), wake.clone(), prefix.clone());
            move |s: Sample| {
                if let Some(e) = status_event(&prefix, &s) {
                    events.push(e);
                    wake();
                }
            }
        };
        let statuses = session
            .declare_subscriber(every_robot_key(&prefix, RemoteTopic::Status))
            .callback(on_status)
            .wait()
            .map_err(declare("the status subscriber"))?;
        let on_query = {
            let (queries, wake) = (queries.clone(), wake.clone());
            move |q: Query| {
                if let Err(q) = queries.try_push(q) {
                    // Dropping it unanswered ends it: the client's get returns no reply.
                    tracing::warn!(
                        "{MAX_QUERIES} control queries wait already: one from zenoh dropped"
                    );
                    drop(q);
                }
                wake();
            }
        };
        let control = session
            .declare_queryable(control_key(&prefix))
            .callback(on_query)
            .wait()
            .map_err(declare("the control queryable"))?;
        tracing::info!(
            daemon = me.as_str(),
            "zenoh: {} mode, listening on {:?}, connecting to {:?}, fleet prefix {prefix:?}",
            cfg.mode.as_str(),
            cfg.listen,
            cfg.connect
        );
        Ok(Self {
            session,
            prefix,
            me,
            wake,
            events,
            queries,
            _daemon_token: daemon_token,
            _daemons: daemons,
            _owners: owners,
            _statuses: statuses,
            _control: control,
        })
    }

    /// This daemon's id in the fleet (its zenoh id).
    pub(crate) fn me(&self) -> &DaemonId {
        &self.me
    }

    /// Everything the key space showed since the last call.
    pub(crate) fn take_events(&self) -> Vec<Event> {
        self.events.take_all()
    }

    /// The control queries waiting.
    pub(crate) fn take_queries(&self) -> Vec<Query> {
        self.queries.take_all()
    }

    /// The outputs every robot of this daemon has on zenoh: its pose and status publishers.
    pub(crate) fn outputs(&self, robot: &RobotId) -> Result<RobotOutputs, FleetError> {
        let pose_key = robot_key(&self.prefix, robot, RemoteTopic::Pose);
        let pose = self
            .session
            .declare_publisher(pose_key.clone())
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(declare(pose_key))?;
        let status_key = robot_key(&self.prefix, robot, RemoteTopic::Status);
        let status = self
            .session
            .declare_publisher(status_key.clone())
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(declare(status_key))?;
        Ok(RobotOutputs {
            pose: PosePublisher(pose),
            status: StatusPublisher {
                publisher: status,
                me: self.me.clone(),
            },
        })
    }

    /// A remote robot's inputs: its scan and odometry subscribers (scans larger than `max_scan_bytes` are refused
    /// unread), and the token that tells the fleet this daemon owns it.
    pub(crate) fn remote_inputs(
        &self,
        robot: &RobotId,
        max_scan_bytes: usize,
        odometry_slots: usize,
    ) -> Result<RemoteInputs, FleetError> {
        let scans = Arc::new(Mailbox::new(SCAN_SLOTS));
        let odometry = Arc::new(Mailbox::new(odometry_slots));
        let subscribe = |topic: RemoteTopic, mailbox: &Arc<Mailbox<Arrived>>, max: usize| {
            let (mailbox, wake) = (mailbox.clone(), self.wake.clone());
            let key = robot_key(&self.prefix, robot, topic);
            self.session
                .declare_subscriber(key.clone())
                .callback(move |s: Sample| {
                    mailbox.push(if s.payload().len() > max {
                        Arrived::Oversized
                    } else {
                        Arrived::Bytes(s.payload().to_bytes().into_owned())
                    });
                    wake();
                })
                .wait()
                .map_err(declare(key))
        };
        let scan_sub = subscribe(RemoteTopic::Scan, &scans, max_scan_bytes)?;
        let odom_sub = subscribe(
            RemoteTopic::Odom,
            &odometry,
            size_of::<mcl_dlf_proto::Odometry>() + 64,
        )?;
        let key = owner_key(&self.prefix, robot, &self.me);
        let owner = self
            .session
            .liveliness()
            .declare_token(key.clone())
            .wait()
            .map_err(declare(key))?;
        Ok(RemoteInputs {
            scans,
            odometry,
            _scan_sub: scan_sub,
            _odom_sub: odom_sub,
            _owner: owner,
        })
    }
}

/// The most bytes a scan of `max_points` may take: its header, the codec's header and 16 bytes a point (the
/// largest encoding, before compression; LZ4 can only add a little to incompressible data).
pub(crate) fn max_scan_bytes(max_points: usize) -> usize {
    size_of::<ScanHeader>() + SCAN_CODEC_HEADER_LEN + max_points.saturating_mul(16) * 102 / 100 + 64
}

/// A status sample as an event: its robot, its daemon and session, its pose (anything malformed is ignored).
fn status_event(prefix: &str, s: &Sample) -> Option<Event> {
    let seen = read_status(prefix, s)?;
    let pose = (seen.status.last_fix_stamp_ns != 0)
        .then(|| super::super::wire::pose_from_wire(&seen.status.pose))
        .flatten();
    Some(Event::Status {
        robot: seen.robot,
        daemon: seen.daemon,
        pose,
        token: seen.session_token,
    })
}

/// Answers a control query with `response`'s bytes.
pub(crate) fn reply(query: &Query, response: &ControlResponse) {
    let bytes = to_bytes(response).to_vec();
    if let Err(e) = query.reply(query.key_expr().clone(), bytes).wait() {
        tracing::warn!("answering a control query over zenoh failed: {e}");
    }
}

/// A robot's pose estimates on `<prefix>/robot/<id>/pose`.
pub(crate) struct PosePublisher(Publisher<'static>);

impl PosePublisher {
    /// Publishes one estimate.
    pub(crate) fn send(&self, est: &PoseEstimate) -> Result<(), zenoh::Error> {
        self.0.put(to_bytes(est).to_vec()).wait()
    }
}

/// A robot's status on `<prefix>/robot/<id>/status`, naming this daemon and the robot's session.
pub(crate) struct StatusPublisher {
    publisher: Publisher<'static>,
    me: DaemonId,
}

impl StatusPublisher {
    /// Publishes `status` of a robot whose session token is `token` (0: none).
    pub(crate) fn send(&self, status: &RobotStatus, token: u64) {
        let put = self
            .publisher
            .put(to_bytes(status).to_vec())
            .attachment(status_attachment(&self.me, token))
            .wait();
        if let Err(e) = put {
            tracing::debug!("publishing a status over zenoh failed: {e}");
        }
    }
}

/// What every robot of a daemon with zenoh has there.
pub(crate) struct RobotOutputs {
    /// Its poses (handed to the robot's worker).
    pub(crate) pose: PosePublisher,
    /// Its status (the IPC thread's, once a housekeeping tick).
    pub(crate) status: StatusPublisher,
}

/// A remote robot's inputs: the mailboxes its subscribers fill, and its owner token (dropped with it).
pub(crate) struct RemoteInputs {
    /// Scans as they arrived.
    pub(crate) scans: Arc<Mailbox<Arrived>>,
    /// Odometry messages as they arrived.
    pub(crate) odometry: Arc<Mailbox<Arrived>>,
    _scan_sub: Subscriber<()>,
    _odom_sub: Subscriber<()>,
    _owner: LivelinessToken,
}
