//! A work queue of episode indices shared by workers on many servers: a worker takes the next
//! index, or waits while others are still running one (a failed one comes back), and stops
//! when nothing is pending and nothing is in flight, or when the work was stopped. What the
//! workers gather (`E`: finished records, failures) lives under the same lock.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};

/// The episodes still to run, and what the workers gathered.
pub struct WorkQueue<E = ()> {
    state: Mutex<State<E>>,
    wake: Condvar,
}

struct State<E> {
    pending: VecDeque<usize>,
    in_flight: usize,
    stopped: bool,
    gathered: E,
}

impl<E: Default> WorkQueue<E> {
    /// A queue of `pending` indices, nothing gathered yet.
    pub fn new(pending: VecDeque<usize>) -> Self {
        let state = State { pending, in_flight: 0, stopped: false, gathered: E::default() };
        WorkQueue { state: Mutex::new(state), wake: Condvar::new() }
    }
}

impl<E> WorkQueue<E> {
    fn lock(&self) -> MutexGuard<'_, State<E>> {
        self.state.lock().expect("queue lock")
    }

    /// The next index; waits while others are in flight; `None` when all are done or the work
    /// was stopped.
    pub fn take(&self) -> Option<usize> {
        let mut s = self.lock();
        loop {
            if s.stopped {
                return None;
            }
            if let Some(i) = s.pending.pop_front() {
                s.in_flight += 1;
                return Some(i);
            }
            if s.in_flight == 0 {
                return None;
            }
            s = self.wake.wait(s).expect("queue lock");
        }
    }

    /// An index taken finished; `record` adds what it gave to the gathered state.
    pub fn done<R>(&self, record: impl FnOnce(&mut E) -> R) -> R {
        let mut s = self.lock();
        s.in_flight -= 1;
        let r = record(&mut s.gathered);
        self.wake.notify_all();
        r
    }

    /// `index` failed: back at the front for another worker; `record` notes why.
    pub fn give_back(&self, index: usize, record: impl FnOnce(&mut E)) {
        let mut s = self.lock();
        s.in_flight -= 1;
        s.pending.push_front(index);
        record(&mut s.gathered);
        self.wake.notify_all();
    }

    /// Adds to the gathered state, no index involved (a server that never started).
    pub fn note(&self, record: impl FnOnce(&mut E)) {
        record(&mut self.lock().gathered);
    }

    /// No more indices for anyone (an error no other server would fix); `record` notes it.
    pub fn stop(&self, record: impl FnOnce(&mut E)) {
        let mut s = self.lock();
        s.stopped = true;
        record(&mut s.gathered);
        self.wake.notify_all();
    }

    /// What is still pending (in order), and what was gathered.
    pub fn into_parts(self) -> (VecDeque<usize>, E) {
        let s = self.state.into_inner().expect("queue lock");
        (s.pending, s.gathered)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_index_comes_back_and_stopping_ends_every_take() {
        let queue = WorkQueue::<Vec<usize>>::new((0..3).collect());
        let first = queue.take().unwrap();
        queue.give_back(first, |_| ());
        assert_eq!(queue.take(), Some(first), "a failed index is next");
        queue.done(|done| done.push(first));
        let second = queue.take().unwrap();
        queue.stop(|done| done.push(100));
        assert_eq!(queue.take(), None, "stopped");
        queue.done(|done| done.push(second));
        let (pending, done) = queue.into_parts();
        assert_eq!((pending, done), (VecDeque::from([2]), vec![first, 100, second]));
        // A worker waits while another's index may come back.
        let queue = WorkQueue::<()>::new(VecDeque::from([7]));
        let seven = queue.take().unwrap();
        std::thread::scope(|s| {
            let waiter = s.spawn(|| queue.take());
            std::thread::sleep(std::time::Duration::from_millis(50));
            queue.give_back(seven, |_| ());
            assert_eq!(waiter.join().unwrap(), Some(7));
        });
        queue.done(|_| ());
        assert_eq!(queue.take(), None, "all done");
    }
}
