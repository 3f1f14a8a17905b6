//! Who may speak for a robot: each registered robot has one [`Session`], held by the client that registered it
//! through a random 64-bit token. Every scan, odometry message and control request that changes the robot must
//! carry the token, so one client cannot unregister, re-hint or impersonate another client's robot.
//!
//! A session is a lease: a holder heard from within `lease` keeps it; a register with another token (a client
//! that restarted and lost its token, or one that takes over a dead robot) is refused until the holder has been
//! silent that long, and then gets a new token while the old one stops working. A register carrying the current
//! token resumes the session. After a daemon restart the saved tokens still work (the state file keeps them),
//! but nobody has been heard yet, so the first register takes the robot, with its old token or a new one.
//!
//! Pure logic: the time and the token source are passed in, so it is tested without processes or clocks. This
//! module must not do I/O.

use std::num::NonZeroU64;
use std::time::{Duration, Instant};

/// A robot's session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Session {
    /// Nobody holds it yet (a robot of the config file): the first register claims it.
    Open,
    /// Restored from the state file: the saved token still works, and nobody has been heard since the daemon
    /// started, so the first register claims it (the holder of the token keeps it; anyone else gets a new one).
    Restored {
        /// The saved token.
        token: NonZeroU64,
    },
    /// A client holds it with `token`; `heard` is when a message or request with the token last arrived.
    Held {
        /// The token every message and request must carry.
        token: NonZeroU64,
        /// When the holder was last heard.
        heard: Instant,
    },
}

/// The answer to a register request for a robot that is registered already.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Claim {
    /// The request carried the session's token: the same session goes on.
    Resumed(NonZeroU64),
    /// A new session: the robot's session was open, or its holder was silent for the whole lease. The old
    /// token, if any, no longer works.
    Granted(NonZeroU64),
    /// Another client holds the session and was heard within the lease.
    Held,
}

impl Session {
    /// A session held with `token`, heard at `now`.
    pub(crate) fn held(token: NonZeroU64, now: Instant) -> Self {
        Session::Held { token, heard: now }
    }

    /// The holder's token, if the session is held.
    pub(crate) fn token(&self) -> Option<NonZeroU64> {
        match self {
            Session::Open => None,
            Session::Restored { token } | Session::Held { token, .. } => Some(*token),
        }
    }

    /// Whether `presented` is the session's token (an open session admits nothing). The comparison takes the
    /// same time whatever the bytes.
    pub(crate) fn admits(&self, presented: u64) -> bool {
        self.token()
            .is_some_and(|t| constant_time_eq(t.get(), presented))
    }

    /// Checks `presented` and, when it is the session's token, notes that the holder was heard at `now`.
    pub(crate) fn check(&mut self, presented: u64, now: Instant) -> bool {
        let ok = self.admits(presented);
        match self {
            Session::Held { heard, .. } if ok => *heard = (*heard).max(now),
            Session::Restored { token } if ok => *self = Session::held(*token, now),
            _ => {}
        }
        ok
    }

    /// A register presenting `presented` at `now`: who holds the session afterwards. A holder keeps it for
    /// `lease` after it was last heard; `fresh` makes the token of a new session.
    pub(crate) fn claim(
        &mut self,
        presented: u64,
        now: Instant,
        lease: Duration,
        fresh: impl FnOnce() -> NonZeroU64,
    ) -> Claim {
        if self.check(presented, now)
            && let Some(token) = self.token()
        {
            return Claim::Resumed(token);
        }
        if let Session::Held { heard, .. } = *self
            && now.saturating_duration_since(heard) < lease
        {
            return Claim::Held;
        }
        let token = fresh();
        *self = Session::held(token, now);
        Claim::Granted(token)
    }
}

/// `a == b`, in a time that does not depend on where they differ.
fn constant_time_eq(a: u64, b: u64) -> bool {
    std::hint::black_box(a ^ b) == 0
}

/// A new session token from the thread's cryptographically secure generator (seeded from the OS); never 0, so
/// that 0 can mean "no token" on the wire.
pub(crate) fn new_token() -> NonZeroU64 {
    loop {
        if let Some(t) = NonZeroU64::new(rand::random::<u64>()) {
            return t;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tok(v: u64) -> NonZeroU64 {
        NonZeroU64::new(v).unwrap()
    }

    const LEASE: Duration = Duration::from_secs(10);

    #[test]
    fn an_open_session_admits_nothing_and_goes_to_the_first_register() {
        let t0 = Instant::now();
        let mut s = Session::Open;
        assert!(!s.admits(0) && !s.admits(7));
        assert!(!s.check(0, t0));
        assert_eq!(s.claim(0, t0, LEASE, || tok(41)), Claim::Granted(tok(41)));
        assert!(s.admits(41) && !s.admits(0) && !s.admits(42));
        assert_eq!(s.token(), Some(tok(41)));
    }

    #[test]
    fn the_holder_resumes_and_another_client_waits_for_the_lease_to_run_out() {
        let t0 = Instant::now();
        let mut s = Session::held(tok(5), t0);
        let never = || -> NonZeroU64 { panic!("no new token while the session is held") };
        // The holder's own register resumes it, at any time, and renews the lease.
        assert_eq!(
            s.claim(5, t0 + LEASE * 3, LEASE, never),
            Claim::Resumed(tok(5))
        );
        let heard = t0 + LEASE * 3;
        // Another client (no token, a wrong one) is refused while the holder is heard within the lease.
        assert_eq!(s.claim(0, heard + LEASE / 2, LEASE, never), Claim::Held);
        assert_eq!(s.claim(6, heard + LEASE / 2, LEASE, never), Claim::Held);
        // Each message with the token renews the lease; a refused one does not.
        assert!(s.check(5, heard + LEASE / 2));
        assert!(!s.check(6, heard + LEASE));
        assert_eq!(
            s.claim(
                0,
                heard + LEASE / 2 + LEASE - Duration::from_millis(1),
                LEASE,
                never
            ),
            Claim::Held
        );
        // Silent for the whole lease: the next register takes over, and the old token stops working.
        let late = heard + LEASE / 2 + LEASE;
        assert_eq!(s.claim(0, late, LEASE, || tok(9)), Claim::Granted(tok(9)));
        assert!(!s.admits(5) && s.admits(9));
        // A clock that runs backwards (an older `now`) never shortens a lease.
        assert!(s.check(9, late - LEASE));
        assert_eq!(s.claim(0, late + LEASE / 2, LEASE, never), Claim::Held);
    }

    #[test]
    fn a_restored_session_keeps_its_token_until_the_first_register_claims_it() {
        let t0 = Instant::now();
        let never = || -> NonZeroU64 { panic!("the holder keeps its token") };
        // The holder comes back first, by a message or a register: its token works, and it holds the session.
        let mut s = Session::Restored { token: tok(5) };
        assert!(s.check(5, t0));
        assert_eq!(s, Session::held(tok(5), t0));
        let mut s = Session::Restored { token: tok(5) };
        assert_eq!(s.claim(5, t0, LEASE, never), Claim::Resumed(tok(5)));
        assert_eq!(s.claim(0, t0 + LEASE / 2, LEASE, never), Claim::Held);
        // Another client comes first (the robot's software restarted with the daemon): it takes the robot at
        // once, without waiting for a lease nobody renewed, and the saved token stops working.
        let mut s = Session::Restored { token: tok(5) };
        assert!(!s.check(6, t0));
        assert_eq!(s.claim(0, t0, LEASE, || tok(8)), Claim::Granted(tok(8)));
        assert!(!s.admits(5) && s.admits(8));
    }

    #[test]
    fn tokens_are_random_and_never_zero() {
        let a: Vec<u64> = (0..64).map(|_| new_token().get()).collect();
        let mut b = a.clone();
        b.sort_unstable();
        b.dedup();
        assert_eq!(b.len(), a.len(), "64 tokens, no repeat");
        assert!(a.iter().all(|&t| t != 0));
    }
}
