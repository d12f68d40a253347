//! Geometry core of deepfuse.
//!
//! * [`volumes`]: per-camera visual-hull channels (the multi-channel volume), the probabilistic
//!   visual hull, point projection;
//! * [`quat`]: batched quaternion algebra (w-first, Hamilton);
//! * [`bones`]: bone-cylinder volumes;
//! * `cull` (private): exact hierarchical culling behind the default volume kernels;
//! * [`camera`], [`grid`]: the conventions of docs/conventions.md;
//! * [`pool`]: the fork-safe rayon pools every parallel call runs in;
//! * [`exec`]: the kernel variant (instruction set) and cancel flag of one call;
//! * [`alloc`]: fallible allocation of output buffers (an error, not an abort).
//!
//! The crate has no Python dependency; the bindings live in `python` behind the `python` feature.
//!
//! # Threads and fork
//!
//! The parallel functions (the kernels of [`volumes`] and [`bones`], [`quat::multiply`],
//! [`quat::rotate`]) run on the rayon pool they are called from: rayon's global pool, unless the
//! call is made inside [`pool::install`] or [`pool::Lease::install`], as the Python bindings
//! make every call. The global pool starts once per process and is not fork-safe: in a child
//! forked after it started its worker threads do not exist, and a parallel call there never
//! returns. A program that forks and computes in the child should call through
//! [`pool::install`], whose pools belong to one process id.

#![warn(missing_docs)]

pub mod alloc;
pub mod bones;
pub mod camera;
mod cull;
pub mod error;
pub mod exec;
pub mod grid;
pub mod pool;
pub mod quat;
pub mod volumes;

#[cfg(feature = "python")]
mod python;

pub use error::{Error, Result};
