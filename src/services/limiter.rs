//! A counting semaphore that bounds the calls in flight to one service.
//!
//! A run shares one [`Limiter`] per service across every item and thread, so
//! `max_concurrency = 4` means four requests at once for the whole run, not
//! four per item. The permit is an RAII guard: a panicking or erroring call
//! still gives its slot back.

use std::sync::{Arc, Condvar, Mutex, PoisonError};

/// At most `limit` holders of a [`Permit`] at any time.
#[derive(Debug)]
pub struct Limiter {
    limit: usize,
    in_use: Mutex<usize>,
    freed: Condvar,
}

/// One slot of a [`Limiter`], released on drop.
#[derive(Debug)]
pub struct Permit<'a> {
    limiter: &'a Limiter,
}

impl Limiter {
    /// A limiter with `limit` slots (at least one).
    pub fn new(limit: usize) -> Arc<Self> {
        Arc::new(Self {
            limit: limit.max(1),
            in_use: Mutex::new(0),
            freed: Condvar::new(),
        })
    }

    /// The number of slots.
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// Waits for a free slot and takes it.
    pub fn acquire(&self) -> Permit<'_> {
        // The counter is a plain integer that no panic can leave half-updated,
        // so a poisoned lock is still safe to use.
        let mut in_use = self.in_use.lock().unwrap_or_else(PoisonError::into_inner);
        while *in_use >= self.limit {
            in_use = self
                .freed
                .wait(in_use)
                .unwrap_or_else(PoisonError::into_inner);
        }
        *in_use += 1;
        Permit { limiter: self }
    }
}

impl Drop for Permit<'_> {
    fn drop(&mut self) {
        let mut in_use = self
            .limiter
            .in_use
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        *in_use -= 1;
        drop(in_use);
        self.limiter.freed.notify_one();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn never_more_holders_than_the_limit() {
        let limiter = Limiter::new(3);
        let current = AtomicUsize::new(0);
        let peak = AtomicUsize::new(0);
        std::thread::scope(|s| {
            for _ in 0..12 {
                s.spawn(|| {
                    for _ in 0..50 {
                        let _permit = limiter.acquire();
                        let now = current.fetch_add(1, Ordering::SeqCst) + 1;
                        peak.fetch_max(now, Ordering::SeqCst);
                        std::thread::yield_now();
                        current.fetch_sub(1, Ordering::SeqCst);
                    }
                });
            }
        });
        assert!(peak.load(Ordering::SeqCst) <= 3);
        assert_eq!(current.load(Ordering::SeqCst), 0);
        // Every slot came back: all three can be held at once again.
        let held: Vec<_> = (0..3).map(|_| limiter.acquire()).collect();
        assert_eq!(held.len(), 3);
    }

    #[test]
    fn zero_means_one() {
        assert_eq!(Limiter::new(0).limit(), 1);
    }
}
