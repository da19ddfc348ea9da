//! Cancellation of a computation whose caller stopped waiting for it.
//!
//! The service runs a correspondence on a blocking thread; when the request's future is dropped (its
//! timeout, or the client going away) the computation should stop at its next check instead of
//! running to the end. A [`Cancel`] is a shared flag that the numerical code checks between its
//! steps (ZoomOut rounds, the refinement's runs); a [`CancelOnDrop`] held by the waiting side sets it
//! when it is dropped. The default [`Cancel`] is never cancelled, so callers without a deadline pass
//! nothing.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A flag that stops a computation at its next check ([`Cancel::check`]).
#[derive(Clone, Debug, Default)]
pub struct Cancel(Option<Arc<AtomicBool>>);

/// The computation was stopped because its caller no longer waits for it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("cancelled: the caller stopped waiting")]
pub struct Cancelled;

impl Cancel {
    /// A flag that can be set (by [`Cancel::cancel`] or a [`CancelOnDrop`]).
    pub fn new() -> Cancel {
        Cancel(Some(Arc::new(AtomicBool::new(false))))
    }

    /// A flag that is never set (the same as `Cancel::default()`).
    pub fn never() -> Cancel {
        Cancel(None)
    }

    pub fn cancel(&self) {
        if let Some(f) = &self.0 {
            f.store(true, Ordering::Relaxed);
        }
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.as_ref().is_some_and(|f| f.load(Ordering::Relaxed))
    }

    /// `Err(Cancelled)` once the flag is set: `cancel.check()?` between steps.
    pub fn check(&self) -> Result<(), Cancelled> {
        if self.is_cancelled() {
            Err(Cancelled)
        } else {
            Ok(())
        }
    }

    /// A guard that sets this flag when it is dropped, unless [`CancelOnDrop::disarm`]ed.
    pub fn on_drop(&self) -> CancelOnDrop {
        CancelOnDrop(Some(self.clone()))
    }
}

/// Sets its [`Cancel`] when dropped: the waiting side holds it, so that dropping the wait (a timeout
/// dropping a request's future) cancels what it waited for.
#[derive(Debug)]
pub struct CancelOnDrop(Option<Cancel>);

impl CancelOnDrop {
    /// The wait ended normally: dropping the guard no longer cancels.
    pub fn disarm(mut self) {
        self.0 = None;
    }
}

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        if let Some(c) = self.0.take() {
            c.cancel();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dropped_guard_cancels_and_a_disarmed_one_does_not() {
        let c = Cancel::new();
        assert_eq!(c.check(), Ok(()));
        c.on_drop().disarm();
        assert!(!c.is_cancelled());
        drop(c.on_drop());
        assert!(c.is_cancelled());
        assert_eq!(c.clone().check(), Err(Cancelled));
        let never = Cancel::never();
        never.cancel();
        drop(never.on_drop());
        assert_eq!(never.check(), Ok(()));
    }
}
