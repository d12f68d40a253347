//! Fallible allocation of the kernels' output buffers.
//!
//! `vec![0u8; n]` aborts the process when the allocator refuses (a Python interpreter included),
//! and on Linux a request the allocator accepts can still be killed later by the out-of-memory
//! killer when its pages are first written. The kernels therefore allocate through
//! [`try_zeroed`] / [`try_filled`], which return [`Error::Alloc`] instead, after checking large
//! requests against the memory the system reports as available, and against the memory limit
//! of the process's control group where one is set (a container's limit is usually far below
//! the machine's memory, and exceeding it gets the process killed).

use std::alloc::Layout;
use std::path::Path;

use crate::error::{Error, Result};

/// Requests at least this large are checked against the available memory first.
const CHECK_ABOVE: usize = 256 << 20;

/// Element types whose all-zero bit pattern is the value zero: [`try_zeroed`] hands out memory
/// the allocator zeroed as initialised values of the type.
///
/// # Safety
///
/// An implementation promises that a value of the type whose bytes are all zero is valid (and is
/// the value zero), so that reading one is defined behaviour. That holds for the integer and
/// float types; it does not for references, `NonNull`, `NonZero*`, function pointers or any type
/// with such a field, nor for enums without a variant whose bytes are all zero.
///
/// Being `unsafe`, the trait cannot be implemented by safe code (which could otherwise obtain a
/// null reference from [`try_zeroed`]):
///
/// ```compile_fail,E0200
/// #[derive(Clone, Copy)]
/// struct Ref(&'static u8);
/// impl deepfuse_voxelizer::alloc::Zeroed for Ref {}
/// ```
pub unsafe trait Zeroed: Copy {}
// SAFETY: every bit pattern is a valid u8; all zero bits are 0.
unsafe impl Zeroed for u8 {}
// SAFETY: every bit pattern is a valid i32; all zero bits are 0.
unsafe impl Zeroed for i32 {}
// SAFETY: every bit pattern is a valid f32; all zero bits are +0.0.
unsafe impl Zeroed for f32 {}
// SAFETY: every bit pattern is a valid f64; all zero bits are +0.0.
unsafe impl Zeroed for f64 {}

/// `n` elements of `size` bytes, or an allocation error for `what` if that overflows.
fn byte_count(what: &str, n: usize, size: usize) -> Result<usize> {
    n.checked_mul(size).ok_or_else(|| Error::Alloc {
        what: what.to_string(),
        bytes: None,
        available: None,
    })
}

/// Memory the system can still give this process, if known (Linux): `MemAvailable + SwapFree`
/// of `/proc/meminfo`, or less where the process's cgroup (v2 `memory.max` / v1
/// `memory.limit_in_bytes`, of its own group or any ancestor) leaves less below its limit.
pub fn available_bytes() -> Option<u64> {
    let system = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| meminfo_available(&t));
    let group = std::fs::read_to_string("/proc/self/cgroup")
        .ok()
        .and_then(|t| cgroup_available(Path::new("/sys/fs/cgroup"), &t));
    least(system, group)
}

/// The smaller of two amounts where both are known, else the one that is.
fn least(a: Option<u64>, b: Option<u64>) -> Option<u64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// `MemAvailable + SwapFree` (bytes) of the text of `/proc/meminfo`.
fn meminfo_available(text: &str) -> Option<u64> {
    let field = |name: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(name))?;
        let kib: u64 = line[name.len()..].trim().trim_end_matches("kB").trim().parse().ok()?;
        kib.checked_mul(1024)
    };
    Some(field("MemAvailable:")? + field("SwapFree:").unwrap_or(0))
}

/// A cgroup memory limit file's value: `None` for no limit (`max`, or v1's "unlimited", a
/// value near `i64::MAX`) or an unreadable value.
fn parse_limit(text: &str) -> Option<u64> {
    let v: u64 = text.trim().parse().ok()?;
    (v < 1 << 62).then_some(v)
}

/// The least `limit - usage` (bytes) over the memory cgroup of the process and its ancestors,
/// given the cgroup file system mounted at `root` and the text of `/proc/self/cgroup`
/// (`id:controllers:path` lines; v2 is the line `0::path`, v1 the one whose controllers include
/// `memory`). `None` where no limit is set or the files cannot be read. Inside a container the
/// listed path may not exist under `root` (its namespace starts at the container's group);
/// the levels that do exist, the root of the mount included, are read.
fn cgroup_available(root: &Path, self_cgroup: &str) -> Option<u64> {
    let mut best: Option<u64> = None;
    for line in self_cgroup.lines() {
        let mut parts = line.splitn(3, ':');
        let (Some(id), Some(ctrl), Some(path)) = (parts.next(), parts.next(), parts.next()) else {
            continue;
        };
        let (base, limit, usage) = if id == "0" && ctrl.is_empty() {
            (root.to_path_buf(), "memory.max", "memory.current")
        } else if ctrl.split(',').any(|c| c == "memory") {
            (root.join("memory"), "memory.limit_in_bytes", "memory.usage_in_bytes")
        } else {
            continue;
        };
        let mut dir = base.join(path.trim().trim_start_matches('/'));
        loop {
            let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok();
            if let Some(lim) = read(limit).as_deref().and_then(parse_limit) {
                let used = read(usage).and_then(|t| t.trim().parse::<u64>().ok()).unwrap_or(0);
                let left = lim.saturating_sub(used);
                best = Some(best.map_or(left, |b| b.min(left)));
            }
            if dir == base || !dir.pop() {
                break;
            }
        }
    }
    best
}

/// Fail with [`Error::Alloc`] if `bytes` cannot be allocated: more than `isize::MAX`, or (for
/// large requests) more than the memory available.
fn check(what: &str, bytes: usize) -> Result<()> {
    let err = |available| Error::Alloc {
        what: what.to_string(),
        bytes: Some(bytes),
        available,
    };
    if bytes > isize::MAX as usize {
        return Err(err(None));
    }
    if bytes >= CHECK_ABOVE {
        if let Some(avail) = available_bytes() {
            if bytes as u64 > avail {
                return Err(err(Some(avail)));
            }
        }
    }
    Ok(())
}

/// A vector of `n` zeros, or [`Error::Alloc`] naming `what` (for example
/// `"multi-channel volumes (8 frames x 4 cameras x 64^3)"`). The zeros come from the allocator
/// (fresh pages are already zero), so nothing is written until the kernel fills the buffer.
pub fn try_zeroed<T: Zeroed>(what: &str, n: usize) -> Result<Vec<T>> {
    let bytes = byte_count(what, n, size_of::<T>())?;
    check(what, bytes)?;
    if bytes == 0 {
        return Ok(Vec::new());
    }
    let layout = Layout::array::<T>(n).map_err(|_| Error::Alloc {
        what: what.to_string(),
        bytes: Some(bytes),
        available: None,
    })?;
    // SAFETY: `layout` has a non-zero size (`bytes > 0`).
    let ptr = unsafe { std::alloc::alloc_zeroed(layout) }.cast::<T>();
    if ptr.is_null() {
        return Err(Error::Alloc {
            what: what.to_string(),
            bytes: Some(bytes),
            available: available_bytes(),
        });
    }
    // SAFETY: `ptr` is non-null and was allocated by the global allocator with the layout of
    // `[T; n]`, which is the layout a `Vec<T>` of capacity `n` uses; its `n` elements are
    // initialised because every byte is zero and zero bytes are a valid `T` (the contract of
    // the unsafe trait `Zeroed`).
    Ok(unsafe { Vec::from_raw_parts(ptr, n, n) })
}

/// A vector of `n` copies of `value`, or [`Error::Alloc`] naming `what`.
pub fn try_filled<T: Copy>(what: &str, n: usize, value: T) -> Result<Vec<T>> {
    let bytes = byte_count(what, n, size_of::<T>())?;
    check(what, bytes)?;
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| Error::Alloc {
        what: what.to_string(),
        bytes: Some(bytes),
        available: available_bytes(),
    })?;
    v.resize(n, value);
    Ok(v)
}

/// Grow `v` to at least `n` elements (new ones `value`), or [`Error::Alloc`] naming `what`; a
/// vector already that long is left as it is (reusable scratch memory).
pub fn try_resize<T: Copy>(what: &str, v: &mut Vec<T>, n: usize, value: T) -> Result<()> {
    if v.len() >= n {
        return Ok(());
    }
    let bytes = byte_count(what, n, size_of::<T>())?;
    check(what, bytes)?;
    v.try_reserve_exact(n - v.len()).map_err(|_| Error::Alloc {
        what: what.to_string(),
        bytes: Some(bytes),
        available: available_bytes(),
    })?;
    v.resize(n, value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The system's and the cgroup's figures: the tighter one wins, whichever it is; one alone
    /// stands; neither is unknown.
    #[test]
    fn the_tighter_of_system_and_cgroup_memory_is_available() {
        assert_eq!(least(Some(5 << 30), Some(3 << 30)), Some(3 << 30));
        assert_eq!(least(Some(2 << 30), Some(7 << 30)), Some(2 << 30));
        assert_eq!(least(Some(5), None), Some(5));
        assert_eq!(least(None, Some(3)), Some(3));
        assert_eq!(least(None, None), None);
    }

    #[test]
    fn small_requests_succeed() {
        let v: Vec<u8> = try_zeroed("v", 1000).unwrap();
        assert_eq!(v.len(), 1000);
        assert!(v.iter().all(|&x| x == 0));
        let f: Vec<f64> = try_zeroed("f", 3).unwrap();
        assert_eq!(f, [0.0; 3]);
        assert!(try_zeroed::<u8>("e", 0).unwrap().is_empty());
        assert_eq!(try_filled("o", 4, 1.0f32).unwrap(), [1.0; 4]);
        let mut s = vec![7u8; 2];
        try_resize("s", &mut s, 5, 1).unwrap();
        assert_eq!(s, [7, 7, 1, 1, 1]);
        try_resize("s", &mut s, 3, 9).unwrap();
        assert_eq!(s, [7, 7, 1, 1, 1]);
    }

    #[test]
    fn impossible_requests_are_errors_not_aborts() {
        for n in [usize::MAX, usize::MAX / 2, 1 << 50] {
            let e = try_zeroed::<f64>("huge volumes", n).unwrap_err();
            assert!(matches!(e, Error::Alloc { .. }), "{e:?}");
            assert!(e.to_string().contains("huge volumes"), "{e}");
            assert!(matches!(try_filled("huge", n, 1.0f32), Err(Error::Alloc { .. })));
            assert!(matches!(
                try_resize("huge", &mut Vec::<f64>::new(), n, 0.0),
                Err(Error::Alloc { .. })
            ));
        }
    }

    /// A fresh folder under the system's temporary folder (removed by the caller).
    fn temp_root(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("deepfuse-cgroup-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn cgroup_limits_are_parsed() {
        assert_eq!(parse_limit("max\n"), None);
        assert_eq!(parse_limit("1073741824\n"), Some(1 << 30));
        assert_eq!(parse_limit("9223372036854771712"), None, "v1 without a limit");
        assert_eq!(parse_limit("garbage"), None);
        let mi = "MemTotal: 100 kB\nMemAvailable:    40 kB\nSwapFree: 2 kB\n";
        assert_eq!(meminfo_available(mi), Some(42 * 1024));

        // v2: the group's own limit and a tighter one at its parent
        let root = temp_root("v2");
        let leaf = root.join("a/b");
        std::fs::create_dir_all(&leaf).unwrap();
        std::fs::write(leaf.join("memory.max"), "1073741824\n").unwrap();
        std::fs::write(leaf.join("memory.current"), "73741824\n").unwrap();
        assert_eq!(cgroup_available(&root, "0::/a/b\n"), Some(1_000_000_000));
        std::fs::write(root.join("a/memory.max"), "600000000\n").unwrap();
        std::fs::write(root.join("a/memory.current"), "100000000\n").unwrap();
        assert_eq!(cgroup_available(&root, "0::/a/b\n"), Some(500_000_000));
        std::fs::write(leaf.join("memory.max"), "max\n").unwrap();
        std::fs::write(root.join("a/memory.max"), "max\n").unwrap();
        assert_eq!(cgroup_available(&root, "0::/a/b\n"), None, "no limit anywhere");
        // a path outside the namespace: the mount's root is still read
        std::fs::write(root.join("memory.max"), "2000\n").unwrap();
        assert_eq!(cgroup_available(&root, "0::/elsewhere/x\n"), Some(2000));
        std::fs::remove_dir_all(&root).unwrap();

        // v1: the memory controller's line, usage above the limit saturates at 0
        let root = temp_root("v1");
        let g = root.join("memory/job");
        std::fs::create_dir_all(&g).unwrap();
        std::fs::write(g.join("memory.limit_in_bytes"), "5000\n").unwrap();
        std::fs::write(g.join("memory.usage_in_bytes"), "1000\n").unwrap();
        let text = "9:name=systemd:/\n4:cpu,memory:/job\n0::/\n";
        assert_eq!(cgroup_available(&root, text), Some(4000));
        std::fs::write(g.join("memory.usage_in_bytes"), "9000\n").unwrap();
        assert_eq!(cgroup_available(&root, text), Some(0));
        assert_eq!(cgroup_available(&root, "4:cpu:/job\n"), None, "no memory controller");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn more_than_available_is_refused_before_allocating() {
        if let Some(avail) = available_bytes() {
            let n = (avail as usize).saturating_mul(2).max(CHECK_ABOVE);
            let e = try_zeroed::<u8>("v", n).unwrap_err();
            assert!(e.to_string().contains("available"), "{e}");
        }
    }
}
