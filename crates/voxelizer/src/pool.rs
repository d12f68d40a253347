//! Fork-safe rayon pools, lent out one call at a time.
//!
//! A call asks for `n` workers and gets a pool of `n` threads that no other call uses while it
//! runs (a [`Lease`]); when the call ends the pool goes back to an idle list and the next call
//! of that size reuses it. So two Python threads that each ask for `num_threads=1` really run
//! on two threads at once, instead of queueing on one shared worker.
//!
//! A rayon pool created before `fork()` has no threads in the child, and any job handed to it
//! there waits forever (PyTorch DataLoader workers fork). The idle lists are therefore kept per
//! process id: a child sees a different pid, forgets the parent's pools (their threads do not
//! exist in the child, so they are leaked rather than dropped) and builds its own. The lock
//! that guards a list belongs to that list, so a child never takes a lock inherited from its
//! parent: had another thread of the parent held it at the moment of `fork()`, it would stay
//! locked in the child forever (a hang seen once in ~100-300 forks of a parent whose other
//! threads were calling the kernels).
//!
//! Idle pools are kept for at most [`MAX_IDLE_SIZES`] sizes (the most recently returned ones)
//! and [`MAX_IDLE_PER_SIZE`] pools of each: a caller that passes many different thread counts
//! does not accumulate idle threads without bound. Only idle pools are ever dropped: a leased
//! pool belongs to its [`Lease`] (it is out of the idle lists) until the lease ends.

use std::sync::atomic::{AtomicPtr, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

use crate::error::{Error, Result};

/// Environment variable giving the default number of worker threads.
pub const NUM_THREADS_ENV: &str = "DEEPFUSE_NUM_THREADS";

/// Largest accepted number of worker threads.
pub const MAX_THREADS: usize = 1024;

/// Idle pools kept per size; a pool returned when this many are idle is dropped.
pub const MAX_IDLE_PER_SIZE: usize = 16;

/// Sizes whose idle pools are kept; returning a pool of another size drops the idle pools of
/// the least recently returned size.
pub const MAX_IDLE_SIZES: usize = 4;

/// One process's idle pools, with their own lock. Never freed once published (a child
/// inherits its parent's as memory it must not touch), so a `&'static` to it stays valid.
struct Idle {
    pid: u32,
    by_size: Mutex<IdleLists<Pooled>>,
}

/// Idle items (pools) by size, for at most [`MAX_IDLE_SIZES`] sizes and [`MAX_IDLE_PER_SIZE`]
/// items of each, least recently returned size first. Generic so its bounds are tested apart
/// from the process-wide lists (which every test shares).
struct IdleLists<T> {
    lists: Vec<(usize, Vec<T>)>,
}

impl<T> IdleLists<T> {
    const fn new() -> Self {
        IdleLists { lists: Vec::new() }
    }

    /// An idle item of `size`, if there is one (a size left without items is forgotten).
    fn take(&mut self, size: usize) -> Option<T> {
        let at = self.lists.iter().position(|(s, _)| *s == size)?;
        let item = self.lists[at].1.pop();
        if self.lists[at].1.is_empty() {
            self.lists.remove(at);
        }
        item
    }

    /// Keep `item` as an idle one of `size` (its size becomes the most recent); returns what
    /// no longer fits, for the caller to drop outside the lock: `item` itself when its size
    /// already has [`MAX_IDLE_PER_SIZE`] idle items, else the items of the least recently
    /// returned size when more than [`MAX_IDLE_SIZES`] sizes have some.
    fn put(&mut self, size: usize, item: T) -> Vec<T> {
        let mut list = match self.lists.iter().position(|(s, _)| *s == size) {
            Some(at) => self.lists.remove(at).1,
            None => Vec::new(),
        };
        let mut dropped = Vec::new();
        if list.len() < MAX_IDLE_PER_SIZE {
            list.push(item);
        } else {
            dropped.push(item);
        }
        self.lists.push((size, list));
        if self.lists.len() > MAX_IDLE_SIZES {
            dropped.extend(self.lists.remove(0).1);
        }
        dropped
    }

    /// The number of idle items of `size`.
    #[cfg(test)]
    fn count(&self, size: usize) -> usize {
        self.lists.iter().find(|(s, _)| *s == size).map_or(0, |(_, l)| l.len())
    }

    /// The sizes with idle items, least recently returned first.
    #[cfg(test)]
    fn sizes(&self) -> Vec<usize> {
        self.lists.iter().map(|(s, _)| *s).collect()
    }
}

struct Pooled {
    id: u64,
    pool: rayon::ThreadPool,
}

/// The current process's [`Idle`] (null before the first call). A lock-free pointer, so
/// reading it after `fork()` cannot block.
static IDLE: AtomicPtr<Idle> = AtomicPtr::new(std::ptr::null_mut());

/// Pool identifiers, unique in a process and never reused after a fork.
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// This process's idle pools: the published ones if they are this pid's, else a fresh set
/// that replaces the parent's (which is leaked, never dropped: its threads are not ours).
fn idle_here() -> &'static Idle {
    let pid = std::process::id();
    loop {
        let cur = IDLE.load(Ordering::Acquire);
        // SAFETY: a published `Idle` is never freed (see `Idle`).
        if let Some(idle) = unsafe { cur.as_ref() } {
            if idle.pid == pid {
                return idle;
            }
        }
        let fresh = Box::into_raw(Box::new(Idle {
            pid,
            by_size: Mutex::new(IdleLists::new()),
        }));
        match IDLE.compare_exchange(cur, fresh, Ordering::AcqRel, Ordering::Acquire) {
            // SAFETY: just published, never freed.
            Ok(_) => return unsafe { &*fresh },
            // Another thread of this process published its own first: use that one.
            Err(_) => {
                // SAFETY: `fresh` came from `Box::into_raw` above and was never published.
                drop(unsafe { Box::from_raw(fresh) })
            }
        }
    }
}

fn lock(idle: &'static Idle) -> MutexGuard<'static, IdleLists<Pooled>> {
    // A poisoned lock only means another thread panicked while holding it; the lists are valid.
    idle.by_size.lock().unwrap_or_else(|e| e.into_inner())
}

/// The number of threads used when the caller passes 0: `DEEPFUSE_NUM_THREADS` if set, else
/// the number of available cores. An unset or empty variable means "not set"; anything but an
/// integer in `1..=1024` is an error naming the variable.
///
/// Reads the environment. Where other threads change it under a lock of their own (in Python,
/// `os.environ[...] = ...` calls `setenv` with the GIL held), call this, or [`resolve`], while
/// holding that lock, and [`lease`] with the result: the Python bindings do.
pub fn default_num_threads() -> Result<usize> {
    num_threads_from(std::env::var_os(NUM_THREADS_ENV).as_deref())
}

/// [`default_num_threads`] for the value `value` of `DEEPFUSE_NUM_THREADS` (`None`: unset).
fn num_threads_from(value: Option<&std::ffi::OsStr>) -> Result<usize> {
    let invalid = |v: &dyn std::fmt::Debug| {
        Error::value(
            NUM_THREADS_ENV,
            format!("expected an integer in 1..={MAX_THREADS}, got {v:?}"),
        )
    };
    let Some(value) = value else {
        return Ok(available_cores());
    };
    let Some(v) = value.to_str() else {
        return Err(invalid(&value));
    };
    if v.trim().is_empty() {
        return Ok(available_cores());
    }
    match v.trim().parse::<usize>() {
        Ok(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
        _ => Err(invalid(&v)),
    }
}

/// The number of cores this process may run on (1 where unknown).
fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The worker count for a request of `num_threads` (0 = default). Reads the environment only
/// for 0 (see [`default_num_threads`]); the result is in `1..=MAX_THREADS`.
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

/// Stack size of every worker thread: the Rust default (2 MiB), given explicitly because a
/// thread started without one reads `RUST_MIN_STACK` from the environment, and pools are
/// started with the GIL released (see [`lease`]).
pub const WORKER_STACK_BYTES: usize = 2 << 20;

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

impl Drop for Lease {
    fn drop(&mut self) {
        let Some(pooled) = self.pooled.take() else { return };
        if std::process::id() != self.pid {
            // Leased before a fork; the threads belong to the parent.
            std::mem::forget(pooled);
            return;
        }
        let dropped = lock(idle_here()).put(self.size, pooled);
        // Dropped after the lock is released: a pool's drop signals its threads to end.
        drop(dropped);
    }
}

/// Borrow a pool of `num_threads` workers (0 = default) for the current call.
///
/// For `num_threads >= 1` this reads nothing from the environment (neither
/// `DEEPFUSE_NUM_THREADS` nor, starting a pool, `RUST_MIN_STACK` or `RAYON_NUM_THREADS`): the
/// Python bindings resolve the count with [`resolve`] while they hold the GIL and lease with it
/// released, so a Python thread that sets `os.environ` meanwhile cannot race a `getenv` here.
pub fn lease(num_threads: usize) -> Result<Lease> {
    let n = resolve(num_threads)?;
    let pid = std::process::id();
    let idle = lock(idle_here()).take(n);
    if let Some(pooled) = idle {
        return Ok(Lease {
            pooled: Some(pooled),
            size: n,
            pid,
        });
    }
    let id = NEXT_ID.fetch_add(1, Ordering::Relaxed);
    // Built outside the lock: starting threads takes a while.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("deepfuse-{i}"))
        .stack_size(WORKER_STACK_BYTES)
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

    /// Held by every test that returns pools to the process-wide lists: returning pools of other
    /// sizes meanwhile could evict the ones a test expects to find there.
    static SERIAL: Mutex<()> = Mutex::new(());

    fn serial() -> MutexGuard<'static, ()> {
        SERIAL.lock().unwrap_or_else(|e| e.into_inner())
    }

    #[test]
    fn idle_lists_keep_few_sizes_and_few_items_per_size() {
        let mut idle = IdleLists::new();
        for size in 1..=MAX_IDLE_SIZES {
            assert!(idle.put(size, size * 100).is_empty());
        }
        assert!(idle.put(1, 101).is_empty(), "size 1 now the most recent");
        assert_eq!(idle.sizes(), [2, 3, 4, 1]);
        // a fifth size drops the items of the least recently returned one (size 2)
        assert_eq!(idle.put(9, 900), [200]);
        assert_eq!(idle.sizes(), [3, 4, 1, 9]);
        assert_eq!(idle.count(1), 2);
        assert_eq!(idle.take(2), None);
        // taking the last item of a size forgets the size: it no longer counts against the bound
        assert_eq!(idle.take(3), Some(300));
        assert_eq!(idle.sizes(), [4, 1, 9]);
        assert!(idle.put(5, 500).is_empty());
        // at most MAX_IDLE_PER_SIZE items of one size: the one past it is handed back
        for i in 1..MAX_IDLE_PER_SIZE {
            assert!(idle.put(5, 500 + i).is_empty());
        }
        assert_eq!(idle.put(5, 999), [999]);
        assert_eq!(idle.count(5), MAX_IDLE_PER_SIZE);
        assert_eq!(
            idle.take(5),
            Some(500 + MAX_IDLE_PER_SIZE - 1),
            "the most recently returned first"
        );
    }

    #[test]
    fn many_thread_counts_keep_few_idle_pools_and_never_drop_a_leased_one() {
        let _serial = serial();
        let held = lease(6).unwrap();
        let held_id = held.id();
        for n in 7..=14 {
            drop(lease(n).unwrap());
        }
        assert_eq!(lock(idle_here()).sizes(), [11, 12, 13, 14]);
        assert_eq!(lock(idle_here()).count(6), 0);
        // the leased pool was never in the idle lists: it still runs jobs on its 6 workers
        assert_eq!(held.install(rayon::current_num_threads), 6);
        drop(held);
        assert_eq!(lock(idle_here()).sizes(), [12, 13, 14, 6]);
        assert_eq!(lease(6).unwrap().id(), held_id, "the returned pool is reused");
        let evicted = lease(7).unwrap();
        assert_eq!(evicted.pool().current_num_threads(), 7);
        assert!(
            evicted.id() > held_id,
            "size 7's idle pool was dropped: a new one is built"
        );
    }

    #[test]
    fn pools_are_reused_but_never_shared() {
        let _serial = serial();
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

    /// `DEEPFUSE_NUM_THREADS` as `default_num_threads` reads it (the parser alone: setting the
    /// variable would race the other tests' reads).
    #[test]
    fn the_thread_count_variable_is_parsed() {
        use std::ffi::OsStr;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        for unset in [None, Some(""), Some("  \t")] {
            assert_eq!(num_threads_from(unset.map(OsStr::new)).unwrap(), cores, "{unset:?}");
        }
        for (text, n) in [("3", 3), (" 7\n", 7), ("1", 1), ("1024", MAX_THREADS), ("+4", 4)] {
            assert_eq!(num_threads_from(Some(OsStr::new(text))).unwrap(), n, "{text:?}");
        }
        for bad in ["0", "1025", "-1", "2.5", "four", "1e3", "+", "99999999999999999999999"] {
            let e = num_threads_from(Some(OsStr::new(bad))).unwrap_err();
            assert!(matches!(e, Error::Value { .. }), "{bad:?}: {e:?}");
            assert_eq!(e.argument(), Some(NUM_THREADS_ENV));
            assert_eq!(
                e.to_string(),
                format!("DEEPFUSE_NUM_THREADS: expected an integer in 1..=1024, got {bad:?}")
            );
        }
        #[cfg(unix)]
        {
            use std::os::unix::ffi::OsStrExt;
            let e = num_threads_from(Some(OsStr::from_bytes(b"4\xff"))).unwrap_err();
            assert_eq!(e.argument(), Some(NUM_THREADS_ENV));
            assert!(e.to_string().contains(r#""4\xFF""#), "{e}");
        }
    }

    #[test]
    fn absurd_thread_counts_are_rejected() {
        assert!(matches!(lease(100_000), Err(Error::Value { .. })));
        assert!(matches!(resolve(MAX_THREADS + 1), Err(Error::Value { .. })));
        assert_eq!(resolve(7).unwrap(), 7);
        // the range is inclusive: 1 and MAX_THREADS are counts (resolved without a pool)
        assert_eq!((resolve(1).unwrap(), resolve(MAX_THREADS).unwrap()), (1, 1024));
        let e = resolve(MAX_THREADS + 1).unwrap_err();
        assert_eq!(
            (e.argument(), e.detail()),
            (Some("num_threads"), "1025 is more than the supported 1024".to_string())
        );
    }

    /// A child forked while another thread of the parent holds the idle list's lock must not
    /// wait for it (nobody in the child would ever release it). Deterministic: the forking
    /// thread itself holds the lock across `fork()`, and the child then leases a pool.
    #[cfg(unix)]
    #[test]
    fn a_child_forked_while_the_lock_is_held_gets_its_own_pools() {
        let _serial = serial();
        drop(lease(2).unwrap());
        let held = lock(idle_here());
        // SAFETY: the child only leases a pool, runs one job and leaves with `_exit`.
        let pid = unsafe { libc::fork() };
        assert!(pid >= 0, "fork failed");
        if pid == 0 {
            let ok = matches!(install(2, rayon::current_num_threads), Ok(2));
            // SAFETY: `_exit` ends the child without running the parent's exit handlers.
            unsafe { libc::_exit(if ok { 0 } else { 1 }) };
        }
        drop(held);
        let mut status = 0;
        let start = std::time::Instant::now();
        loop {
            // SAFETY: `pid` is our child; `status` is a valid out-pointer.
            let r = unsafe { libc::waitpid(pid, &mut status, libc::WNOHANG) };
            if r == pid {
                break;
            }
            if start.elapsed() > std::time::Duration::from_secs(30) {
                // SAFETY: killing our own child, which hangs.
                unsafe { libc::kill(pid, libc::SIGKILL) };
                panic!("the forked child hung on the lock inherited from its parent");
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        assert!(
            libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
            "child status {status}"
        );
    }
}
