//! Python bindings (`deepfuse._ext`). Thin: convert arrays, release the GIL, call the core,
//! map errors onto `deepfuse.errors`. The public, documented API is the Python layer in
//! `python/deepfuse/`; these functions expect arguments it has already normalised
//! (C-contiguous float64 / uint8 arrays) but still validate everything themselves.

use numpy::ndarray::{Array, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

use crate::camera::Camera;
use crate::error::Error;
use crate::grid::Grid;
use crate::volumes::{Matte, ProbMatte};
use crate::{bones, pool, quat, volumes};

/// Turn a core error into an instance of the matching `deepfuse.errors` class.
fn to_py(py: Python<'_>, e: Error) -> PyErr {
    let class = match &e {
        Error::Shape { .. } => "ShapeError",
        Error::NonFinite { .. } => "NonFiniteError",
        Error::Quaternion { .. } => "QuaternionError",
        Error::Camera { .. } => "CameraError",
        Error::Grid { .. } => "GridError",
        Error::Value { .. } => "ArgumentError",
        Error::Pool(_) => return PyRuntimeError::new_err(e.to_string()),
    };
    let msg = e.to_string();
    match py
        .import("deepfuse.errors")
        .and_then(|m| m.getattr(class))
        .and_then(|c| c.call1((msg.clone(),)))
    {
        Ok(exc) => PyErr::from_value(exc),
        Err(_) => pyo3::exceptions::PyValueError::new_err(msg),
    }
}

fn slice<'a, T: numpy::Element>(py: Python<'_>, arg: &str, a: &'a PyReadonlyArrayDyn<'_, T>) -> PyResult<&'a [T]> {
    a.as_slice()
        .map_err(|_| to_py(py, Error::shape(arg, "must be C-contiguous")))
}

fn slice2<'a, T: numpy::Element>(py: Python<'_>, arg: &str, a: &'a PyReadonlyArray2<'_, T>) -> PyResult<&'a [T]> {
    a.as_slice()
        .map_err(|_| to_py(py, Error::shape(arg, "must be C-contiguous")))
}

fn threads(n: Option<usize>) -> usize {
    n.unwrap_or(0)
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
    let data = slice2(py, "cameras", cams)?;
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
    let data = slice2(py, "grids", grids)?;
    data.chunks(6)
        .enumerate()
        .map(|(i, p)| Grid::from_packed(&format!("grids[{i}]"), p).map_err(|e| to_py(py, e)))
        .collect()
}

fn into_array<'py, T: numpy::Element>(
    py: Python<'py>,
    shape: Vec<usize>,
    data: Vec<T>,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let arr = Array::from_shape_vec(IxDyn(&shape), data).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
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
        let data = slice2(py, &format!("mattes[{i}]"), m)?;
        views.push(Matte {
            data,
            height: s[0],
            width: s[1],
            threshold: thr,
        });
    }
    let (n, k) = (grids.len(), cams.len());
    let r = grids.first().map(|g| g.resolution).unwrap_or(0);
    let out = py
        .detach(|| {
            pool::install(threads(num_threads), || {
                volumes::multi_channel_volume_batch_with(&views, &cams, &grids, method)
            })
        })
        .and_then(|r| r)
        .map_err(|e| to_py(py, e))?;
    into_array(py, vec![n, k, r, r, r], out)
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
    let g = Grid::from_packed(
        "grid",
        grid.as_slice()
            .map_err(|_| to_py(py, Error::shape("grid", "must be C-contiguous")))?,
    )
    .map_err(|e| to_py(py, e))?;
    let mut views = Vec::with_capacity(mattes.len());
    for (i, m) in mattes.iter().enumerate() {
        let s = m.shape();
        views.push(ProbMatte {
            data: slice2(py, &format!("mattes[{i}]"), m)?,
            height: s[0],
            width: s[1],
        });
    }
    let r = g.resolution;
    let out = py
        .detach(|| {
            pool::install(threads(num_threads), || {
                volumes::probabilistic_visual_hull_with(&views, &cams, &g, method)
            })
        })
        .and_then(|r| r)
        .map_err(|e| to_py(py, e))?;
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
    let g = Grid::from_packed(
        "grid",
        grid.as_slice()
            .map_err(|_| to_py(py, Error::shape("grid", "must be C-contiguous")))?,
    )
    .map_err(|e| to_py(py, e))?;
    let s = slice2(py, "starts", &starts)?;
    let d = slice2(py, "directions", &directions)?;
    let m = starts.shape()[0];
    let r = g.resolution;
    let out = py
        .detach(|| {
            pool::install(threads(num_threads), || {
                bones::bone_cylinders(s, d, &g, radius, max_length)
            })
        })
        .and_then(|r| r)
        .map_err(|e| to_py(py, e))?;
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
    let cam = Camera::from_packed(
        "camera",
        camera
            .as_slice()
            .map_err(|_| to_py(py, Error::shape("camera", "must be C-contiguous")))?,
    )
    .map_err(|e| to_py(py, e))?;
    let p = slice2(py, "points", &points)?;
    let n = points.shape()[0];
    let out = py
        .detach(|| pool::install(threads(num_threads), || volumes::project_points(&cam, p)))
        .and_then(|r| r)
        .map_err(|e| to_py(py, e))?;
    into_array(py, vec![n, 2], out)
}

macro_rules! quat_unary {
    ($name:ident, $core:path, $outcols:expr) => {
        #[pyfunction]
        fn $name<'py>(py: Python<'py>, q: PyReadonlyArrayDyn<'py, f64>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
            let data = slice(py, "q", &q)?;
            let out = py.detach(|| $core(data)).map_err(|e| to_py(py, e))?;
            let cols: &[usize] = &$outcols;
            let per: usize = cols.iter().product();
            let mut shape = vec![out.len() / per];
            shape.extend_from_slice(cols);
            into_array(py, shape, out)
        }
    };
}

quat_unary!(quat_conjugate, quat::conjugate, [4]);
quat_unary!(quat_normalize, quat::normalize, [4]);
quat_unary!(quat_to_matrix, quat::to_matrix, [3, 3]);
quat_unary!(quat_from_matrix, quat::from_matrix, [4]);

macro_rules! quat_binary {
    ($(#[$doc:meta])* $name:ident, $core:path, $a:literal, $b:literal, $cols:expr) => {
        $(#[$doc])*
        #[pyfunction]
        #[pyo3(signature = (a, b, num_threads=None))]
        fn $name<'py>(
            py: Python<'py>,
            a: PyReadonlyArrayDyn<'py, f64>,
            b: PyReadonlyArrayDyn<'py, f64>,
            num_threads: Option<usize>,
        ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
            let (sa, sb) = (slice(py, $a, &a)?, slice(py, $b, &b)?);
            let out = py
                .detach(|| pool::install(threads(num_threads), || $core(sa, sb)))
                .and_then(|r| r)
                .map_err(|e| to_py(py, e))?;
            into_array(py, vec![out.len() / $cols, $cols], out)
        }
    };
}

quat_binary!(
    /// Hamilton products of (N, 4) arrays.
    quat_multiply, quat::multiply, "a", "b", 4
);
quat_binary!(
    /// Rotate (N, 3) vectors by (N, 4) unit quaternions.
    quat_rotate, quat::rotate, "q", "v", 3
);

/// The number of worker threads a call with `num_threads=None` uses.
#[pyfunction]
fn default_num_threads() -> usize {
    pool::default_num_threads()
}

#[pymodule]
fn _ext(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(mcv_batch, m)?)?;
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
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
