//! The daemon's one robot registry: the robots being served, by id, each with what the IPC thread owns for it
//! (its ports), and a read-only view of the same robots for the other threads (the metrics endpoint).
//!
//! The registry is the only place robots are added or removed, and it updates the view in the same call, so the
//! two cannot drift apart. It is generic over the entry so that it is tested without processes; the daemon's
//! entries are [`super::ports::RobotPorts`]. This module must not create IPC resources or localize.

use mcl_dlf_proto::RobotId;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// What an entry shows to the other threads (the daemon's: its `Arc<Robot>`).
pub(crate) trait Entry {
    /// The shared part of the entry.
    type Shared: Clone + Send + 'static;
    /// The shared part, cloned into the view.
    fn shared(&self) -> Self::Shared;
}

/// Why a robot could not be added.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub(crate) enum AddError {
    /// The id is registered already.
    #[error("robot already registered")]
    Exists,
    /// The registry holds the most robots it may.
    #[error("too many robots (at most {0})")]
    Full(usize),
}

/// The registry's robots as the other threads see them: the shared part of every entry, in id order.
#[derive(Debug)]
pub(crate) struct RobotView<S> {
    robots: Mutex<Vec<(RobotId, S)>>,
}

impl<S: Clone> RobotView<S> {
    /// The robots' shared parts, in id order.
    pub(crate) fn snapshot(&self) -> Vec<S> {
        self.robots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .map(|(_, s)| s.clone())
            .collect()
    }
}

/// The robots being served: entries by id (IPC thread) and the view of them for the other threads.
#[derive(Debug)]
pub(crate) struct Registry<E: Entry> {
    entries: BTreeMap<RobotId, E>,
    view: Arc<RobotView<E::Shared>>,
    max_robots: usize,
}

impl<E: Entry> Registry<E> {
    /// An empty registry that holds at most `max_robots`.
    pub(crate) fn new(max_robots: usize) -> Self {
        Self {
            entries: BTreeMap::new(),
            view: Arc::new(RobotView {
                robots: Mutex::new(Vec::new()),
            }),
            max_robots,
        }
    }

    /// The view for the other threads (it follows every later change).
    pub(crate) fn view(&self) -> Arc<RobotView<E::Shared>> {
        self.view.clone()
    }

    /// Most robots served at once.
    pub(crate) fn max_robots(&self) -> usize {
        self.max_robots
    }

    /// Changes the limit (a reload); robots above it stay registered.
    pub(crate) fn set_max_robots(&mut self, max: usize) {
        self.max_robots = max;
    }

    /// Whether one more robot may be added.
    pub(crate) fn is_full(&self) -> bool {
        self.entries.len() >= self.max_robots
    }

    /// Robots registered.
    pub(crate) fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether `id` is registered.
    pub(crate) fn contains(&self, id: &RobotId) -> bool {
        self.entries.contains_key(id)
    }

    /// The entry of `id`.
    pub(crate) fn get(&self, id: &RobotId) -> Option<&E> {
        self.entries.get(id)
    }

    /// The entry of `id`, to change.
    pub(crate) fn get_mut(&mut self, id: &RobotId) -> Option<&mut E> {
        self.entries.get_mut(id)
    }

    /// The ids, in order.
    pub(crate) fn ids(&self) -> Vec<RobotId> {
        self.entries.keys().copied().collect()
    }

    /// The entries, in id order.
    pub(crate) fn iter(&self) -> impl Iterator<Item = (&RobotId, &E)> {
        self.entries.iter()
    }

    /// The entries, in id order, to change (the view keeps their shared parts as they were added).
    pub(crate) fn iter_mut(&mut self) -> impl Iterator<Item = (&RobotId, &mut E)> {
        self.entries.iter_mut()
    }

    /// Adds `id` with `entry`, if it is new and below the limit. Callers check first with [`Self::contains`]
    /// and [`Self::is_full`] before building an expensive entry; the error is the last line of defence.
    pub(crate) fn add(&mut self, id: RobotId, entry: E) -> Result<(), AddError> {
        if self.entries.contains_key(&id) {
            return Err(AddError::Exists);
        }
        if self.is_full() {
            return Err(AddError::Full(self.max_robots));
        }
        let shared = entry.shared();
        self.entries.insert(id, entry);
        let mut view = self.view.robots.lock().unwrap_or_else(|e| e.into_inner());
        let at = view.partition_point(|(v, _)| *v < id);
        view.insert(at, (id, shared));
        Ok(())
    }

    /// Removes `id`; its entry, or `None` when it was not registered.
    pub(crate) fn remove(&mut self, id: &RobotId) -> Option<E> {
        let entry = self.entries.remove(id)?;
        self.view
            .robots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .retain(|(v, _)| v != id);
        Some(entry)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An entry whose shared part is its name.
    struct Named(&'static str);

    impl Entry for Named {
        type Shared = &'static str;
        fn shared(&self) -> &'static str {
            self.0
        }
    }

    fn id(s: &str) -> RobotId {
        RobotId::new(s).unwrap()
    }

    #[test]
    fn the_view_follows_every_add_and_remove_in_id_order() {
        let mut r = Registry::new(3);
        let view = r.view();
        r.add(id("charlie"), Named("c")).unwrap();
        r.add(id("alpha"), Named("a")).unwrap();
        r.add(id("bravo"), Named("b")).unwrap();
        assert_eq!(view.snapshot(), ["a", "b", "c"]);
        assert_eq!(r.ids(), [id("alpha"), id("bravo"), id("charlie")]);
        assert!(r.remove(&id("bravo")).is_some());
        assert!(r.remove(&id("bravo")).is_none());
        assert_eq!(view.snapshot(), ["a", "c"]);
        assert_eq!(r.len(), 2);
        assert!(r.contains(&id("alpha")) && !r.contains(&id("bravo")));
    }

    #[test]
    fn duplicates_and_the_limit_are_refused_and_leave_the_view_alone() {
        let mut r = Registry::new(2);
        r.add(id("a"), Named("a")).unwrap();
        assert_eq!(r.add(id("a"), Named("again")), Err(AddError::Exists));
        r.add(id("b"), Named("b")).unwrap();
        assert!(r.is_full());
        assert_eq!(r.add(id("c"), Named("c")), Err(AddError::Full(2)));
        assert_eq!(r.view().snapshot(), ["a", "b"]);
        // A reload that lowers the limit keeps the robots; one that raises it lets another in.
        r.set_max_robots(1);
        assert_eq!(r.len(), 2);
        r.set_max_robots(3);
        r.add(id("c"), Named("c")).unwrap();
        assert_eq!(r.max_robots(), 3);
        assert_eq!(r.get(&id("c")).map(|e| e.0), Some("c"));
        if let Some((_, e)) = r.iter_mut().find(|(k, _)| **k == id("c")) {
            e.0 = "changed";
        }
        assert_eq!(
            r.iter().map(|(_, e)| e.0).collect::<Vec<_>>(),
            ["a", "b", "changed"]
        );
        // The view keeps the shared part as added (the daemon's is an Arc to the same robot).
        assert_eq!(r.view().snapshot(), ["a", "b", "c"]);
    }
}
