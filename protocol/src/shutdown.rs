//! When a role stops, and why: decided in one place.
//!
//! Every role loop holds a [`Shutdown`] (through its [`crate::Wire`]). It is the only
//! thing that says "stop now": a role process builds it from SIGINT/SIGTERM
//! ([`Shutdown::on_signals`]), a role on a thread gets one that is triggered by hand
//! ([`Shutdown::manual`]), and the wire itself records a peer that left the run. Once a
//! cause is recorded it stays, and the first cause wins; every publisher gives up a
//! blocked send, every wait returns, and a failed send is reported as
//! [`crate::WireError::Stopped`] with that cause rather than as an error of its own.

use std::sync::{Arc, OnceLock};

use crate::signals;

/// Why a role stops before its work is done.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopCause {
    /// SIGINT or SIGTERM reached this process.
    Signal,
    /// [`Shutdown::trigger`] was called (the code that owns the role asked it to stop).
    Requested,
    /// A peer this role depends on left the run (its node is gone) without saying so.
    PeerGone(String),
}

impl std::fmt::Display for StopCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopCause::Signal => f.write_str("stopped by a signal"),
            StopCause::Requested => f.write_str("asked to stop"),
            StopCause::PeerGone(peer) => write!(f, "{peer} left the run"),
        }
    }
}

/// A role's stop flag and its cause; clones share it.
#[derive(Debug, Clone)]
pub struct Shutdown {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    cause: OnceLock<StopCause>,
    /// Whether SIGINT/SIGTERM to this process count (a process's roles) or not (roles on
    /// threads, whose process may host many runs).
    signals: bool,
}

impl Shutdown {
    /// Stops on SIGINT or SIGTERM to this process, whatever other signal follows: installs
    /// [`signals::install`]'s handlers, which only record the signal, so a role always
    /// shuts down in order.
    pub fn on_signals() -> Self {
        signals::install();
        let s = Self::new(true);
        s.cause();
        s
    }

    /// Stops only when [`Shutdown::trigger`] is called or a peer leaves; signals are left
    /// to the process (for roles on threads, as in tests).
    pub fn manual() -> Self {
        Self::new(false)
    }

    fn new(signals: bool) -> Self {
        Self {
            inner: Arc::new(Inner {
                cause: OnceLock::new(),
                signals,
            }),
        }
    }

    /// Whether this handle stops on the process's signals.
    pub fn watches_signals(&self) -> bool {
        self.inner.signals
    }

    /// Asks every holder of this handle to stop.
    pub fn trigger(&self) {
        self.stop(StopCause::Requested);
    }

    /// Records `cause` unless another was recorded first.
    pub fn stop(&self, cause: StopCause) {
        // A signal this process already received is the first cause, even if nothing has
        // looked at the flag since: a Ctrl-C reaches every role at once, and a peer's BYE
        // (it took the signal too) must not be reported as the reason the run stopped.
        if self.inner.signals && signals::received().is_some() {
            let _ = self.inner.cause.set(StopCause::Signal);
        }
        let _ = self.inner.cause.set(cause);
    }

    /// Why the role must stop, once it must (the cause stays).
    pub fn cause(&self) -> Option<StopCause> {
        self.requested()
            .then(|| self.inner.cause.get().cloned())
            .flatten()
    }

    /// True once the role must stop. Cheap: an atomic load, and for a handle that watches
    /// signals one more (the process's stop-signal flag).
    pub fn requested(&self) -> bool {
        if self.inner.cause.get().is_some() {
            return true;
        }
        if self.inner.signals && signals::received().is_some() {
            self.stop(StopCause::Signal);
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_cause_wins_and_clones_share_it() {
        let a = Shutdown::manual();
        let b = a.clone();
        assert!(!a.requested() && a.cause().is_none());
        b.stop(StopCause::PeerGone("actor-1".into()));
        a.trigger();
        assert!(a.requested());
        assert_eq!(a.cause(), Some(StopCause::PeerGone("actor-1".into())));
        assert_eq!(b.cause().unwrap().to_string(), "actor-1 left the run");
        assert!(!Shutdown::manual().requested(), "handles are independent");
    }
}
