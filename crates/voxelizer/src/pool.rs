//! Fork-safe rayon pools, lent out one call at a time.
//!
//! A call asks for `n` workers and gets a pool of `n` threads that no other call uses while it
//! runs (a [`Lease`]); when the call ends the pool goes back to an idle list and the next call
//! of that size reuses it. So two Python threads that each ask for `num_threads=1` really run
//! on two threads at once, instead of queueing on one shared worker.
//!
//! A rayon pool created before `fork()` has no threads in the child, and any job handed to it
//! there waits forever (PyTorch DataLoader workers fork). The idle lists are therefore keyed by
//! the process id: a child sees a different pid, forgets the parent's pools (their threads do
//! not exist in the child, so they are leaked rather than dropped) and builds its own.

use std::collections::HashMap;
use std::sync::Mutex;

use crate::error::{Error, Result};

/// Environment variable giving the default number of worker threads.
pub const NUM_THREADS_ENV: &str = "DEEPFUSE_NUM_THREADS";

/// Largest accepted number of worker threads.
pub const MAX_THREADS: usize = 1024;

/// Idle pools kept per size; a pool returned when this many are idle is dropped.
const MAX_IDLE_PER_SIZE: usize = 16;

struct Idle {
    pid: u32,
    by_size: HashMap<usize, Vec<Pooled>>,
    next_id: u64,
}

struct Pooled {
    id: u64,
    pool: rayon::ThreadPool,
}

static IDLE: Mutex<Option<Idle>> = Mutex::new(None);

/// The number of threads used when the caller passes 0: `DEEPFUSE_NUM_THREADS` if set, else
/// the number of available cores. An unset or empty variable means "not set"; anything but an
/// integer in `1..=1024` is an error naming the variable.
pub fn default_num_threads() -> Result<usize> {
    match std::env::var(NUM_THREADS_ENV) {
        Ok(v) if !v.trim().is_empty() => match v.trim().parse::<usize>() {
            Ok(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
            _ => Err(Error::value(
                NUM_THREADS_ENV,
                format!("expected an integer in 1..={MAX_THREADS}, got {v:?}"),
            )),
        },
        Err(std::env::VarError::NotUnicode(v)) => Err(Error::value(
            NUM_THREADS_ENV,
            format!("expected an integer in 1..={MAX_THREADS}, got {v:?}"),
        )),
        _ => Ok(std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
    }
}

/// The worker count for a request of `num_threads` (0 = default).
pub fn resolve(num_threads: usize) -> Result<usize> {
    if num_threads == 0 {
        return default_num_threads();
    }
    if num_threads > MAX_THREADS {
        return Err(Error::value(
            "num_threads",
            format!("{num_threads} is more than the supported {MAX_THREADS}"),
        ));
    }
    Ok(num_threads)
}

/// A pool of workers that belongs to one call until dropped.
pub struct Lease {
    pooled: Option<Pooled>,
    size: usize,
    pid: u32,
}

impl Lease {
    /// The pool (valid until the lease is dropped).
    pub fn pool(&self) -> &rayon::ThreadPool {
        &self.pooled.as_ref().expect("present until drop").pool
    }

    /// An identifier of the pool, unique in this process (for tests of the reuse).
    pub fn id(&self) -> u64 {
        self.pooled.as_ref().expect("present until drop").id
    }

    /// Run `f` inside the pool.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool().install(f)
    }
}

fn lock_idle() -> std::sync::MutexGuard<'static, Option<Idle>> {
    // A poisoned lock only means another thread panicked while holding it; the lists are valid.
    let mut guard = IDLE.lock().unwrap_or_else(|e| e.into_inner());
    let pid = std::process::id();
    if guard.as_ref().map(|p| p.pid) != Some(pid) {
        let next_id = guard.as_ref().map_or(0, |p| p.next_id);
        if let Some(old) = guard.take() {
            // Inherited from the parent across fork: its worker threads are gone. Never drop it.
            std::mem::forget(old);
        }
        *guard = Some(Idle {
            pid,
            by_size: HashMap::new(),
            next_id,
        });
    }
    guard
}

impl Drop for Lease {
    fn drop(&mut self) {
        let Some(pooled) = self.pooled.take() else { return };
        let mut guard = lock_idle();
        let idle = guard.as_mut().expect("initialised by lock_idle");
        if idle.pid != self.pid {
            // Leased before a fork; the threads belong to the parent.
            std::mem::forget(pooled);
            return;
        }
        let list = idle.by_size.entry(self.size).or_default();
        if list.len() < MAX_IDLE_PER_SIZE {
            list.push(pooled);
        }
    }
}

/// Borrow a pool of `num_threads` workers (0 = default) for the current call.
pub fn lease(num_threads: usize) -> Result<Lease> {
    let n = resolve(num_threads)?;
    let pid = std::process::id();
    let id = {
        let mut guard = lock_idle();
        let idle = guard.as_mut().expect("initialised by lock_idle");
        if let Some(pooled) = idle.by_size.get_mut(&n).and_then(Vec::pop) {
            return Ok(Lease {
                pooled: Some(pooled),
                size: n,
                pid,
            });
        }
        idle.next_id += 1;
        idle.next_id
    };
    // Built outside the lock: starting threads takes a while.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("deepfuse-{i}"))
        .build()
        .map_err(|e| Error::Pool(e.to_string()))?;
    Ok(Lease {
        pooled: Some(Pooled { id, pool }),
        size: n,
        pid,
    })
}

/// Run `f` inside a pool of `num_threads` workers (0 = default).
pub fn install<R: Send>(num_threads: usize, f: impl FnOnce() -> R + Send) -> Result<R> {
    Ok(lease(num_threads)?.install(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pools_are_reused_but_never_shared() {
        // Size 5 is used by no other test, so the idle list of that size is this test's alone.
        let a = lease(5).unwrap();
        assert_eq!(a.pool().current_num_threads(), 5);
        let b = lease(5).unwrap();
        assert_ne!(a.id(), b.id(), "two live leases must not share a pool");
        let ida = a.id();
        drop(a);
        let c = lease(5).unwrap();
        assert_eq!(c.id(), ida, "a returned pool is reused");
        drop(b);
        drop(c);
        assert_eq!(lease(1).unwrap().pool().current_num_threads(), 1);
        assert_eq!(install(3, rayon::current_num_threads).unwrap(), 3);
    }

    #[test]
    fn absurd_thread_counts_are_rejected() {
        assert!(matches!(lease(100_000), Err(Error::Value { .. })));
        assert!(matches!(resolve(MAX_THREADS + 1), Err(Error::Value { .. })));
        assert_eq!(resolve(7).unwrap(), 7);
    }
}
