//! Fallible allocation of the kernels' output buffers.
//!
//! `vec![0u8; n]` aborts the process when the allocator refuses (a Python interpreter included),
//! and on Linux a request the allocator accepts can still be killed later by the out-of-memory
//! killer when its pages are first written. The kernels therefore allocate through
//! [`try_zeroed`] / [`try_filled`], which return [`Error::Alloc`] instead, after checking large
//! requests against the memory the system reports as available.

use std::alloc::Layout;

use crate::error::{Error, Result};

/// Requests at least this large are checked against the available memory first.
const CHECK_ABOVE: usize = 256 << 20;

/// Element types whose all-zero bit pattern is the value zero.
pub trait Zeroed: Copy {}
impl Zeroed for u8 {}
impl Zeroed for i32 {}
impl Zeroed for f32 {}
impl Zeroed for f64 {}

/// `n` elements of `size` bytes, or an allocation error for `what` if that overflows.
fn byte_count(what: &str, n: usize, size: usize) -> Result<usize> {
    n.checked_mul(size).ok_or_else(|| Error::Alloc {
        what: what.to_string(),
        bytes: None,
        available: None,
    })
}

/// Memory the system can still give this process (Linux: `MemAvailable + SwapFree` of
/// `/proc/meminfo`), if known.
pub fn available_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(name))?;
        let kib: u64 = line[name.len()..].trim().trim_end_matches("kB").trim().parse().ok()?;
        kib.checked_mul(1024)
    };
    Some(field("MemAvailable:")? + field("SwapFree:").unwrap_or(0))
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
    // initialised because every byte is zero and zero bytes are a valid `T` (`Zeroed`).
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

    #[test]
    fn more_than_available_is_refused_before_allocating() {
        if let Some(avail) = available_bytes() {
            let n = (avail as usize).saturating_mul(2).max(CHECK_ABOVE);
            let e = try_zeroed::<u8>("v", n).unwrap_err();
            assert!(e.to_string().contains("available"), "{e}");
        }
    }
}
