//! Python bindings (`deepfuse._ext`). Thin: convert arrays, then hand the core call to [`run`],
//! the one helper every binding goes through. The public, documented API is the Python layer in
//! `python/deepfuse/`; these functions expect arguments it has already normalised
//! (C-contiguous float64 / uint8 arrays) but still validate everything themselves.
//!
//! [`run`] releases the GIL, runs the call in a leased deepfuse pool (see [`crate::pool`]), maps
//! the core's [`Error`] onto the `deepfuse.errors` classes, turns a panic into
//! `deepfuse.errors.InternalError` (never a crash), and for the long kernels watches for Ctrl-C:
//! while the workers compute, the calling thread wakes every [`SIGNAL_POLL`], re-attaches to the
//! interpreter and runs its signal handlers; a `KeyboardInterrupt` cancels the kernel (the
//! workers stop at the next slice) and is raised from the call.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::time::Duration;

use numpy::ndarray::{Array, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyKeyboardInterrupt, PyMemoryError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::camera::Camera;
use crate::error::Error;
use crate::exec::{Cancel, Exec, Isa};
use crate::grid::Grid;
use crate::volumes::{Matte, PackedMatte, ProbMatte};
use crate::{bones, pool, quat, volumes};

/// How often a watched call checks for signals while its workers compute.
const SIGNAL_POLL: Duration = Duration::from_millis(50);

/// Set the structured attributes every exception of the core carries (`argument`, `row`,
/// `flat_index`, `detail`; see `deepfuse.errors`) on `err`'s instance, so that callers such as
/// `deepfuse.quat` name elements from data instead of parsing messages.
fn annotate(
    py: Python<'_>,
    err: PyErr,
    argument: Option<&str>,
    row: Option<usize>,
    flat_index: Option<usize>,
    detail: &str,
) -> PyErr {
    let value = err.value(py);
    // Setting an attribute on a fresh exception instance can only fail for lack of memory; the
    // exception is then raised without its attributes rather than replaced by that failure.
    let _ = value.setattr("argument", argument);
    let _ = value.setattr("row", row);
    let _ = value.setattr("flat_index", flat_index);
    let _ = value.setattr("detail", detail);
    err
}

/// An instance of `deepfuse.errors.<class>` with message `msg`, else (`deepfuse.errors` cannot
/// be imported) of the builtin `fallback` makes.
fn instance(py: Python<'_>, class: &str, msg: String, fallback: fn(String) -> PyErr) -> PyErr {
    match py
        .import("deepfuse.errors")
        .and_then(|m| m.getattr(class))
        .and_then(|c| c.call1((msg.clone(),)))
    {
        Ok(exc) => PyErr::from_value(exc),
        Err(_) => fallback(msg),
    }
}

/// Turn a core error into an instance of the matching `deepfuse.errors` class, with the
/// error's argument, row, flat index and detail as attributes.
fn to_py(py: Python<'_>, e: Error) -> PyErr {
    let msg = e.to_string();
    // Each class with the builtin it extends, should deepfuse.errors not be importable.
    let err = match &e {
        Error::Shape { .. } => instance(py, "ShapeError", msg, PyValueError::new_err),
        Error::NonFinite { .. } => instance(py, "NonFiniteError", msg, PyValueError::new_err),
        Error::Quaternion { .. } => instance(py, "QuaternionError", msg, PyValueError::new_err),
        Error::Camera { .. } => instance(py, "CameraError", msg, PyValueError::new_err),
        Error::Grid { .. } => instance(py, "GridError", msg, PyValueError::new_err),
        Error::Value { .. } => instance(py, "ArgumentError", msg, PyValueError::new_err),
        Error::Alloc { .. } => instance(py, "AllocationError", msg, PyMemoryError::new_err),
        Error::Pool(_) => instance(py, "InternalError", msg, PyRuntimeError::new_err),
        Error::Interrupted => PyKeyboardInterrupt::new_err(msg),
    };
    annotate(py, err, e.argument(), e.row(), e.flat_index(), &e.detail())
}

/// `deepfuse.errors.InternalError` saying `what` went wrong in the core (a bug in deepfuse).
fn internal(py: Python<'_>, what: &str) -> PyErr {
    let msg = format!("the Rust core {what} (a bug in deepfuse; please report it)");
    let err = instance(py, "InternalError", msg.clone(), PyRuntimeError::new_err);
    annotate(py, err, None, None, None, &msg)
}

/// `deepfuse.errors.InternalError` for a panic of the core (a bug: the core validates its input).
fn internal_error(py: Python<'_>, payload: Box<dyn std::any::Any + Send>) -> PyErr {
    let what = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_string());
    internal(py, &format!("panicked: {what}"))
}

/// Where a binding's core call runs.
#[derive(Clone, Copy)]
enum Mode {
    /// On the calling thread (sequential work that needs no pool).
    Inline,
    /// In a leased pool of the requested size.
    Pool(Option<usize>),
    /// In a leased pool, watching for signals (long kernels).
    Watched(Option<usize>),
}

/// What a call ended with, computed with the GIL released.
enum Outcome<T> {
    Done(crate::Result<T>),
    Signalled(PyErr),
    Panicked(Box<dyn std::any::Any + Send>),
}

/// The worker count for the core (0 = default); `Some(0)` is refused like the Python layer does.
fn threads(py: Python<'_>, n: Option<usize>) -> PyResult<usize> {
    match n {
        None => Ok(0),
        Some(0) => Err(to_py(
            py,
            Error::value("num_threads", "expected an integer in 1..=1024 or None, got 0"),
        )),
        Some(n) => Ok(n),
    }
}

/// Run `f` in `pool`, waking every [`SIGNAL_POLL`] to run Python's signal handlers; a handler
/// that raises (Ctrl-C) sets `cancel`, and its exception is returned once the workers stopped.
fn watched<T: Send>(
    pool: &rayon::ThreadPool,
    cancel: &Cancel,
    f: impl FnOnce() -> crate::Result<T> + Send,
) -> Outcome<T> {
    let (tx, rx) = mpsc::sync_channel(1);
    // The scope waits for the spawned job before returning and re-raises its panic, if any.
    pool.in_place_scope(|s| {
        s.spawn(move |_| {
            // The receiver outlives the job (it is dropped after the scope), so this cannot fail.
            let _ = tx.send(f());
        });
        let mut signalled = None;
        loop {
            match rx.recv_timeout(SIGNAL_POLL) {
                Ok(done) => return signalled.map_or(Outcome::Done(done), Outcome::Signalled),
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    // `try_attach` gives up instead of blocking when the interpreter is shutting
                    // down (a daemon thread's call then simply runs to its end).
                    if signalled.is_none() {
                        if let Some(Err(e)) = Python::try_attach(|py| py.check_signals()) {
                            cancel.cancel();
                            signalled = Some(e);
                        }
                    }
                }
                // The job panicked (the sender was dropped unwinding): the scope re-raises it.
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return signalled.map_or(Outcome::Done(Err(Error::Interrupted)), Outcome::Signalled)
                }
            }
        }
    })
}

/// The one path every binding takes into the core: release the GIL, run `f` as `mode` says with
/// the kernel variant `DEEPFUSE_KERNEL` selects, map errors, turn panics into `InternalError`.
///
/// Every environment variable the call depends on (`DEEPFUSE_KERNEL`, `DEEPFUSE_NUM_THREADS`) is
/// read here, before the GIL is released: `os.environ[...] = ...` in another Python thread calls
/// `setenv` with the GIL held, which may free the memory a concurrent `getenv` is reading (a
/// segfault). With the GIL released nothing reads the environment: the pool is leased with a
/// resolved count (see [`pool::lease`]). The one exception is Rust's default panic hook, which
/// reads `RUST_BACKTRACE` at the first panic of the process (a bug in the core, see
/// [`internal_error`]).
fn run<T: Send>(py: Python<'_>, mode: Mode, f: impl FnOnce(&Exec) -> crate::Result<T> + Send) -> PyResult<T> {
    let isa = Isa::from_env().map_err(|e| to_py(py, e))?;
    let n = match mode {
        Mode::Inline => 0,
        Mode::Pool(n) | Mode::Watched(n) => pool::resolve(threads(py, n)?).map_err(|e| to_py(py, e))?,
    };
    let cancel = Cancel::new();
    let exec = Exec::new(isa, &cancel).map_err(|e| to_py(py, e))?;
    let outcome = py.detach(|| {
        catch_unwind(AssertUnwindSafe(|| match mode {
            Mode::Inline => Outcome::Done(f(&exec)),
            Mode::Pool(_) => match pool::lease(n) {
                Ok(lease) => Outcome::Done(lease.install(|| f(&exec))),
                Err(e) => Outcome::Done(Err(e)),
            },
            Mode::Watched(_) => match pool::lease(n) {
                Ok(lease) => watched(lease.pool(), &cancel, || f(&exec)),
                Err(e) => Outcome::Done(Err(e)),
            },
        }))
        .unwrap_or_else(Outcome::Panicked)
    });
    match outcome {
        Outcome::Done(r) => r.map_err(|e| to_py(py, e)),
        Outcome::Signalled(e) => Err(e),
        Outcome::Panicked(payload) => Err(internal_error(py, payload)),
    }
}

fn contiguous<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    py: Python<'_>,
    arg: &str,
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
) -> PyResult<&'a [T]> {
    // `as_slice` also accepts Fortran-ordered arrays, whose elements it would hand over in
    // column-major order: only C order is the layout the kernels read.
    if !a.is_c_contiguous() {
        return Err(to_py(py, Error::shape(arg, "must be C-contiguous")));
    }
    a.as_slice()
        .map_err(|_| to_py(py, Error::shape(arg, "must be C-contiguous")))
}

/// Checks that `shape` ends in `cols` (for example `[3]` for (N, 3) points, `[3, 3]` for
/// matrices): the kernels read the data flat, so a wrong trailing shape would otherwise be
/// reinterpreted silently.
fn trailing(py: Python<'_>, arg: &str, shape: &[usize], cols: &[usize]) -> PyResult<()> {
    if shape.len() < cols.len() || shape[shape.len() - cols.len()..] != *cols {
        let want: Vec<String> = cols.iter().map(usize::to_string).collect();
        return Err(to_py(
            py,
            Error::shape(arg, format!("expected shape (..., {}), got {shape:?}", want.join(", "))),
        ));
    }
    Ok(())
}

fn cameras_from(py: Python<'_>, cams: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<Camera>> {
    let shape = cams.shape();
    if shape[1] != crate::camera::PACKED_LEN {
        return Err(to_py(
            py,
            Error::shape(
                "cameras",
                format!(
                    "packed cameras must be (K, {}), got {:?}",
                    crate::camera::PACKED_LEN,
                    shape
                ),
            ),
        ));
    }
    let data = contiguous(py, "cameras", cams)?;
    data.chunks(crate::camera::PACKED_LEN)
        .enumerate()
        .map(|(i, p)| Camera::from_packed(&format!("cameras[{i}]"), p).map_err(|e| to_py(py, e)))
        .collect()
}

fn grids_from(py: Python<'_>, grids: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<Grid>> {
    let shape = grids.shape();
    if shape[1] != 6 {
        return Err(to_py(
            py,
            Error::shape("grids", format!("packed grids must be (N, 6), got {shape:?}")),
        ));
    }
    let data = contiguous(py, "grids", grids)?;
    data.chunks(6)
        .enumerate()
        .map(|(i, p)| Grid::from_packed(&format!("grids[{i}]"), p).map_err(|e| to_py(py, e)))
        .collect()
}

fn grid_from(py: Python<'_>, grid: &PyReadonlyArray1<'_, f64>) -> PyResult<Grid> {
    Grid::from_packed("grid", contiguous(py, "grid", grid)?).map_err(|e| to_py(py, e))
}

/// The core's flat output `data` as a numpy array of `shape`; a length that does not match the
/// shape is a bug of the core, raised as `deepfuse.errors.InternalError`.
fn into_array<'py, T: numpy::Element>(
    py: Python<'py>,
    shape: Vec<usize>,
    data: Vec<T>,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let len = data.len();
    let arr = Array::from_shape_vec(IxDyn(&shape), data).map_err(|e| {
        internal(
            py,
            &format!("returned {len} values for an output of shape {shape:?} ({e})"),
        )
    })?;
    Ok(arr.into_pyarray(py))
}

/// `method`: "culled" (the default) or "plain" (the reference kernel); both are bit-identical.
fn method_from(py: Python<'_>, method: Option<&str>) -> PyResult<volumes::Method> {
    match method {
        None | Some("culled") => Ok(volumes::Method::Culled),
        Some("plain") => Ok(volumes::Method::Plain),
        Some(m) => Err(to_py(
            py,
            Error::value("method", format!("expected 'culled' or 'plain', got {m:?}")),
        )),
    }
}

/// Multi-channel volumes: `mattes` is a list of N*K 2-D uint8 arrays (frame-major),
/// `thresholds` N*K uint8 thresholds, `cameras` (K, 25), `grids` (N, 6). Returns (N, K, R, R, R) uint8.
#[pyfunction]
#[pyo3(signature = (mattes, thresholds, cameras, grids, num_threads=None, method=None))]
fn mcv_batch<'py>(
    py: Python<'py>,
    mattes: Vec<PyReadonlyArray2<'py, u8>>,
    thresholds: Vec<u8>,
    cameras: PyReadonlyArray2<'py, f64>,
    grids: PyReadonlyArray2<'py, f64>,
    num_threads: Option<usize>,
    method: Option<&str>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let method = method_from(py, method)?;
    let cams = cameras_from(py, &cameras)?;
    let grids = grids_from(py, &grids)?;
    if thresholds.len() != mattes.len() {
        return Err(to_py(
            py,
            Error::shape(
                "thresholds",
                format!("{} thresholds for {} mattes", thresholds.len(), mattes.len()),
            ),
        ));
    }
    let mut views = Vec::with_capacity(mattes.len());
    for (i, (m, &thr)) in mattes.iter().zip(&thresholds).enumerate() {
        let s = m.shape();
        views.push(Matte {
            data: contiguous(py, &format!("mattes[{i}]"), m)?,
            height: s[0],
            width: s[1],
            threshold: thr,
        });
    }
    let (n, k) = (grids.len(), cams.len());
    let r = grids.first().map(|g| g.resolution).unwrap_or(0);
    let out = run(py, Mode::Watched(num_threads), |exec| {
        volumes::multi_channel_volume_batch_with(&views, &cams, &grids, method, exec)
    })?;
    into_array(py, vec![n, k, r, r, r], out)
}

/// Multi-channel volumes from bit-packed mattes (`deepfuse.packed.PackedMatte`): `bits` N*K 2-D
/// uint8 arrays (frame-major), `crops` (N*K, 6) int64 rows `[x0, y0, w, h, width, height]`,
/// `cameras` (K, 25), `grids` (N, 6). Returns (N, K, R, R, R) uint8 (the culled kernel).
#[pyfunction]
#[pyo3(signature = (bits, crops, cameras, grids, num_threads=None))]
fn mcv_packed_batch<'py>(
    py: Python<'py>,
    bits: Vec<PyReadonlyArray2<'py, u8>>,
    crops: PyReadonlyArray2<'py, i64>,
    cameras: PyReadonlyArray2<'py, f64>,
    grids: PyReadonlyArray2<'py, f64>,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let cams = cameras_from(py, &cameras)?;
    let grids = grids_from(py, &grids)?;
    let shape = crops.shape();
    if shape[1] != 6 || shape[0] != bits.len() {
        return Err(to_py(
            py,
            Error::shape(
                "crops",
                format!(
                    "expected ({}, 6) for {} packed mattes, got {shape:?}",
                    bits.len(),
                    bits.len()
                ),
            ),
        ));
    }
    let cd = contiguous(py, "crops", &crops)?;
    let k = cams.len().max(1);
    let mut views = Vec::with_capacity(bits.len());
    for (i, (b, c)) in bits.iter().zip(cd.chunks(6)).enumerate() {
        let arg = format!("packed[{}][{}]", i / k, i % k);
        if c.iter().any(|&v| v < 0) || c[4] == 0 || c[5] == 0 {
            return Err(to_py(
                py,
                Error::shape(&arg, format!("crop {c:?} must be non-negative with a non-empty image")),
            ));
        }
        let s = b.shape();
        let data = contiguous(py, &format!("{arg}.bits"), b)?;
        let stride = (c[2] as usize).div_ceil(8);
        if s[0] != c[3] as usize || (s[1] != stride && !data.is_empty()) {
            return Err(to_py(
                py,
                Error::shape(
                    format!("{arg}.bits"),
                    format!("shape {s:?} does not match the crop ({}, {stride})", c[3]),
                ),
            ));
        }
        views.push(PackedMatte {
            bits: data,
            x0: c[0] as usize,
            y0: c[1] as usize,
            w: c[2] as usize,
            h: c[3] as usize,
            width: c[4] as usize,
            height: c[5] as usize,
        });
    }
    let (n, kk) = (grids.len(), cams.len());
    let r = grids.first().map(|g| g.resolution).unwrap_or(0);
    let out = run(py, Mode::Watched(num_threads), |exec| {
        volumes::multi_channel_volume_packed_batch_with(&views, &cams, &grids, exec)
    })?;
    into_array(py, vec![n, kk, r, r, r], out)
}

/// Probabilistic visual hull: `mattes` K 2-D float32 arrays in [0, 1], `cameras` (K, 25),
/// `grid` (6,). Returns (R, R, R) float32.
#[pyfunction]
#[pyo3(signature = (mattes, cameras, grid, num_threads=None, method=None))]
fn pvh<'py>(
    py: Python<'py>,
    mattes: Vec<PyReadonlyArray2<'py, f32>>,
    cameras: PyReadonlyArray2<'py, f64>,
    grid: PyReadonlyArray1<'py, f64>,
    num_threads: Option<usize>,
    method: Option<&str>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let method = method_from(py, method)?;
    let cams = cameras_from(py, &cameras)?;
    let g = grid_from(py, &grid)?;
    let mut views = Vec::with_capacity(mattes.len());
    for (i, m) in mattes.iter().enumerate() {
        let s = m.shape();
        views.push(ProbMatte {
            data: contiguous(py, &format!("mattes[{i}]"), m)?,
            height: s[0],
            width: s[1],
        });
    }
    let r = g.resolution;
    let out = run(py, Mode::Watched(num_threads), |exec| {
        volumes::probabilistic_visual_hull_with(&views, &cams, &g, method, exec)
    })?;
    into_array(py, vec![r, r, r], out)
}

/// Bone cylinders: `starts`, `directions` (M, 3), `grid` (6,). Returns (M, R, R, R) uint8.
#[pyfunction]
#[pyo3(signature = (starts, directions, grid, radius, max_length=None, num_threads=None))]
fn bone_cylinders<'py>(
    py: Python<'py>,
    starts: PyReadonlyArray2<'py, f64>,
    directions: PyReadonlyArray2<'py, f64>,
    grid: PyReadonlyArray1<'py, f64>,
    radius: f64,
    max_length: Option<f64>,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let g = grid_from(py, &grid)?;
    trailing(py, "starts", starts.shape(), &[3])?;
    trailing(py, "directions", directions.shape(), &[3])?;
    let s = contiguous(py, "starts", &starts)?;
    let d = contiguous(py, "directions", &directions)?;
    let m = starts.shape()[0];
    let r = g.resolution;
    let out = run(py, Mode::Watched(num_threads), |exec| {
        bones::bone_cylinders_with(s, d, &g, radius, max_length, exec)
    })?;
    into_array(py, vec![m, r, r, r], out)
}

/// Pixel coordinates (N, 2) of world points (N, 3) through a packed camera (25,).
#[pyfunction]
#[pyo3(signature = (camera, points, num_threads=None))]
fn project_points<'py>(
    py: Python<'py>,
    camera: PyReadonlyArray1<'py, f64>,
    points: PyReadonlyArray2<'py, f64>,
    num_threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let cam = Camera::from_packed("camera", contiguous(py, "camera", &camera)?).map_err(|e| to_py(py, e))?;
    trailing(py, "points", points.shape(), &[3])?;
    let p = contiguous(py, "points", &points)?;
    let n = points.shape()[0];
    let out = run(py, Mode::Pool(num_threads), |_| volumes::project_points(&cam, p))?;
    into_array(py, vec![n, 2], out)
}

macro_rules! quat_unary {
    ($(#[$doc:meta])* $name:ident, $core:path, $arg:ident, $incols:expr, $outcols:expr) => {
        $(#[$doc])*
        #[pyfunction]
        fn $name<'py>(py: Python<'py>, $arg: PyReadonlyArrayDyn<'py, f64>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
            trailing(py, stringify!($arg), $arg.shape(), &$incols)?;
            let data = contiguous(py, stringify!($arg), &$arg)?;
            let out = run(py, Mode::Inline, |_| $core(data))?;
            let cols: &[usize] = &$outcols;
            let per: usize = cols.iter().product();
            let mut shape = vec![out.len() / per];
            shape.extend_from_slice(cols);
            into_array(py, shape, out)
        }
    };
}

quat_unary!(
    /// Conjugates of (N, 4) quaternions.
    quat_conjugate, quat::conjugate, q, [4], [4]
);
quat_unary!(
    /// Unit-norm copies of (N, 4) quaternions.
    quat_normalize, quat::normalize, q, [4], [4]
);
quat_unary!(
    /// (N, 3, 3) rotation matrices of (N, 4) unit quaternions.
    quat_to_matrix, quat::to_matrix, q, [4], [3, 3]
);
quat_unary!(
    /// (N, 4) unit quaternions of (N, 3, 3) rotation matrices.
    quat_from_matrix, quat::from_matrix, m, [3, 3], [4]
);

macro_rules! quat_binary {
    ($(#[$doc:meta])* $name:ident, $core:path, $a:ident, $acols:expr, $b:ident, $cols:expr) => {
        $(#[$doc])*
        #[pyfunction]
        #[pyo3(signature = ($a, $b, num_threads=None))]
        fn $name<'py>(
            py: Python<'py>,
            $a: PyReadonlyArrayDyn<'py, f64>,
            $b: PyReadonlyArrayDyn<'py, f64>,
            num_threads: Option<usize>,
        ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
            trailing(py, stringify!($a), $a.shape(), &[$acols])?;
            trailing(py, stringify!($b), $b.shape(), &[$cols])?;
            let (sa, sb) = (contiguous(py, stringify!($a), &$a)?, contiguous(py, stringify!($b), &$b)?);
            let out = run(py, Mode::Pool(num_threads), |_| $core(sa, sb))?;
            into_array(py, vec![out.len() / $cols, $cols], out)
        }
    };
}

quat_binary!(
    /// Hamilton products of (N, 4) arrays.
    quat_multiply, quat::multiply, a, 4, b, 4
);
quat_binary!(
    /// Rotate (N, 3) vectors by (N, 4) unit quaternions.
    quat_rotate, quat::rotate, q, 4, v, 3
);

/// The number of worker threads a call with `num_threads=None` uses (`DEEPFUSE_NUM_THREADS`,
/// else the core count); an invalid `DEEPFUSE_NUM_THREADS` raises `ArgumentError`.
#[pyfunction]
fn default_num_threads(py: Python<'_>) -> PyResult<usize> {
    pool::default_num_threads().map_err(|e| to_py(py, e))
}

/// The kernel variants this CPU can run, narrowest first (values for `DEEPFUSE_KERNEL`).
#[pyfunction]
fn supported_kernels() -> Vec<&'static str> {
    Isa::supported().into_iter().map(Isa::name).collect()
}

/// The kernel variant a call made now would run (`DEEPFUSE_KERNEL`, else the widest supported).
#[pyfunction]
fn selected_kernel(py: Python<'_>) -> PyResult<&'static str> {
    Isa::from_env().map(Isa::name).map_err(|e| to_py(py, e))
}

/// Panic inside the pool, through the same path as every binding: exercises the conversion of a
/// Rust panic into `deepfuse.errors.InternalError` (for the tests; never called by deepfuse).
#[pyfunction]
#[pyo3(signature = (num_threads=None))]
fn _panic_for_tests(py: Python<'_>, num_threads: Option<usize>) -> PyResult<()> {
    run(py, Mode::Watched(num_threads), |_| -> crate::Result<()> {
        use rayon::prelude::*;
        (0..64u32).into_par_iter().for_each(|i| {
            if i == 37 {
                panic!("deliberate panic for the tests");
            }
        });
        Ok(())
    })
}

#[pymodule]
fn _ext(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(mcv_batch, m)?)?;
    m.add_function(wrap_pyfunction!(mcv_packed_batch, m)?)?;
    m.add_function(wrap_pyfunction!(pvh, m)?)?;
    m.add_function(wrap_pyfunction!(bone_cylinders, m)?)?;
    m.add_function(wrap_pyfunction!(project_points, m)?)?;
    m.add_function(wrap_pyfunction!(quat_multiply, m)?)?;
    m.add_function(wrap_pyfunction!(quat_conjugate, m)?)?;
    m.add_function(wrap_pyfunction!(quat_normalize, m)?)?;
    m.add_function(wrap_pyfunction!(quat_rotate, m)?)?;
    m.add_function(wrap_pyfunction!(quat_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(quat_from_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(default_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(supported_kernels, m)?)?;
    m.add_function(wrap_pyfunction!(selected_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_for_tests, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
