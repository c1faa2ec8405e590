//! A work queue of episode indices shared by workers on many servers: a worker takes the next
//! index, or waits while others are still running one (a failed one comes back), and stops
//! when nothing is pending and nothing is in flight.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};

/// The episodes still to run.
pub struct WorkQueue {
    state: Mutex<(VecDeque<usize>, usize)>,
    wake: Condvar,
}

impl WorkQueue {
    /// A queue of `pending` indices.
    pub fn new(pending: VecDeque<usize>) -> Self {
        WorkQueue { state: Mutex::new((pending, 0)), wake: Condvar::new() }
    }

    /// The next index; waits while others are in flight; `None` when all are done.
    pub fn take(&self) -> Option<usize> {
        let mut s = self.state.lock().expect("queue lock");
        loop {
            if let Some(i) = s.0.pop_front() {
                s.1 += 1;
                return Some(i);
            }
            if s.1 == 0 {
                return None;
            }
            s = self.wake.wait(s).expect("queue lock");
        }
    }

    /// `index` finished.
    pub fn done(&self) {
        self.state.lock().expect("queue lock").1 -= 1;
        self.wake.notify_all();
    }

    /// `index` failed: back at the front for another worker.
    pub fn give_back(&self, index: usize) {
        let mut s = self.state.lock().expect("queue lock");
        s.1 -= 1;
        s.0.push_front(index);
        self.wake.notify_all();
    }

    /// What is still pending.
    pub fn into_pending(self) -> VecDeque<usize> {
        self.state.into_inner().expect("queue lock").0
    }
}
