//! One rayon pool per (process, size), rebuilt after `fork`.
//!
//! A rayon pool created before `fork()` has no threads in the child, and any job handed to it
//! there waits forever (PyTorch DataLoader workers fork). The pools are therefore keyed by the
//! process id: a child sees a different pid, forgets the parent's pools (their threads do not
//! exist in the child, so they are leaked rather than dropped) and builds its own.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};

/// Environment variable giving the default number of worker threads.
pub const NUM_THREADS_ENV: &str = "DEEPFUSE_NUM_THREADS";

struct Pools {
    pid: u32,
    by_size: HashMap<usize, Arc<rayon::ThreadPool>>,
}

static POOLS: Mutex<Option<Pools>> = Mutex::new(None);

/// The number of threads used when the caller passes 0: `DEEPFUSE_NUM_THREADS` if set to a
/// positive integer, else the number of available cores.
pub fn default_num_threads() -> usize {
    if let Ok(v) = std::env::var(NUM_THREADS_ENV) {
        if let Ok(n) = v.trim().parse::<usize>() {
            if n > 0 {
                return n;
            }
        }
    }
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// The pool of `num_threads` workers (0 = default) for the current process.
pub fn pool(num_threads: usize) -> Result<Arc<rayon::ThreadPool>> {
    let n = if num_threads == 0 {
        default_num_threads()
    } else {
        num_threads
    };
    if n > 1024 {
        return Err(Error::value(
            "num_threads",
            format!("{n} is more than the supported 1024"),
        ));
    }
    let pid = std::process::id();
    // A poisoned lock only means another thread panicked while holding it; the map is still valid.
    let mut guard = POOLS.lock().unwrap_or_else(|e| e.into_inner());
    if guard.as_ref().map(|p| p.pid) != Some(pid) {
        if let Some(old) = guard.take() {
            // Inherited from the parent across fork: its worker threads are gone. Never drop it.
            std::mem::forget(old);
        }
        *guard = Some(Pools {
            pid,
            by_size: HashMap::new(),
        });
    }
    let pools = guard.as_mut().expect("initialised above");
    if let Some(p) = pools.by_size.get(&n) {
        return Ok(p.clone());
    }
    let p = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("deepfuse-{i}"))
        .build()
        .map_err(|e| Error::Pool(e.to_string()))?;
    let p = Arc::new(p);
    pools.by_size.insert(n, p.clone());
    Ok(p)
}

/// Run `f` inside the pool of `num_threads` workers (0 = default).
pub fn install<R: Send>(num_threads: usize, f: impl FnOnce() -> R + Send) -> Result<R> {
    Ok(pool(num_threads)?.install(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pools_are_cached_by_size() {
        let a = pool(2).unwrap();
        let b = pool(2).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(a.current_num_threads(), 2);
        assert_eq!(pool(1).unwrap().current_num_threads(), 1);
    }

    #[test]
    fn absurd_thread_counts_are_rejected() {
        assert!(matches!(pool(100_000), Err(Error::Value { .. })));
    }
}
